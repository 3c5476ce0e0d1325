"""``navstack echo KEY``: the decoded messages of one key (or key expression), as ``ros2 topic echo``."""

from __future__ import annotations

import argparse
import json
import queue
import sys

import zenoh

from navstack.errors import UsageError
from navstack.stack import client_session
from navstack.topics import message_dict, message_line, model_of, topic_models
from shared.schemas import MessageError, StackKeys, decode


def echo(args: argparse.Namespace) -> int:
    try:
        keys = StackKeys(args.namespace)
    except ValueError as error:
        raise UsageError(str(error)) from None
    key = f"{keys.namespace}/{args.key.strip('/')}"
    if "*" not in key and model_of(keys, key) is None:
        known = ", ".join(k[len(keys.namespace) + 1 :] for k in topic_models(keys))
        raise UsageError(f"no message model for {key} (keys: {known}, health/<service>, sim/ready/<service>)")
    session = client_session(args.zenoh_connect, args.zenoh_config)
    samples: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    try:
        try:
            subscriber = session.declare_subscriber(key, lambda s: samples.put((str(s.key_expr), s.payload.to_bytes())))
        except zenoh.ZError as error:
            raise UsageError(f"bad key {key!r}: {error}") from None
        printed = 0
        while args.count is None or printed < args.count:
            try:
                sample_key, payload = samples.get(timeout=0.5)
            except queue.Empty:
                continue
            model = model_of(keys, sample_key)
            if model is None:
                continue
            try:
                message = decode(payload, model, sample_key)
            except MessageError as error:
                print(f"bad message: {error}", file=sys.stderr)
                continue
            if args.json:
                line = json.dumps({"key": sample_key, **message_dict(message, args.full)})
            else:
                line = message_line(sample_key, message, args.full)
            print(line, flush=True)
            printed += 1
        subscriber.undeclare()
    finally:
        session.close()
    return 0
