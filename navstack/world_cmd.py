"""``navstack world info|show|generate``: inspect a world file or a named world, or generate one."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import tomli_w

from navstack.errors import UsageError
from services.sim.tools import world_info, world_show
from shared.worlds import WorldError, clutter, parse_world


def _value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if value is None:
        return "-"
    if isinstance(value, list | tuple):
        return ", ".join(_value(v) for v in value) or "-"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_value(v)}" for k, v in value.items()) or "-"
    return str(value)


def info_text(info: dict[str, Any]) -> str:
    """``world_info`` as aligned lines: one per field, a table for lists of records (the tasks)."""
    width = max(len(key) for key in info)
    lines: list[str] = []
    tables: list[tuple[str, list[dict[str, Any]]]] = []
    for key, value in info.items():
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            tables.append((key, value))
        else:
            lines.append(f"{key.replace('_', ' '):<{width}}  {_value(value)}")
    for key, rows in tables:
        columns = list(dict.fromkeys(c for row in rows for c in row))
        cells = [[_value(row.get(c)) for c in columns] for row in rows]
        sizes = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
        lines += ["", f"{key}:", "  " + "  ".join(c.ljust(n) for c, n in zip(columns, sizes, strict=True))]
        lines += ["  " + "  ".join(v.ljust(n) for v, n in zip(row, sizes, strict=True)) for row in cells]
    return "\n".join(line.rstrip() for line in lines)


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
    if args.world_command == "generate":
        return generate(args)
    try:
        if args.world_command == "info":
            info = world_info(args.world)
            print(json.dumps(info, indent=2) if args.json else info_text(info))
        else:
            world_show(args.world, args.png)
            print(f"wrote {args.png}")
    except WorldError as error:
        raise UsageError(str(error)) from None
    return 0
