"""``navstack world info|show``: inspect a world file or a named world."""

from __future__ import annotations

import argparse
import json

from navstack.errors import UsageError
from services.sim.world import WorldError


def world(args: argparse.Namespace) -> int:
    from services.sim.tools import world_info, world_show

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
