"""``navstack bench stack``: a lock-step suite through the real processes, timed end to end.

One stack instance (router, sim, the seven services, as ``navstack run`` starts them) runs every
task of a suite in lock-step. Figures:

- ``rtf``: simulated seconds over wall-clock seconds of the episodes (each from its request to
  its result);
- ``sim_s_per_cpu_s``: simulated seconds per CPU-second of every process of the instance, the
  router included (read from ``/proc/<pid>/stat``, user + system, all threads);
- ``cpu_ms_per_sim_s``: CPU milliseconds per simulated second of each process;
- ``tick_ms``: the wall-clock critical path of a tick, split into stages. Every message carries
  when it was sent and how long its producer computed it (``Header.sent_s``, ``Header.work_ms``;
  the sim's own account rides on ``Clock``). A tick runs from the moment the sim has the
  previous tick's command to the moment it has this one's; walking back from ``cmd_vel`` through
  the input that arrived last at each stage gives the chain that decided the tick's length.
  Each stage's compute on that chain is its share; every gap between a message's sending and
  the start of the work it fed (the router, decoding, queueing) is ``transport``. So the stages
  of a tick add up to its ``total``. Per stage: ``median`` and ``p90`` over the ticks where the
  stage is on the chain, ``mean`` over all ticks (the means add up to the mean ``total``) and
  ``ticks``, how many ticks it was on the chain.

The bench's own client (it takes the small messages of every stage, not the clouds) is not part
of the instance; its CPU is reported on its own (``bench_cpu_ms_per_sim_s``).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import tomli_w
import zenoh

from deploy.stack import (
    AliveWatcher,
    free_loopback_endpoint,
    launch_variables,
    make_supervisor,
    run_log_dir,
    wait_for_queryable,
)
from deploy.supervisor import Supervisor
from navstack.errors import UsageError
from navstack.mission import episode_timeout_s, params_toml, request_episode
from navstack.stack import monitor_session
from shared.params import ParamsError, StackParams, load_params
from shared.runtime.clock import ticks
from shared.schemas import EpisodeRequest, StackKeys
from shared.schemas.keys import SERVICES
from shared.worlds import WorldError, load_world

STAGES = ("sim_step", "scan", "odom", "grid", "graph", "plan", "mpc", "tracker", "monitor", "transport")
SIM_SOURCES = ("odom_raw", "cloud", "goal")  # published by the sim itself
STARTUP_TIMEOUT_S = 180.0
NAMESPACE = "bench"


def stage_graph(params: StackParams) -> dict[str, tuple[str, list[tuple[str, int]]]]:
    """Per message kind: the stage that produces it and its inputs as (kind, producer period in
    ticks), the lock-step DAG of one tick (``Loop.needs`` of each service)."""
    cloud = ticks(0.1)
    mpc = ticks(params.mpc.dt)
    graph = ticks(params.graph.period_s)
    return {
        "cmd_vel": ("monitor", [("cmd_raw", 1), ("pose", 1), ("cloud", cloud)]),
        "cmd_raw": ("tracker", [("pose", 1), ("plan", mpc)]),
        "plan": ("mpc", [("pose", 1), ("cloud", mpc), ("path", mpc)]),
        "path": ("plan", [("pose", 1), ("grid", cloud), ("graph", graph), ("goal", 1)]),
        "graph": ("graph", [("grid", cloud)]),  # the mapper makes it right after the grid of its tick
        "grid": ("grid", [("cloud", cloud), ("pose", 1), ("goal", 1)]),
        "pose": ("odom", [("odom_raw", 1)]),
    }


@dataclass
class EpisodeStamps:
    """The stamps of one episode: per kind and tick (sent_s, work_ms); the sim's clock per tick."""

    sent: dict[str, dict[int, tuple[float, float]]] = field(default_factory=lambda: defaultdict(dict))
    clocks: dict[int, dict[str, Any]] = field(default_factory=dict)

    def sent_s(self, kind: str, tick: int) -> float | None:
        if kind in SIM_SOURCES:
            clock = self.clocks.get(tick)
            if clock is None:
                return None
            value = {"odom_raw": clock["odom_sent_s"], "cloud": clock["cloud_sent_s"], "goal": clock["started_s"]}[kind]
            return float(value) if value > 0.0 else None
        stamp = self.sent[kind].get(tick)
        return stamp[0] if stamp is not None and stamp[0] > 0.0 else None


