"""``navstack bench foxglove``: what the Foxglove bridge costs a lock-step episode.

One stack instance (router, sim, services) runs the same lock-step episode in rounds, each round
once per mode, interleaved so that the machine's load drifts over all modes alike:

- ``off``: no bridge;
- ``server_no_client``: the live WebSocket server up, no client connected;
- ``recording``: an MCAP recording of every channel.

Figures: the episode's wall-clock seconds per mode (median over the rounds) and their ratio to
``off``; ``identical_trajectories`` says whether every episode's trajectory and command digests
are the same (a lock-step episode must not depend on who listens).
"""

from __future__ import annotations

import socket
import statistics
import tempfile
from pathlib import Path
from typing import Any

from deploy.stack import AliveWatcher, connect_endpoint, launch_variables, make_supervisor
from navstack.errors import UsageError
from navstack.foxglove_bridge import FoxgloveBridge
from navstack.mission import episode_timeout_s, params_toml, request_episode
from navstack.stack import client_session
from shared.params import load_params
from shared.schemas import EpisodeRequest, StackKeys
from shared.schemas.keys import SERVICES
from shared.worlds import WorldError, load_world

MODES = ("off", "server_no_client", "recording")


def _free_endpoint() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def bench_foxglove(world_ref: str, task_name: str | None, rounds: int) -> dict[str, Any]:
    try:
        world = load_world(world_ref)
        task = world.task(task_name) if task_name else world.suite("smoke")[0]
    except WorldError as error:
        raise UsageError(str(error)) from None
    params = load_params(None)
    listen = _free_endpoint()
    keys = StackKeys("bench")
    with tempfile.TemporaryDirectory(prefix="navstack-bench-") as tmp:
        supervisor = make_supervisor("sim", launch_variables(keys.namespace, listen, None, False), Path(tmp) / "logs")
        supervisor.start()
        session = client_session(connect_endpoint(listen))
        try:
            missing = AliveWatcher(session, keys).wait_for(SERVICES, 60.0, supervisor)
            if missing:
                raise UsageError(f"services not alive after 60 s: {', '.join(sorted(missing))}")
            request = EpisodeRequest(world=world_ref, task=task.name, params_toml=params_toml(params))
            walls: dict[str, list[float]] = {mode: [] for mode in MODES}
            digests: set[tuple[str, str]] = set()
            for _ in range(rounds):
                for mode in MODES:
                    bridge = None
                    if mode != "off":
                        bridge = FoxgloveBridge(
                            client_session(connect_endpoint(listen)), keys, params.robot.footprint()
                        )
                        if mode == "recording":
                            bridge.record(Path(tmp) / "bench.mcap")
                        else:
                            bridge.serve("127.0.0.1", 0)
                    try:
                        result = request_episode(session, keys, request, episode_timeout_s(task, False))
                    finally:
                        if bridge is not None:
                            bridge.close()
                    if result.stack_failure:
                        raise UsageError(f"episode failed: {result.stack_failure}")
                    walls[mode].append(result.wall_s)
                    digests.add((result.trajectory_digest, result.command_digest))
        finally:
            session.close()
            supervisor.stop()
    off = statistics.median(walls["off"])
    return {
        "world": world.name,
        "task": task.name,
        "rounds": rounds,
        "episode_wall_s": {mode: round(statistics.median(w), 3) for mode, w in walls.items()},
        "ratio_to_off": {mode: round(statistics.median(w) / off, 3) for mode, w in walls.items()},
        "episode_wall_s_all": {mode: [round(v, 3) for v in w] for mode, w in walls.items()},
        "identical_trajectories": len(digests) == 1,
    }
