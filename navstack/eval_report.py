"""The report of ``navstack eval``: Table I in markdown, verdict sentences and figures.

Everything here is computed from the run (``results.json`` and the episodes' results): the
table cells, the percentage changes, the sentences saying where the second params set does not
beat the first and on which tasks the difference arises, the evaluation's targets as pass/fail.

Figures (matplotlib ``Figure`` with the Agg canvas, no pyplot state):

* ``mpc_cost_<world>.png``: the MPC objective of every accepted plan over the episode's time, on
  a log scale, one panel per task of the trajectory world (E3 when evaluated), one line per set;
* ``trajectories_<world>.png``: per task, the ground-truth route of the footprint on the known
  map (:func:`services.sim.api.ground_truth_route`), each set's executed path and the LiDAR returns of the static
  world re-cast along the last set's path;
* ``trajectories_<world>_perturbed.png``: the same under the perturbed plant, with the
  pedestrian's walk;
* ``study/convergence.png`` and ``study/sensitivity.png`` with ``--study``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from navstack.eval_plan import PERTURBED, Outcome, ParamsSet
from navstack.eval_stats import MIN_PAIRS
from navstack.pictures import draw_world
from services.sim.api import ground_truth_route, pedestrian_walk, plant_description, static_returns
from services.tuner.api import ReportError, load_study, write_study_report
from shared.worlds import Task, World

PERTURBED_COLUMN = "E4* (perturbed)"
MIN_PERTURBED_SEEDS = 3  # seeds per task under the random perturbed plant before a difference means much
LOWER_IS_BETTER = {"path_length_m": True, "mpc_solve_ms_mean": True, "time_to_goal_s": True, "success_rate": False}
LABELS = {"path_length_m": "PL", "mpc_solve_ms_mean": "TSM", "time_to_goal_s": "TTG", "success_rate": "SR"}
SCAN_SPACING_M = 1.5  # [m] LiDAR re-cast every this much of the path
MAX_LIDAR_POINTS = 4000  # per panel
COLORS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:brown")


def percent_change(first: float | None, second: float | None) -> float | None:
    """(second - first) / |first| in percent; None when either is missing or first is 0."""
    if first is None or second is None or first == 0:
        return None
    return (second - first) / abs(first) * 100.0


def _num(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1f}"


def _sr(value: float | None) -> str:
    return "-" if value is None else f"{100.0 * value:.1f}%"


# --- Table I -------------------------------------------------------------------------------------


def families(results: dict[str, Any]) -> list[str]:
    """The family columns (generated worlds, e.g. ``clutter``) of the evaluation."""
    return list(results.get("config", {}).get("families", []))


def table_columns(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(column title, results key, metric) of Table I's single worlds and averages, in the paper's
    order (a family has columns of its own: :func:`family_cells`)."""
    first = next(iter(results["params_sets"].values()))
    worlds = [w for w in first if w != "overall" and w not in families(results)]
    columns = [(f"{w} {LABELS[m]}", w, m) for w in worlds for m in ("path_length_m", "mpc_solve_ms_mean")]
    columns += [(f"avg {LABELS[m]}", "overall", m) for m in ("path_length_m", "mpc_solve_ms_mean", "time_to_goal_s")]
    columns.append(("avg SR", "overall", "success_rate"))
    return columns


def family_cells(results: dict[str, Any], name: str, family: str) -> tuple[float | None, float | None, int]:
    """A family's Table I cells for one set: success rate, mean clutter metric, collisions."""
    row = results["params_sets"][name][family]
    metric = results.get("safety", {}).get(name, {}).get(family, {}).get("clutter_metric")
    return row["success_rate"], metric, row["collisions"]