def critical_path(stamps: EpisodeStamps, graph: dict[str, tuple[str, list[tuple[str, int]]]]) -> list[dict[str, float]]:
    """Per tick (each tick the next tick's clock closes), the milliseconds of each stage on the
    chain that ended it and ``total``; ticks with a missing stamp are left out."""
    out: list[dict[str, float]] = []
    for tick in sorted(stamps.clocks):
        following = stamps.clocks.get(tick + 1)
        begun = stamps.clocks[tick]["started_s"]
        if following is None or not begun or tick not in stamps.sent["cmd_vel"]:
            continue
        end = float(following["started_s"])
        split = dict.fromkeys(STAGES, 0.0)
        split["transport"] = (end - stamps.sent["cmd_vel"][tick][0]) * 1e3
        kind, at = "cmd_vel", tick
        complete = True
        while kind not in SIM_SOURCES:
            stage, inputs = graph[kind]
            sent, work_ms = stamps.sent[kind][at]
            split[stage] += work_ms
            candidates = [(stamps.sent_s(k, at - at % p), k, at - at % p) for k, p in inputs]
            known = [c for c in candidates if c[0] is not None]
            if len(known) < len(candidates):
                complete = False
                break
            pred_sent, kind, at = max(known, key=lambda c: c[0] or 0.0)
            split["transport"] += max(0.0, (sent - work_ms / 1e3 - (pred_sent or 0.0)) * 1e3)
        if not complete:
            continue
        clock = stamps.clocks[at]
        sim_ms = ((stamps.sent_s(kind, at) or begun) - begun) * 1e3
        scan = float(clock["scan_ms"]) if kind == "cloud" else 0.0
        split["scan"] += scan
        split["sim_step"] += max(0.0, sim_ms - scan)
        split["total"] = (end - begun) * 1e3
        out.append(split)
    return out


