"""The command line's sessions on a running stack: ``navstack up``/``run`` watch theirs, and the
tools (goal, status, echo, Foxglove) join one as clients. A failure to connect is a
:class:`NoStackError` (exit code 1) in one line. Starting a stack instance is ``deploy.stack``.
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from deploy.stack import connect_endpoint
from navstack.errors import NoStackError, UsageError
from shared.runtime.zenoh_config import CONNECT_TIMEOUT_S, ConfigError, open_session


def monitor_session(zenoh_listen: str, secrets: Path | None = None) -> zenoh.Session:
    """The command line's own session: a client of the stack's router, as ``navstack`` with ``secrets``."""
    connect = connect_endpoint(zenoh_listen)
    try:
        return open_session(
            "client",
            connect=[connect],
            config_file=secrets / "stack" / "navstack.json5" if secrets else None,
            connect_timeout_s=CONNECT_TIMEOUT_S,
        )
    except zenoh.ZError:
        raise NoStackError(
            f"waited {CONNECT_TIMEOUT_S:.0f} s for the stack's router at {connect}: not up, or it refused the log-in"
        ) from None


def client_session(connect: str, config_file: Path | None = None) -> zenoh.Session:
    """The session of a tool (goal, status, echo, Foxglove): a client of the stack's router, with
    its own identity when ``config_file`` (JSON5: credentials, TLS) is given."""
    try:
        return open_session("client", [connect], config_file=config_file)
    except ConfigError as error:
        raise UsageError(str(error)) from None
    except zenoh.ZError:
        raise NoStackError(f"no Zenoh router at {connect}: is the stack up?") from None