def table_one(results: dict[str, Any]) -> str:
    """Table I: a row per params set, then the change of the second vs the first."""
    sets = list(results["params_sets"])
    columns = table_columns(results)
    perturbed = results.get("perturbed")
    fams = families(results)
    titles = [c[0] for c in columns] + [f"{f} {what}" for f in fams for what in ("SR", "metric", "collisions")]
    titles += [f"{PERTURBED_COLUMN} SR"] if perturbed else []
    lines = ["| Method | " + " | ".join(titles) + " |", "|---" * (len(titles) + 1) + "|"]
    for name in sets:
        row = results["params_sets"][name]
        cells = [_sr(row[k][m]) if m == "success_rate" else _num(row[k][m]) for _, k, m in columns]
        for f in fams:
            sr, metric, collisions = family_cells(results, name, f)
            cells += [_sr(sr), _num(metric, 3), str(collisions)]
        if perturbed:
            p = perturbed["params_sets"][name]
            cells.append(f"{p['successes']}/{p['episodes']}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if len(sets) >= 2:
        a, b = (results["params_sets"][n] for n in sets[:2])
        cells = [_pct(percent_change(a[k][m], b[k][m])) for _, k, m in columns]
        for f in fams:
            (sr_a, m_a, c_a), (sr_b, m_b, c_b) = (family_cells(results, n, f) for n in sets[:2])
            cells += [_pct(percent_change(sr_a, sr_b)), _pct(percent_change(m_a, m_b)), f"{c_b - c_a:+d}"]
        if perturbed:
            pa, pb = (perturbed["params_sets"][n] for n in sets[:2])
            cells.append(_pct(percent_change(pa["success_rate"], pb["success_rate"])))
        unit = "%; collisions: count" if fams else "%"
        lines.append(f"| change {sets[1]} vs {sets[0]} ({unit}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def world_table(results: dict[str, Any]) -> str:
    """All five metrics per world and set (SR, PL, TSM, TTG, collisions)."""
    lines = [
        "| Set | World | SR | PL m | TSM ms | TTG s | collisions |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in results["params_sets"].items():
        blocks = list(row.items())
        if results.get("perturbed"):
            blocks.append((f"{results['perturbed']['world']} perturbed", results["perturbed"]["params_sets"][name]))
        for world, m in blocks:
            lines.append(
                f"| {name} | {world} | {_sr(m['success_rate'])} | {_num(m['path_length_m'])} | "
                f"{_num(m['mpc_solve_ms_mean'])} | {_num(m['time_to_goal_s'], 1)} | {m['collisions']} |"
            )
    return "\n".join(lines)


def safety_table(results: dict[str, Any]) -> str:
    """Clearance, recoveries and the clutter metric per world and set (nominal plant)."""
    lines = [
        "| Set | World | clutter metric | least clearance m | clearance p5 of successes m | recoveries | "
        "monitor interventions |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in results.get("safety", {}).items():
        for world, m in row.items():
            lines.append(
                f"| {name} | {world} | {_num(m['clutter_metric'], 3)} | {_num(m['min_clearance_m'], 3)} | "
                f"{_num(m['min_clearance_m_p5_successes'], 3)} | {m['recoveries']} | {m['monitor_interventions']} |"
            )
    return "\n".join(lines)


# --- sentences -----------------------------------------------------------------------------------


def _task_means(records: Sequence[dict[str, Any]], name: str, world: str, metric: str) -> dict[str, float]:
    values: dict[str, list[float]] = {}
    for r in records:
        if r["params_set"] == name and r["world"] == world and r["plant"] == "nominal" and r.get(metric) is not None:
            values.setdefault(r["task"], []).append(float(r[metric]))
    return {task: float(np.mean(v)) for task, v in values.items()}


def _why(results: dict[str, Any], first: str, second: str, world: str, metric: str, plant: str = "nominal") -> str:
    """Which tasks make the difference: lost successes with their reason, or the largest task deltas."""
    records = results["episodes"]
    if metric == "success_rate":
        lost = []
        for r in records:
            if r["params_set"] != second or r["plant"] != plant or r["success"]:
                continue
            if world != "overall" and r["world"] != world:
                continue
            twin = [
                o
                for o in records
                if o["params_set"] == first
                and (o["world"], o["task"], o["seed"], o["plant"]) == (r["world"], r["task"], r["seed"], r["plant"])
            ]
            if twin and twin[0]["success"]:
                reason = (
                    "did not run"
                    if not r["ran"]
                    else "collision"
                    if r["collision"]
                    else "timeout"
                    if r["timed_out"]
                    else "stopped short"
                )
                lost.append(f"{r['world']}/{r['task']} seed {r['seed']} ({reason})")
        return f"; {second} fails where {first} succeeds on " + ", ".join(lost) if lost else ""
    worlds = [w for w in results["params_sets"][first] if w != "overall"] if world == "overall" else [world]
    deltas = []
    for w in worlds:
        a, b = _task_means(records, first, w, metric), _task_means(records, second, w, metric)
        deltas += [(b[t] - a[t], f"{w}/{t}") for t in a if t in b]
    worse = sorted((d for d in deltas if d[0] > 0), reverse=True)[:3]
    if not worse:
        return ""
    unit = {"path_length_m": "m", "mpc_solve_ms_mean": "ms", "time_to_goal_s": "s"}[metric]
    return "; largest increases on " + ", ".join(f"{name} ({delta:+.2f} {unit})" for delta, name in worse)


def verdict(results: dict[str, Any]) -> list[str]:
    """Sentences, one per Table I cell where the second set does not beat the first."""
    sets = list(results["params_sets"])
    if len(sets) < 2:
        return [f"Only one params set ({sets[0]}): nothing to compare."]
    first, second = sets[:2]
    a, b = results["params_sets"][first], results["params_sets"][second]
    out = []
    for title, key, metric in table_columns(results):
        x, y = a[key][metric], b[key][metric]
        if x is None or y is None:
            out.append(f"{title}: no value for {'both sets' if x is None and y is None else 'one set'}.")
            continue
        fmt = _sr if metric == "success_rate" else _num
        if x == y:
            out.append(f"{second} does not beat {first} on {title}: both {fmt(x)}.")
        elif (y > x) == LOWER_IS_BETTER[metric]:
            change = percent_change(x, y)
            out.append(
                f"{second} does not beat {first} on {title}: {fmt(y)} against {fmt(x)}"
                f"{f' ({change:+.1f}%)' if change is not None else ''}{_why(results, first, second, key, metric)}."
            )
    perturbed = results.get("perturbed")
    if perturbed:
        pa, pb = perturbed["params_sets"][first], perturbed["params_sets"][second]
        if pb["successes"] <= pa["successes"]:
            out.append(
                f"{second} does not beat {first} under the perturbed plant on {perturbed['world']}: "
                f"{pb['successes']}/{pb['episodes']} against {pa['successes']}/{pa['episodes']} successes"
                f"{_why(results, first, second, perturbed['world'], 'success_rate', plant='perturbed')}."
            )
    if not out:
        out.append(f"{second} beats {first} in every column of Table I.")
    return out


def targets(results: dict[str, Any]) -> list[str]:
    """The evaluation's targets for the second set against the first, each marked met or missed."""
    sets = list(results["params_sets"])
    if len(sets) < 2:
        return []
    first, second = sets[:2]
    a, b = results["params_sets"][first], results["params_sets"][second]
    worlds = [w for w in a if w != "overall"]

    def mark(ok: bool) -> str:
        return "met" if ok else "MISSED"

    def ge(x: float | None, y: float | None) -> bool:
        return x is not None and y is not None and x >= y

    def lt(x: float | None, y: float | None) -> bool:
        return x is not None and y is not None and x < y

    per_world = ", ".join(f"{w}: {_sr(b[w]['success_rate'])} vs {_sr(a[w]['success_rate'])}" for w in worlds)
    lines = [
        f"- SR of {second} >= {first} on every world ({per_world}): "
        f"{mark(all(ge(b[w]['success_rate'], a[w]['success_rate']) for w in worlds))}",
        f"- overall SR of {second} >= 95% ({_sr(b['overall']['success_rate'])}): "
        f"{mark(ge(b['overall']['success_rate'], 0.95))}",
    ]
    if "E3" in worlds:
        for metric in ("path_length_m", "time_to_goal_s"):
            x, y = a["E3"][metric], b["E3"][metric]
            lines.append(f"- E3 {LABELS[metric]} of {second} below {first} ({_num(y)} vs {_num(x)}): {mark(lt(y, x))}")
    return lines


# --- intervals and the paper's claims --------------------------------------------------------------


def _signed_cell(d: dict[str, Any] | None) -> str:
    """``mean [low, high] (pairs)`` of a paired difference; '-' without pairs."""
    if d is None or not d["pairs"]:
        return "-"
    scale, digits = (100.0, 1) if d["metric"] == "success" else (1.0, 3 if d["metric"] == "clutter_metric" else 2)
    low, high = d["interval"]
    mark = {"held": " **better**", "contradicted": " **worse**"}.get(d["verdict"], "")
    return (
        f"{scale * d['mean_difference']:+.{digits}f} [{scale * low:+.{digits}f}, {scale * high:+.{digits}f}] "
        f"({d['pairs']}){mark}"
    )


def interval_tables(results: dict[str, Any]) -> list[str]:
    """Success rates with Wilson intervals per set and column, and the second set's paired
    differences against the first with bootstrap intervals (:mod:`navstack.eval_stats`)."""
    stats = results.get("statistics")
    if not stats:
        return []
    pct = int(round(100 * stats["confidence"]))
    success = stats["success"]
    columns = list(next(iter(success.values())))
    lines = [
        f"Success rates, k/n with the {pct}% Wilson interval:",
        "",
        "| Set | " + " | ".join(columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for name, row in success.items():
        cells = [
            "-"
            if c is None
            else f"{c['successes']}/{c['episodes']} ({100 * c['rate']:.1f}%, "
            f"[{100 * c['wilson'][0]:.1f}, {100 * c['wilson'][1]:.1f}])"
            for c in (row[col] for col in columns)
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    diffs = stats["differences"]
    if diffs:
        sets = list(results["params_sets"])
        metrics = [m for m in ("success", "time_to_goal_s", "path_length_m", "mpc_solve_ms_mean", "clutter_metric")]
        metrics = [m for m in metrics if any(m in d for d in diffs.values())]
        titles = {
            "success": "SR [pp]",
            "time_to_goal_s": "TTG [s]",
            "path_length_m": "PL [m]",
            "mpc_solve_ms_mean": "TSM [ms]",
            "clutter_metric": "clutter metric",
        }
        boot = stats["bootstrap"]
        lines += [
            "",
            f"Differences {sets[1]} - {sets[0]}, paired by episode (world, task, seed, plant): the mean difference, "
            f"its {pct}% bootstrap interval ({boot['method']}, {boot['resamples']} resamples, seed {boot['seed']}) "
            "and the number of pairs; SR and the clutter metric over every episode, TTG and PL over the episodes both "
            "sets finished, TSM over those both ran. avg: the mean over the single worlds of each world's mean "
            "difference (E_avg), resampled within each world. **better** / **worse**: the interval excludes 0 "
            f"(with at least {MIN_PAIRS} pairs).",
            "",
            "| Column | " + " | ".join(titles[m] for m in metrics) + " |",
            "|---" * (len(metrics) + 1) + "|",
        ]
        for column, row in diffs.items():
            lines.append(f"| {column} | " + " | ".join(_signed_cell(row.get(m)) for m in metrics) + " |")
    return lines


def claim_lines(results: dict[str, Any]) -> list[str]:
    """One sentence per claim of the paper, with its verdict and interval."""
    stats = results.get("statistics") or {}
    return [f"- {c['sentence']}" for c in stats.get("claims", [])]


def clutter_targets(results: dict[str, Any]) -> list[str]:
    """The targets of the Table I study for the second set against the first, met or
    missed: success at or above on every world and family, no collision on them, and better with
    the interval excluding 0 on at least two of the family's success and metric, avg TTG and TSM."""
    sets = list(results["params_sets"])
    stats = results.get("statistics") or {}
    diffs = stats.get("differences", {})
    if len(sets) < 2 or not diffs or not families(results):
        return []
    first, second = sets[:2]
    columns = list(results["config"]["worlds"])
    rates = {n: {w: results["params_sets"][n][w]["success_rate"] for w in columns} for n in (first, second)}
    at_or_above = all(
        rates[second][w] is not None and rates[first][w] is not None and rates[second][w] >= rates[first][w]
        for w in columns
    )
    collisions = {w: results["params_sets"][second][w]["collisions"] for w in columns}
    family = families(results)[0]
    candidates = [(family, "success"), (family, "clutter_metric")]
    candidates += [("avg", "time_to_goal_s"), ("avg", "mpc_solve_ms_mean")]
    names = {"success": "SR", "clutter_metric": "metric", "time_to_goal_s": "TTG", "mpc_solve_ms_mean": "TSM"}
    verdicts = [
        (f"{c} {names[m]}", (diffs.get(c, {}).get(m) or {}).get("verdict", "not evaluated")) for c, m in candidates
    ]
    better = [name for name, v in verdicts if v == "held"]

    def mark(ok: bool) -> str:
        return "met" if ok else "MISSED"

    return [
        f"- SR of {second} >= {first} on every world and family ("
        + ", ".join(f"{w}: {_sr(rates[second][w])} vs {_sr(rates[first][w])}" for w in columns)
        + f"): {mark(at_or_above)}",
        f"- no collision of {second} on {', '.join(columns)} ("
        + ", ".join(f"{w}: {n}" for w, n in collisions.items())
        + f"): {mark(not any(collisions.values()))}",
        f"- {second} better than {first} with the interval excluding 0 on at least two of "
        + ", ".join(f"{name} ({v})" for name, v in verdicts)
        + f": {len(better)}, {mark(len(better) >= 2)}",
    ]


# --- figures -------------------------------------------------------------------------------------


def _save(figure: Figure, path: Path) -> str:
    FigureCanvasAgg(figure)
    figure.savefig(path, dpi=110)
    return path.name


def _grid(n: int, panel: tuple[float, float]) -> tuple[Figure, list[Any]]:
    cols = min(4, n)
    rows = math.ceil(n / cols)
    figure = Figure(figsize=(panel[0] * cols, panel[1] * rows), layout="constrained")
    axes = [figure.add_subplot(rows, cols, i + 1) for i in range(n)]
    return figure, axes


def plot_mpc_cost(
    outcomes: Sequence[Outcome], world: World, tasks: Sequence[Task], sets: Sequence[str], seed: int, path: Path
) -> str:
    """The MPC objective over time (log scale), one panel per task, one line per params set."""
    figure, axes = _grid(len(tasks), (4.2, 3.0))
    for ax, task in zip(axes, tasks, strict=True):
        for color, name in zip(COLORS, sets, strict=False):
            for o in outcomes:
                e = o.episode
                if (e.params_set, e.world, e.task, e.seed, e.plant) != (name, world.name, task.name, seed, "nominal"):
                    continue
                cost = np.asarray(o.result.mpc_cost if o.result else [], dtype=float).reshape(-1, 2)
                cost = cost[cost[:, 1] > 0]
                if len(cost):
                    ax.plot(cost[:, 0], cost[:, 1], color=color, lw=1.0, label=name)
        ax.set_yscale("log")
        ax.set_title(task.name, fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("MPC objective")
        ax.grid(alpha=0.3, which="both")
        if ax.lines:
            ax.legend(fontsize=7)
    figure.suptitle(f"MPC objective of the accepted plans on {world.name}, seed {seed}")
    return _save(figure, path)


def _lidar_returns(world: World, task: Task, trajectory: np.ndarray, plant: str) -> np.ndarray:
    """LiDAR returns of the static world (x, y) re-cast at poses every SCAN_SPACING_M of the path."""
    if len(trajectory) == 0:
        return np.zeros((0, 2))
    steps = np.linalg.norm(np.diff(trajectory[:, 1:3], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    picks = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1] + 1e-9, SCAN_SPACING_M)).clip(0, len(arc) - 1))
    points = static_returns(world, task, trajectory[picks, 1:4], plant)
    return points[:: max(1, len(points) // MAX_LIDAR_POINTS)]


def plot_trajectories(
    outcomes: Sequence[Outcome],
    world: World,
    tasks: Sequence[Task],
    sets: Sequence[str],
    seed: int,
    plant: str,
    path: Path,
) -> str:
    """Per task: the ground-truth route on the known map, each set's path, LiDAR returns along the last set's."""
    figure, axes = _grid(len(tasks), (5.0, 5.0 * _aspect(world)))
    for ax, task in zip(axes, tasks, strict=True):
        draw_world(ax, world, task)
        route = ground_truth_route(world, task)
        if route is not None:
            ax.plot(route.points[:, 0], route.points[:, 1], ":", color="0.15", lw=1.3, label="ground-truth route")
        line = pedestrian_walk(world, task, plant, route)
        if line is not None:
            ax.plot(line[:, 0], line[:, 1], "-", color="tab:purple", lw=4, alpha=0.5, label="pedestrian walk")
        last: np.ndarray | None = None
        extent = [np.asarray([task.start[:2], *task.goals], dtype=float)]
        if route is not None:
            extent.append(route.points)
        for color, name in zip(COLORS, sets, strict=False):
            for o in outcomes:
                e = o.episode
                if (e.params_set, e.world, e.task, e.seed, e.plant) != (name, world.name, task.name, seed, plant):
                    continue
                trajectory = np.asarray(o.result.trajectory if o.result else [], dtype=float).reshape(-1, 4)
                if len(trajectory):
                    verdict = "ok" if o.result and o.result.success else "fail"
                    ax.plot(trajectory[:, 1], trajectory[:, 2], color=color, lw=1.4, label=f"{name} ({verdict})")
                    last = trajectory
                    extent.append(trajectory[:, 1:3])
        if last is not None:
            points = _lidar_returns(world, task, last, plant)
            if len(points):
                ax.scatter(points[:, 0], points[:, 1], s=0.5, color="goldenrod", zorder=1, label="LiDAR returns")
        _zoom(ax, world, np.vstack(extent))
        ax.set_title(task.name, fontsize=9)
        ax.legend(fontsize=6, loc="best")
    title = f"{world.name}{' under the perturbed plant' if plant != 'nominal' else ''}, seed {seed}"
    figure.suptitle(f"Trajectories on {title}")
    return _save(figure, path)


def _zoom(ax: Any, world: World, points: np.ndarray, margin: float = 1.5) -> None:
    """Limit a panel to the task's region (its points plus ``margin`` m), inside the world's bounds."""
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    if world.bounds is not None:
        xmin, ymin, xmax, ymax = world.bounds
        lo, hi = np.maximum(lo, (xmin, ymin)), np.minimum(hi, (xmax, ymax))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def _aspect(world: World) -> float:
    if world.bounds is None:
        return 1.0
    xmin, ymin, xmax, ymax = world.bounds
    return min(1.2, max(0.5, (ymax - ymin) / max(xmax - xmin, 1e-6)))


# --- the report ----------------------------------------------------------------------------------


def _study_section(out: Path, args: argparse.Namespace, base: ParamsSet) -> list[str]:
    study = load_study(args.study, args.storage)
    try:
        summary = write_study_report(study, out / "study", base.params)
    except ReportError as error:
        return ["## The study", "", f"No study report: {error}."]
    lines = [
        f"## The study `{args.study}`",
        "",
        f"{summary['n_complete']} complete trials of {summary['n_trials']} (seed {summary['seed']}); best score "
        f"{summary['best_score']:.4f} at trial {summary['best_trial']}; its params: "
        f"[study/{summary['best_params_file']}](study/{summary['best_params_file']}).",
        "",
        f"![BO convergence](study/{summary['convergence_figure']})",
        "",
    ]
    sensitivity = summary["sensitivity"]
    if sensitivity["status"] == "ok":
        gp, fanova = sensitivity["gp_inverse_length_scale"], sensitivity["fanova_importance"]
        ranked = sorted(gp, key=lambda name: -gp[name])
        lines += [
            f"![GP sensitivity](study/{sensitivity['figure']})",
            "",
            f"Sensitivity over {sensitivity['n_points']} complete trials, each a share summing to 1: the GP's "
            "normalised inverse length scale (eq. 22, ARD Matern 5/2) and Optuna's fANOVA importance.",
            "",
            "| parameter | GP | fANOVA |",
            "|---|---|---|",
            *(f"| {name} | {gp[name]:.3f} | {fanova.get(name, 0.0):.3f} |" for name in ranked),
        ]
    else:
        lines.append(f"No sensitivity chart: {sensitivity['reason']}.")
    return lines + score_terms(summary.get("score_terms"))


SCORE_TERMS = ("eta", "smoothness", "obstacle", "tau")  # eq. 19's terms of a successful episode
TERM_MEANING = {"eta": "path efficiency", "smoothness": "command smoothness", "obstacle": "clearance", "tau": "time"}
T_REF_MEANING = {
    "paper": "the paper's T_ref = d0 / 0.5 m/s (eq. 19 as published)",
    "route": "T_ref = the ground-truth route length / v_max (the clutter metric's T_opt)",
}


def _share(value: float | None) -> str:
    return "-" if value is None else f"{100.0 * value:.0f}%"


def score_terms(terms: dict[str, Any] | None) -> list[str]:
    """What the tuning could see, from the study report's ``score_terms``
    (:func:`services.tuner.terms.terms_summary`): eq. 19's terms of the baseline and the best
    trial with the share of reached scenarios at each term's bound, the terms' saturation over the
    whole study, and theta_0's gap to the best achievable score, split by term and by part of the
    train set. A term at its bound everywhere carries no signal (a saturated time term cannot
    reward a faster robot)."""
    if terms is None:
        return []
    rows = [("baseline", terms["baseline"]), ("best", terms["best"])]
    header = " | ".join(f"{t} ({TERM_MEANING[t]})" for t in SCORE_TERMS)
    lines = [
        "",
        f"Score terms (eq. 19) on the tuning scenarios; tau with {T_REF_MEANING.get(terms['t_ref'], terms['t_ref'])}. "
        "Mean over the reached scenarios, with the share of them where the term is at its bound 1:",
        "",
        f"| Trial | J | reached | {header} | tau with the paper's T_ref at 1 |",
        "|---|" + "---|" * (len(SCORE_TERMS) + 3),
    ]
    for label, row in rows:
        means, bound = row["mean_reached"], row["at_bound"]
        cells = [f"{_num(means[t], 4)} ({_share(bound[t])} at 1)" for t in SCORE_TERMS]
        lines.append(
            f"| {label} (trial {row['number']}) | {_num(row['value'], 4)} | {row['reached']}/{row['scenarios']} | "
            + " | ".join(cells)
            + f" | {_share(bound['tau_paper'])} |"
        )
    study = terms["study_at_bound"]
    saturated = [t for t in SCORE_TERMS if study[t] is not None and study[t] >= 0.95]
    lines += [
        "",
        f"Over all {terms['study_scenarios']} scored scenarios of the study's complete trials "
        f"({terms['study_reached']} reached), the share at the bound: "
        + ", ".join(f"{t} {_share(study[t])}" for t in SCORE_TERMS)
        + (f"; tau with the paper's T_ref {_share(study['tau_paper'])}" if study["tau_paper"] is not None else "")
        + ". "
        + (
            f"{', '.join(saturated)} {'is' if len(saturated) == 1 else 'are'} at the bound on at least 95% of them: "
            "the score can hardly tell trials apart on it."
            if saturated
            else "No term is at its bound on 95% of them or more: every term can tell trials apart."
        ),
    ]
    base = terms["baseline"]
    room = base["headroom"]
    if room["score"] is not None:
        split = room["split"]
        groups = base["groups"].items()
        parts = ", ".join(f"{n} {_num(g['score'], 4)} ({g['reached']}/{g['scenarios']} reached)" for n, g in groups)
        lines += [
            "",
            f"Headroom of theta_0 (trial {base['number']}): J = {room['score']:.4f} against the best achievable 1.0 "
            "(every scenario reached with every term at 1; tau = 1 is the route driven at v_max), a gap of "
            f"{room['gap']:.4f} = failures {split['failures']:.4f} + "
            + " + ".join(f"{t} {split[t]:.4f}" for t in SCORE_TERMS)
            + f" (weights: {terms['weights']}). By part of the train set: {parts}.",
        ]
    first, best = base["mean_reached"], terms["best"]["mean_reached"]
    moves = sorted(
        ((best[t] - first[t], t) for t in SCORE_TERMS if first[t] is not None and best[t] is not None), reverse=True
    )
    gains = [f"{t} ({d:+.4f})" for d, t in moves if d > 0]
    losses = [f"{t} ({d:+.4f})" for d, t in moves if d < 0]
    if gains or losses:
        sentence = "On the reached scenarios the best trial "
        sentence += f"gains on {', '.join(gains)}" if gains else "gains nothing"
        sentence += f"; it gives up {', '.join(losses)}." if losses else "."
        lines += ["", sentence]
    return lines


def _family_seeds(config: dict[str, Any]) -> str:
    """`` (clutter: seed 0)`` where a family ran other seeds than the single worlds."""
    families, seeds = config.get("families") or [], config.get("family_seeds")
    if not families or seeds is None or seeds == config["seeds"]:
        return ""
    return f" ({', '.join(families)}: seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"


def _journaled(config: dict[str, Any]) -> str:
    """`` (K of them ran before, taken from the journal)`` for a resumed evaluation."""
    journaled = config.get("journaled") or 0
    return f" ({journaled} of them ran before, taken from the journal)" if journaled else ""


def write_report(
    out: Path,
    results: dict[str, Any],
    outcomes: Sequence[Outcome],
    sets: Sequence[ParamsSet],
    worlds: dict[str, World],
    perturbed: World | None,
    args: argparse.Namespace,
) -> Path:
    """Write ``report.md`` and its figures into ``out``; returns the report's path.

    ``worlds``: the single-world columns by name (a family of generated worlds has no figures).
    """
    config = results["config"]
    names = [s.name for s in sets]
    seed = config["seeds"][0]
    figures = []
    if config["trajectory_world"] is not None:
        trace = worlds[config["trajectory_world"]]
        trace_tasks = trace.suite(config["suite"])
        figures += [
            (
                "MPC objective over time",
                plot_mpc_cost(outcomes, trace, trace_tasks, names, seed, out / f"mpc_cost_{trace.name}.png"),
            ),
            (
                "Trajectories",
                plot_trajectories(
                    outcomes, trace, trace_tasks, names, seed, "nominal", out / f"trajectories_{trace.name}.png"
                ),
            ),
        ]
    lines = [
        f"# Evaluation: {', '.join(names)}",
        "",
        "Produced by:",
        "",
        "```",
        config["command"],
        "```",
        "",
        f"Worlds {', '.join(config['worlds'])}, suite `{config['suite']}`, "
        f"seeds {', '.join(map(str, config['seeds']))}{_family_seeds(config)}; "
        f"params files: {', '.join(f'{n} = `{p}`' for n, p in config['params_files'].items())}; "
        f"farm: {config['farm']}; {len(results['episodes'])} episodes in "
        f"{config['wall_s'] / 60.0:.1f} min of wall clock{_journaled(config)}.",
        "",
        "## Table I",
        "",
        table_one(results),
        "",
        "PL: mean path length [m]; TSM: mean MPC solve time per accepted plan [ms]; avg: mean over the worlds "
        "(the paper's E_avg); TTG: mean time to goal of the successful episodes [s]; SR: success rate. "
        "Change: relative, in percent of the first set's value.",
    ]
    if perturbed is not None:
        world = perturbed
        tasks = world.suite(config["suite"])
        bare = [t.name for t in tasks if pedestrian_walk(world, t, PERTURBED) is None]
        lines += [
            "",
            f"{PERTURBED_COLUMN}: successes of the {world.name} tasks under the perturbed plant "
            f"({plant_description(PERTURBED)})" + (f"; no pedestrian fits on {', '.join(bare)}." if bare else "."),
        ]
        n_seeds = len(config["seeds"])
        lines[-1] += f" k/n over {n_seeds} seed{'s' if n_seeds > 1 else ''} per task" + (
            f" (fewer than {MIN_PERTURBED_SEEDS}: a difference there may be one lucky seed)."
            if n_seeds < MIN_PERTURBED_SEEDS
            else "."
        )
        figures.append(
            (
                "Trajectories under the perturbed plant",
                plot_trajectories(
                    outcomes, world, tasks, names, seed, "perturbed", out / f"trajectories_{world.name}_perturbed.png"
                ),
            )
        )
    lines += ["", "## Per world", "", world_table(results), "", "## Safety", "", safety_table(results)]
    intervals = interval_tables(results)
    if intervals:
        lines += ["", "## Confidence intervals", "", *intervals]
    claims = claim_lines(results)
    if claims:
        lines += ["", "## The paper's claims", "", *claims]
    lines += ["", "## Verdict", ""]
    lines += [f"- {sentence}" for sentence in verdict(results)]
    goal_lines = targets(results)
    if goal_lines:
        first, second = list(results["params_sets"])[:2]
        lines += ["", f"Targets of {second} against {first}:", "", *goal_lines]
    study_targets = clutter_targets(results)
    if study_targets:
        first, second = list(results["params_sets"])[:2]
        title = f"Targets of the Table I study with clutter worlds, {second} against {first}:"
        lines += ["", title, "", *study_targets]
    not_run = [r for r in results["episodes"] if not r["ran"]]
    if not_run:
        lines += ["", "## Episodes the farm could not run (counted as failures)", ""]
        lines += [
            f"- {r['params_set']} {r['world']}/{r['task']} seed {r['seed']} {r['plant']}: {r['error']}" for r in not_run
        ]
    lines += ["", "## Figures", ""]
    for title, name in figures:
        lines += [f"### {title}", "", f"![{title}]({name})", ""]
    lines.append(
        "The objective's scale depends on the weights, so the curves of different params sets compare "
        "convergence and spikes, not absolute cost. LiDAR returns are re-cast from the static world "
        "along the last set's path."
    )
    if args.study:
        lines += ["", *_study_section(out, args, sets[0])]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report
