"""``navstack world info|show|generate``: inspect a world file or a named world, or generate one."""

from __future__ import annotations

import argparse
import json
import sys

import tomli_w

from navstack.errors import UsageError
from services.sim import clutter
from services.sim.world import WorldError, parse_world


def generate(args: argparse.Namespace) -> int:
    """Generate a clutter world (its route proven), check that it loads, write or print its TOML."""
    try:
        generated = clutter.generate(args.seed, density=args.density)
        data = clutter.world_data(generated, custom_density=args.density is not None)
        parse_world(data, "generated world")
    except (clutter.ClutterError, WorldError) as error:
        raise UsageError(str(error)) from None
    text = tomli_w.dumps(data)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    except OSError as error:
        raise UsageError(f"cannot write {args.out}: {error.strerror}") from None
    layout = generated.layout
    print(
        f"wrote {args.out}: {data['world']['name']}, density {generated.density:.3f}, {len(layout.posts)} posts, "
        f"{len(layout.boxes)} boxes, attempt {generated.attempt}, reference route {generated.route.length_m:.2f} m"
    )
    return 0


def world(args: argparse.Namespace) -> int:
    from services.sim.tools import world_info, world_show

    if args.world_command == "generate":
        return generate(args)
    try:
        if args.world_command == "info":
            info = world_info(args.world)
            if args.json:
                print(json.dumps(info, indent=2))
            else:
                for key, value in info.items():
                    print(f"{key}: {value}")
        else:
            world_show(args.world, args.png)
            print(f"wrote {args.png}")
    except WorldError as error:
        raise UsageError(str(error)) from None
    return 0
