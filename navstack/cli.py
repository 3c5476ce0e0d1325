"""``navstack``: the command line of the navigation stack.

Every subcommand parses here and runs in the module that owns its concept. A bad argument or a
missing file prints one line saying what is wrong and exits 2; no traceback reaches the user.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from navstack.errors import NoStackError, UsageError
from navstack.eval_journal import JOURNAL_NAME
from services.tuner.farm import FarmError
from shared.geometry import parse_pose
from shared.runtime.zenoh_config import DEFAULT_ENDPOINT
from shared.schemas.messages import PLANT_NAMES

FARM_ENDPOINT = "tcp/127.0.0.1:7450"  # services.tuner.farm.DEFAULT_FARM_ENDPOINT
FOXGLOVE_PORT = 8765  # Foxglove's usual WebSocket port


def _version() -> str:
    try:
        return importlib.metadata.version("navstack")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


class _Formatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        flag = action.nargs == 0  # store_true and the like: off unless given
        if not action.option_strings or flag or action.required or "default" in text:
            return text
        return f"{text} (default: {'none' if action.default is None else '%(default)s'})"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)
        # "-5,-8" is a pose, not an option: anything starting with "-" and a digit is a value.
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return path


def _existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"no such folder: {text}")
    return path


def _pose(text: str) -> tuple[float, ...]:
    try:
        return parse_pose(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _positive_float(text: str) -> float:
    value = _number(text)
    if not value > 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _fraction(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {value}")
    return value


def _slot_count(text: str) -> int:
    value = _positive_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("expected at least 1")
    return value


def _share(text: str) -> float:
    """A share in [0, 1], both ends included (none, all)."""
    value = _number(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value}")
    return value


def _add_study(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument("--study", required=required, help="Optuna study name")
    parser.add_argument(
        "--storage",
        default="sqlite:///study.db",
        help="Optuna storage URL: sqlite:///FILE or postgresql://USER:PW@HOST/DB",
    )
    parser.add_argument(
        "--base-params",
        type=_existing_file,
        help="params TOML the tuned theta replaces values in (default: built-in baseline)",
    )


def _add_zenoh(parser: argparse.ArgumentParser, default_listen: str | None) -> None:
    parser.add_argument(
        "--zenoh-listen",
        default=default_listen,
        help=f"endpoint of the stack's Zenoh router (default {default_listen or 'a free port on 127.0.0.1'})",
    )
    parser.add_argument("--namespace", default="nav", help="key prefix of this stack instance (default nav)")
    parser.add_argument(
        "--secrets",
        type=_existing_dir,
        help="log-ins and access control on the router (deploy/farm/make-secrets.sh DIR; default: none)",
    )


def _add_client(parser: argparse.ArgumentParser) -> None:
    """Options of a tool that joins a running stack."""
    parser.add_argument("--namespace", default="nav", help="key prefix of the stack instance (default nav)")
    parser.add_argument(
        "--zenoh-connect",
        default=DEFAULT_ENDPOINT,
        help=f"endpoint of the stack's Zenoh router (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--zenoh-config", type=_existing_file, help="Zenoh JSON5 config of this tool's session (credentials, TLS)"
    )


def _port(text: str) -> int:
    value = _positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port (0-65535), got {value}")
    return value


def _add_foxglove(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--foxglove",
        type=_port,
        nargs="?",
        const=FOXGLOVE_PORT,
        metavar="PORT",
        help=f"serve the stack live to Foxglove over WebSocket on PORT (default {FOXGLOVE_PORT}; off unless given)",
    )
    parser.add_argument(
        "--foxglove-host", default="127.0.0.1", help="address the Foxglove server listens on (default 127.0.0.1)"
    )
    parser.add_argument(
        "--foxglove-zenoh-config",
        type=_existing_file,
        help="Zenoh JSON5 config of the Foxglove bridge's session, its own credentials (default: none)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="navstack", description="Map-free navigation stack with a self-tuning nonlinear MPC.")
    parser.add_argument("--version", action="version", version=f"navstack {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    up = sub.add_parser("up", help="start a launch profile's services under the supervisor")
    up.add_argument("--profile", default="sim", help="launch profile in deploy/launch (sim, go2, ...)")
    up.add_argument("--world", help="world name or file for the sim profile (default: E2)")
    up.add_argument(
        "--params",
        type=_existing_file,
        help="stack params TOML (default: the profile's default_params, else the built-in baseline)",
    )
    up.add_argument("--realtime", action="store_true", help="wall-clock loops instead of lock-step")
    up.add_argument(
        "--log-dir", type=Path, default=Path("logs"), help="LOG_DIR/<namespace>/<start>-<pid>/<service>.log"
    )
    up.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    up.add_argument(
        "--start", type=_pose, help="sim profile: where the robot stands, x,y[,yaw] (default: the world's spawn)"
    )
    up.add_argument(
        "--episodes",
        action="store_true",
        help="sim profile: serve lock-step episodes on <ns>/sim/run instead of one live world taking goals",
    )
    _add_foxglove(up)
    _add_zenoh(up, DEFAULT_ENDPOINT)

    run = sub.add_parser("run", help="run a suite of missions through the real service processes")
    run.add_argument("--world", required=True, help="world name (E1, E2, E3, office, warehouse) or file")
    run.add_argument("--suite", default="all", help="task suite of the world (all, smoke, train, ...)")
    run.add_argument("--params", type=_existing_file, help="stack params TOML (default params/baseline.toml)")
    run.add_argument("--realtime", action="store_true", help="wall-clock instead of lock-step")
    run.add_argument("--seed", type=_positive_int, default=0, help="episode seed")
    run.add_argument(
        "--plant",
        choices=PLANT_NAMES,
        default=PLANT_NAMES[0],
        help="what the sim simulates: nominal, or perturbed (slower robot, noisy odometry and LiDAR, a "
        "pedestrian crossing the route: the E4* column of navstack eval)",
    )
    run.add_argument("--start", type=_pose, help="ad-hoc start x,y[,yaw] (with --goal)")
    run.add_argument("--goal", type=_pose, action="append", help="ad-hoc goal x,y (repeatable, in order)")
    run.add_argument("--json", type=Path, help="write per-task results and a summary as JSON")
    run.add_argument("--png", type=Path, help="write one picture per task into this folder")
    run.add_argument(
        "--record", type=Path, help="record the run to an MCAP file: Foxglove schemas and raw messages, sim time"
    )
    _add_foxglove(run)
    run.add_argument(
        "--log-dir", type=Path, default=Path("logs"), help="LOG_DIR/<namespace>/<start>-<pid>/<service>.log"
    )
    _add_zenoh(run, None)

    goal = sub.add_parser("goal", help="send a goal to a running stack (and follow it with --wait)")
    goal.add_argument(
        "pose",
        type=_pose,
        metavar="X,Y[,YAW]",
        help="goal in the map frame [m, m, rad]; the stack stops at X,Y at any heading",
    )
    goal.add_argument("--tolerance", type=_positive_float, default=0.5, help="reached within this distance [m]")
    goal.add_argument("--wait", action="store_true", help="show progress; exit 0 when reached, 1 on failure")
    goal.add_argument(
        "--stall-timeout",
        type=_positive_float,
        default=5.0,
        help="--wait: fail when no pose arrives for this many seconds",
    )
    goal.add_argument(
        "--progress-timeout",
        type=_positive_float,
        default=30.0,
        help="--wait: fail when the distance left has not shrunk by 0.1 m for this many seconds",
    )
    _add_client(goal)
    cancel = sub.add_parser("cancel", help="drop the goal of a running stack: the robot stops")
    _add_client(cancel)
    status = sub.add_parser("status", help="health of a running stack's services")
    status.add_argument("--watch", action="store_true", help="refresh until Ctrl-C")
    status.add_argument("--json", action="store_true", help="print one JSON object (a line per refresh)")
    status.add_argument("--window", type=_positive_float, default=2.0, help="seconds to listen before reporting")
    _add_client(status)
    echo = sub.add_parser("echo", help="print the messages of a key, as ros2 topic echo")
    echo.add_argument("key", help="key under the namespace (odom/pose, sensors/cloud, health/mapper, ...)")
    echo.add_argument("--count", type=_slot_count, help="exit after this many messages (default: until Ctrl-C)")
    echo.add_argument("--json", action="store_true", help="one JSON object per line")
    echo.add_argument("--full", action="store_true", help="print large arrays in full instead of a summary")
    _add_client(echo)

    tune = sub.add_parser("tune", help="Bayesian tuning of the MPC weights over a farm of sim+stack workers")
    _add_study(tune, required=False)  # required by the tuning run, checked there (report has its own)
    tune.add_argument("--trials", type=_positive_int, help="finish when the study holds this many COMPLETE trials")
    tune.add_argument(
        "--suite",
        default="train",
        help="task suite of the worlds (default train: E1+E2), or a train set (train+clutter: E1+E2 train "
        "and clutter-train seeds 100-107); the clutter evaluation seeds and E3 are refused",
    )
    tune.add_argument("--world", help="one world instead of the tuning worlds (default: E1+E2)")
    tune.add_argument("--seed", type=_positive_int, default=0, help="sampler and episode seed (default 0)")
    tune.add_argument(
        "--workers",
        type=_positive_int,
        default=1,
        help="local worker processes to start (default 1; 0: only remote workers)",
    )
    tune.add_argument("--slots", type=_slot_count, default=1, help="sim+stack slots per local worker (default 1)")
    farm = tune.add_mutually_exclusive_group()
    farm.add_argument(
        "--listen", default=FARM_ENDPOINT, help=f"be the farm router, listening here (default {FARM_ENDPOINT})"
    )
    farm.add_argument("--connect", help="join an existing farm router instead")
    tune.add_argument(
        "--zenoh-config",
        type=_existing_file,
        help="Zenoh JSON5 config of the tuner's session (deploy/farm/router-auth.json5)",
    )
    tune.add_argument(
        "--worker-config",
        type=_existing_file,
        action="append",
        help="Zenoh JSON5 config of a local worker, once per worker (make-secrets.sh: worker-<id>.json5)",
    )
    tune.add_argument("--log-dir", type=Path, default=Path("logs/farm"), help="local workers' logs")
    tune.add_argument(
        "--verify-fraction",
        type=_share,
        default=0.1,
        help="share of jobs re-run on another worker to catch a lying one (default 0.1; the best trial's always)",
    )
    tune.add_argument(
        "--verify-tolerance",
        type=_share,
        default=0.02,
        help="score difference a re-run on another host may show (default 0.02; same host: every field, to 1e-9)",
    )
    tune.add_argument(
        "--storage-retry",
        type=_positive_float,
        default=300.0,
        metavar="SECONDS",
        help="how long to keep retrying an unreachable study storage before giving up (default 300)",
    )
    tune_sub = tune.add_subparsers(dest="tune_command", parser_class=_Parser)
    report = tune_sub.add_parser("report", help="convergence and sensitivity plots, best params file")
    _add_study(report)
    report.add_argument("--out", type=Path, required=True, help="folder for the report")

    worker = sub.add_parser("worker", help="serve tuning jobs with K sim+stack slots")
    worker.add_argument("--connect", default=FARM_ENDPOINT, help=f"farm router endpoint (default {FARM_ENDPOINT})")
    worker.add_argument("--slots", type=_slot_count, default=1, help="sim+stack instances (default 1)")
    worker.add_argument("--id", help="worker id, one key segment (default <host>-<pid>)")
    worker.add_argument(
        "--zenoh-config", type=_existing_file, help="Zenoh JSON5 config of the farm link (credentials, TLS CA)"
    )
    worker.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        help="seconds to keep trying to reach the farm router (default 30)",
    )
    worker.add_argument("--profile", default="sim", help="launch profile of a slot (default sim)")
    worker.add_argument("--log-dir", type=Path, default=Path("logs/farm"), help="slot logs go to DIR/<id>/<slot>")
    worker.add_argument(
        "--fault-lie",
        action="store_true",
        help="fault injection for tests: report every episode better than it ran (the farm must catch it)",
    )

    evaluate = sub.add_parser("eval", help="compare params sets on worlds through the farm (Table I)")
    evaluate.add_argument(
        "--params",
        action="append",
        required=True,
        metavar="NAME=FILE",
        help="a params set (repeatable; the change row compares the second with the first)",
    )
    evaluate.add_argument("--worlds", default="E1,E2,E3", help="comma-separated worlds (default E1,E2,E3)")
    evaluate.add_argument("--suite", default="all", help="task suite of every world (default all)")
    evaluate.add_argument("--repeats", type=_slot_count, default=1, help="seeds per task: seed, seed+1, ...")
    evaluate.add_argument(
        "--family-repeats",
        type=_slot_count,
        help="seeds per task in a family of generated worlds such as clutter (default --repeats: its "
        "worlds already vary what seeds would)",
    )
    evaluate.add_argument("--seed", type=_positive_int, default=0, help="first episode seed (default 0)")
    evaluate.add_argument("--out", type=Path, required=True, help="report folder (results.json, report.md, PNGs)")
    evaluate.add_argument(
        "--perturbed",
        nargs="?",
        const="E2",
        metavar="WORLD",
        help="also run WORLD (default E2) under the perturbed plant: the E4* column",
    )
    evaluate.add_argument("--study", help="the tuning study behind the params: its convergence and sensitivity")
    evaluate.add_argument("--storage", default="sqlite:///study.db", help="Optuna storage URL of --study")
    eval_farm = evaluate.add_mutually_exclusive_group()
    eval_farm.add_argument("--connect", help="use the workers of the farm router at this endpoint")
    eval_farm.add_argument(
        "--workers", type=_slot_count, default=1, help="local worker processes, one slot each (default 1)"
    )
    evaluate.add_argument(
        "--zenoh-config", type=_existing_file, help="Zenoh JSON5 config of the farm link (with --connect)"
    )
    evaluate.add_argument("--log-dir", type=Path, default=Path("logs/eval"), help="local workers' logs")
    evaluate.add_argument(
        "--fresh",
        action="store_true",
        help=f"run every episode, also those in the journal OUT/{JOURNAL_NAME} (default: a stopped eval "
        "resumes, running only the episodes the same code has not finished)",
    )

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench_sub = bench.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    bench_sim = bench_sub.add_parser("sim", help="LiDAR ray casting and sim stepping speed")
    bench_sim.add_argument("--world", default="E2", help="world to cast rays in")
    bench_sim.add_argument("--json", type=Path, help="also write the figures as JSON here")
    bench_mpc = bench_sub.add_parser("mpc", help="closed-loop MPC solvers side by side")
    bench_mpc.add_argument("--json", type=Path, help="also write the figures as JSON here")
    bench_grid = bench_sub.add_parser("grid", help="occupancy grid per scan: scan only, bridging, memory")
    bench_grid.add_argument("--world", default="E2", help="world whose scans are mapped")
    bench_grid.add_argument("--json", type=Path, help="also write the figures as JSON here")
    bench_stack = bench_sub.add_parser(
        "stack", help="a lock-step suite through the real processes: real-time factor, CPU per process, tick split"
    )
    bench_stack.add_argument("--world", default="E2", help="world of the suite")
    bench_stack.add_argument("--suite", default="all", help="task suite of the world")
    bench_stack.add_argument("--solver", choices=("ipopt", "rti"), help="MPC solver (default: the params file's)")
    bench_stack.add_argument("--params", type=_existing_file, help="stack params TOML (default params/baseline.toml)")
    bench_stack.add_argument("--json", type=Path, help="also write the figures as JSON here")
    bench_stack.add_argument(
        "--log-dir", type=Path, default=Path("logs"), help="LOG_DIR/bench/<start>-<pid>/<service>.log"
    )
    bench_fox = bench_sub.add_parser(
        "foxglove", help="a lock-step episode without, with a client-less server, recording"
    )
    bench_fox.add_argument("--world", default="E2", help="world of the episode")
    bench_fox.add_argument("--task", help="task of the episode (default: the world's smoke task)")
    bench_fox.add_argument("--rounds", type=_slot_count, default=3, help="episodes per mode, interleaved")
    bench_fox.add_argument("--json", type=Path, help="also write the figures as JSON here")

    world = sub.add_parser("world", help="inspect world files")
    world_sub = world.add_subparsers(dest="world_command", required=True, parser_class=_Parser)
    info = world_sub.add_parser("info", help="obstacle count, bounding box, free space")
    info.add_argument("world", help="world name or file")
    info.add_argument("--json", action="store_true", help="print JSON")
    show = world_sub.add_parser("show", help="draw the world top-down")
    show.add_argument("world", help="world name or file")
    show.add_argument("--png", type=Path, required=True, help="picture to write")
    generate = world_sub.add_parser("generate", help="generate a world (clutter: posts and boxes, a proven route)")
    generate.add_argument("kind", choices=["clutter"], help="generator")
    generate.add_argument("--seed", type=_positive_int, required=True, help="world seed (clutter suite: 0-99)")
    generate.add_argument("--density", type=_fraction, help="fraction of lattice cells filled (default: the seed's)")
    generate.add_argument("--out", type=Path, help="write the world TOML here (default: print it)")
    return parser


def _farm(handler: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """The farm's own error type (one line) as a usage error."""

    def run(args: argparse.Namespace) -> int:
        try:
            return handler(args)
        except FarmError as error:
            raise UsageError(str(error)) from None

    return run