class StampRecorder:
    """Keeps the raw payloads of the small per-stage keys (decoded after each episode, so the
    callbacks cost next to nothing while the stack runs)."""

    KINDS = ("pose", "grid", "graph", "path", "plan", "cmd_raw", "cmd_vel")

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self._lock = threading.Lock()
        self._payloads: list[tuple[str, bytes]] = []
        self._subscribers = [session.declare_subscriber(getattr(keys, kind), self._keeper(kind)) for kind in self.KINDS]
        self._subscribers.append(session.declare_subscriber(keys.clock, self._keeper("clock")))

    def _keeper(self, kind: str) -> Any:
        def keep(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with self._lock:
                self._payloads.append((kind, payload))

        return keep

    def take(self, episode: int) -> EpisodeStamps:
        """The stamps of ``episode`` received so far (everything older is dropped)."""
        with self._lock:
            payloads, self._payloads = self._payloads, []
        stamps = EpisodeStamps()
        for kind, payload in payloads:
            with contextlib.suppress(ValueError, TypeError, KeyError, msgpack.ExtraData):
                data = msgpack.unpackb(payload, raw=False)
                if kind == "clock":
                    if data["episode"] == episode:
                        stamps.clocks[int(data["tick"])] = data
                    continue
                header = data["header"]
                if header["episode"] == episode and header["tick"] >= 0:
                    stamps.sent[kind][int(header["tick"])] = (
                        float(header.get("sent_s", 0.0)),
                        float(header.get("work_ms", 0.0)),
                    )
        return stamps


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process, all its threads (None once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_by_process(supervisor: Supervisor) -> dict[str, tuple[int, float]]:
    """(pid, CPU seconds) of each running child of the instance."""
    out: dict[str, tuple[int, float]] = {}
    for child in supervisor.children:
        pid = child.pid
        if pid is not None and (cpu := process_cpu_s(pid)) is not None:
            out[child.spec.name] = (pid, cpu)
    return out


def _stats(values: list[float], ticks_total: int) -> dict[str, float]:
    on = [v for v in values if v > 0.0]
    if not on:
        return {"median": 0.0, "p90": 0.0, "mean": 0.0, "ticks": 0}
    return {
        "median": round(float(np.median(on)), 3),
        "p90": round(float(np.percentile(on, 90)), 3),
        "mean": round(float(sum(on) / max(ticks_total, 1)), 3),
        "ticks": len(on),
    }


def bench_params(params_file: Path | None, solver: str | None) -> StackParams:
    params = load_params(params_file)
    if solver is None:
        return params
    data = params.model_dump()
    data["mpc"]["solver"] = solver
    return StackParams.model_validate(data)


def bench_stack(
    world_ref: str = "E2",
    suite: str = "all",
    solver: str | None = None,
    params_file: Path | None = None,
    seed: int = 0,
    log_dir: Path = Path("logs"),
) -> dict[str, Any]:
    """The figures of one suite (module docstring). The services log to
    ``log_dir/bench/<start>-<pid>/`` (as ``navstack run``'s do), beside the params file they ran,
    kept so that a stalled or failed episode can be looked into; the figures name the folder
    (``logs``)."""
    try:
        world = load_world(world_ref)
        tasks = world.suite(suite)
        params = bench_params(params_file, solver)
    except (WorldError, ParamsError) as error:
        raise UsageError(str(error)) from None
    if not tasks:
        raise UsageError(f"world {world.name} has no tasks in suite {suite!r}")
    keys = StackKeys(NAMESPACE)
    listen = free_loopback_endpoint()
    load_before = os.getloadavg()
    logs = run_log_dir(log_dir, NAMESPACE)
    logs.mkdir(parents=True, exist_ok=True)
    params_path = logs / "params.toml"  # beside the logs: what the services ran with
    params_path.write_text(tomli_w.dumps(params.model_dump()))  # the services build this NLP at start
    variables = launch_variables(keys.namespace, listen, params_path, False, world_ref)
    supervisor = make_supervisor("sim", variables, logs)
    supervisor.start()
    session = monitor_session(listen)
    try:
        missing = AliveWatcher(session, keys).wait_for(SERVICES, STARTUP_TIMEOUT_S, supervisor)
        if missing or not wait_for_queryable(session, keys.episode_run, STARTUP_TIMEOUT_S):
            raise UsageError(
                f"services not up after {STARTUP_TIMEOUT_S:.0f} s: {', '.join(sorted(missing))} (logs in {logs})"
            )
        recorder = StampRecorder(session, keys)
        graph = stage_graph(params)
        episodes: list[dict[str, Any]] = []
        splits: list[dict[str, float]] = []
        cpu: dict[str, float] = defaultdict(float)
        own_cpu = 0.0
        episode_no = 0
        for task in tasks:
            request = EpisodeRequest(world=world_ref, task=task.name, seed=seed, params_toml=params_toml(params))
            before = cpu_by_process(supervisor)
            own_before = sum(os.times()[:2])
            wall0 = time.monotonic()
            result = request_episode(session, keys, request, episode_timeout_s(task, False))
            wall = time.monotonic() - wall0
            own_cpu += sum(os.times()[:2]) - own_before
            after = cpu_by_process(supervisor)
            for name, (pid, used) in after.items():
                if name in before and before[name][0] == pid:
                    cpu[name] += used - before[name][1]
            episode_no = result.episode
            time.sleep(0.05)  # the last stamps of the episode are on their way
            splits.extend(critical_path(recorder.take(episode_no), graph))
            episodes.append(
                {
                    "task": task.name,
                    "success": result.success,
                    "stack_failure": result.stack_failure,
                    "sim_s": result.elapsed_s,
                    "wall_s": round(wall, 3),
                    "rtf": round(result.elapsed_s / wall, 3) if wall > 0 else None,
                    "trajectory_digest": result.trajectory_digest,
                    "command_digest": result.command_digest,
                }
            )
    finally:
        session.close()
        supervisor.stop()
    sim_s = sum(e["sim_s"] for e in episodes)
    wall_s = sum(e["wall_s"] for e in episodes)
    cpu_s = sum(cpu.values())
    return {
        "world": world.name,
        "suite": suite,
        "solver": params.mpc.solver,
        "tasks": len(episodes),
        "sim_s": round(sim_s, 3),
        "wall_s": round(wall_s, 3),
        "cpu_s": round(cpu_s, 3),
        "rtf": round(sim_s / wall_s, 3),
        "sim_s_per_cpu_s": round(sim_s / cpu_s, 3) if cpu_s > 0 else None,
        "cpu_ms_per_sim_s": {name: round(used * 1e3 / sim_s, 2) for name, used in sorted(cpu.items())},
        "bench_cpu_ms_per_sim_s": round(own_cpu * 1e3 / sim_s, 2),
        "tick_ms": {stage: _stats([s[stage] for s in splits], len(splits)) for stage in (*STAGES, "total")},
        "ticks_timed": len(splits),
        "logs": str(logs),
        "load_average": {"before": [round(v, 2) for v in load_before], "after": [round(v, 2) for v in os.getloadavg()]},
        "episodes": episodes,
    }


def print_summary(figures: dict[str, Any]) -> str:
    """A few lines for the terminal (the JSON has everything)."""
    lines = [
        f"{figures['world']} {figures['suite']} ({figures['tasks']} tasks, {figures['solver']}): "
        f"{figures['sim_s']:.1f} sim s in {figures['wall_s']:.1f} wall s, rtf {figures['rtf']:.2f}, "
        f"{figures['sim_s_per_cpu_s']} sim s per CPU s",
        "CPU ms per sim s: " + ", ".join(f"{k} {v:.0f}" for k, v in figures["cpu_ms_per_sim_s"].items()),
        "tick ms (mean / median / p90 on the chain): "
        + ", ".join(
            f"{stage} {s['mean']:.2f}/{s['median']:.2f}/{s['p90']:.2f}" for stage, s in figures["tick_ms"].items()
        ),
    ]
    failed = [f"{e['task']} ({e['stack_failure'] or 'no success'})" for e in figures["episodes"] if not e["success"]]
    if failed:
        lines.append(f"not successful: {', '.join(failed)}")
    lines.append(f"logs in {figures['logs']}")
    return "\n".join(lines)
