"""The Zenoh router of a stack host: a Python session in router mode, supervised like a service.

Every service, the tuner, the tests and zenoh-bridge-ros2dds connect to its listen endpoint.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from shared.runtime.zenoh_config import DEFAULT_ENDPOINT, ConfigError, open_session


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.router", description=__doc__)
    parser.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=[], help="other routers to connect to")
    parser.add_argument("--zenoh-config", type=Path, help="router JSON5 config (e.g. with authentication)")
    args = parser.parse_args(argv)
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        session = open_session("router", connect=args.connect, listen=listen, config_file=args.zenoh_config)
    except (ConfigError, Exception) as error:  # zenoh raises ZError when the port is taken
        print(f"router: cannot start: {error}", file=sys.stderr)
        return 1
    print(f"router: listening on {', '.join(listen) or 'config endpoints'}", file=sys.stderr, flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
