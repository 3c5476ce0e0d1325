"""The Zenoh router of a stack host: a Python session in router mode, supervised like a service.

Every service, the tuner, the tests and zenoh-bridge-ros2dds connect to its listen endpoint.
With ``--secrets DIR`` (``deploy/farm/make-secrets.sh``) it admits only the stack's identities
(user/password from ``DIR/stack/credentials.txt``), serves TLS on ``tls/`` endpoints with
``DIR/router.pem``, and applies the access control of ``shared.runtime.access`` to the
namespace's keys.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

import zenoh

from shared.runtime.access import access_control
from shared.runtime.signals import stop_on_signals
from shared.runtime.zenoh_config import DEFAULT_ENDPOINT, ConfigError, open_session, session_config
from shared.schemas.keys import DEFAULT_NAMESPACE


def secured_config(config: zenoh.Config, secrets: Path, namespace: str, ros_namespace: str, robot: bool) -> None:
    """Authentication, TLS and access control from the secrets folder, in place."""
    missing = [p for p in ("stack/credentials.txt", "router.pem", "router.key") if not (secrets / p).is_file()]
    if missing:
        raise ConfigError(f"{secrets}: no {', '.join(missing)} (run deploy/farm/make-secrets.sh {secrets})")
    secrets = secrets.resolve()
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(secrets / "stack/credentials.txt")))
    config.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(secrets / "router.pem")))
    config.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(secrets / "router.key")))
    config.insert_json5("access_control", json.dumps(access_control(namespace, ros_namespace, robot)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.router", description=__doc__)
    parser.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=[], help="other routers to connect to")
    parser.add_argument("--zenoh-config", type=Path, help="router JSON5 config (e.g. with authentication)")
    parser.add_argument("--secrets", type=Path, help="log-ins, TLS and access control from this folder")
    parser.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="the stack instance the access control is for")
    parser.add_argument("--ros-namespace", default="", help="the bridge's ROS namespace (as ros2_adapter's)")
    parser.add_argument("--robot", action="store_true", help="a robot: no identity may publish as the sim")
    args = parser.parse_args(argv)
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    stop = threading.Event()
    stop_on_signals(stop.set)
    try:
        if args.secrets is None:
            session = open_session("router", connect=args.connect, listen=listen, config_file=args.zenoh_config)
        else:
            config = session_config("router", args.connect, listen, args.zenoh_config)
            secured_config(config, args.secrets, args.namespace, args.ros_namespace, args.robot)
            session = zenoh.open(config)
    except (ConfigError, Exception) as error:  # zenoh raises ZError when the port is taken
        print(f"router: cannot start: {error}", file=sys.stderr)
        return 1
    secured = f" (log-ins and access control from {args.secrets})" if args.secrets else ""
    print(f"router: listening on {', '.join(listen) or 'config endpoints'}{secured}", file=sys.stderr, flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
