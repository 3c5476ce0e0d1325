"""``navstack bench sim|mpc|grid|stack|foxglove``: benchmarks that print figures (and write JSON when asked)."""

from __future__ import annotations

import argparse
import json
import sys

from navstack.errors import UsageError
from navstack.foxglove_bench import bench_foxglove
from navstack.stack_bench import bench_stack, print_summary
from services.mapper.bench import bench_grid
from services.mpc.bench import bench_mpc
from services.sim.bench import bench_sim, scripted_scans
from shared.worlds import WorldError, load_world


def bench(args: argparse.Namespace) -> int:
    if args.bench == "sim":
        try:
            figures = bench_sim(world=args.world)
        except WorldError as error:
            raise UsageError(str(error)) from None
    elif args.bench == "grid":
        try:
            world = load_world(args.world)
        except WorldError as error:
            raise UsageError(str(error)) from None
        figures = bench_grid(world.name, scripted_scans(world))
    elif args.bench == "stack":
        figures = bench_stack(args.world, args.suite, args.solver, args.params, log_dir=args.log_dir)
        print(print_summary(figures), file=sys.stderr)
    elif args.bench == "foxglove":
        figures = bench_foxglove(args.world, args.task, args.rounds)
    else:
        figures = bench_mpc(json_out=None)
    print(json.dumps(figures, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2))
    return 0