def _handler(args: argparse.Namespace) -> Callable[[argparse.Namespace], int]:
    # Each subcommand's module is imported only when it runs: between them they load heavy
    # dependencies (optuna, matplotlib, casadi, pybullet, the Foxglove SDK) that a quick
    # ``navstack status``, ``goal`` or ``--help`` should not wait for.
    if args.command == "up":
        from navstack.up import up

        return up
    if args.command == "run":
        from navstack.mission import run

        return run
    if args.command == "world":
        from navstack.world_cmd import world

        return world
    if args.command == "bench":
        from navstack.bench import bench

        return bench
    if args.command in ("goal", "cancel"):
        from navstack.goal_cmd import cancel, goal

        return goal if args.command == "goal" else cancel
    if args.command == "status":
        from navstack.status_cmd import status

        return status
    if args.command == "echo":
        from navstack.echo_cmd import echo

        return echo
    if args.command == "tune":
        from services.tuner.tuner import tune_command

        return _farm(tune_command)
    if args.command == "worker":
        from services.tuner.worker import worker_command

        return _farm(worker_command)
    from navstack.evaluate import eval_command

    return eval_command


def join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--start -2.25,3`` as ``--start=-2.25,3``: argparse takes a value that starts with ``-`` (other
    than a plain number) for an option, so negative coordinates would be refused."""
    joined: list[str] = []
    for arg in argv:
        previous = joined[-1] if joined else ""
        if re.match(r"^-[0-9.]", arg) and previous.startswith("--") and "=" not in previous:
            joined[-1] = f"{previous}={arg}"
        else:
            joined.append(arg)
    return joined


def main(argv: Sequence[str] | None = None) -> int:
    command = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(join_negative_values(command))
    args.argv = command  # the exact command, for reports
    try:
        return _handler(args)(args)
    except UsageError as error:
        print(f"navstack {args.command}: {error}", file=sys.stderr)
        return 2
    except NoStackError as error:
        print(f"navstack {args.command}: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("navstack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
