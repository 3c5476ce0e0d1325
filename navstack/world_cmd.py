"""``navstack world info|show``: inspect a world file or a named world."""

from __future__ import annotations

import argparse
import json
from typing import Any

from navstack.errors import UsageError
from services.sim.world import WorldError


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


def world(args: argparse.Namespace) -> int:
    from services.sim.tools import world_info, world_show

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
