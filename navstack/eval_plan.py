"""What ``navstack eval`` runs: params sets, world columns, the planned episodes and their outcomes.

Shared by the run (:mod:`navstack.evaluate`) and its report (:mod:`navstack.eval_report`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from navstack.errors import UsageError
from shared.params import ParamsError, StackParams, load_params
from shared.schemas import EpisodeResult
from shared.schemas.messages import PLANT_NAMES
from shared.worlds import Task, World, WorldError, family_worlds, load_world

NOMINAL, PERTURBED = PLANT_NAMES
_SET_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class ParamsSet:
    """One ``--params NAME=FILE``: the stack params every episode of the set runs with."""

    name: str
    path: Path
    params: StackParams

    @property
    def toml(self) -> str:
        return tomli_w.dumps(self.params.model_dump())


def parse_params_sets(specs: Sequence[str]) -> list[ParamsSet]:
    """``NAME=FILE`` pairs, in order; names unique, files readable params files."""
    sets: list[ParamsSet] = []
    for spec in specs:
        name, sep, file = spec.partition("=")
        if not sep or not name or not file:
            raise UsageError(f"--params expects NAME=FILE (e.g. baseline=params/baseline.toml), got {spec!r}")
        if not _SET_NAME.match(name):
            raise UsageError(f"params set name {name!r}: use letters, digits, '_' and '-'")
        if any(s.name == name for s in sets):
            raise UsageError(f"params set {name!r} given twice")
        path = Path(file)
        if not path.is_file():
            raise UsageError(f"params set {name!r}: no such file: {file}")
        try:
            sets.append(ParamsSet(name, path, load_params(path)))
        except ParamsError as error:
            raise UsageError(str(error)) from None
    if not sets:
        raise UsageError("give at least one --params NAME=FILE")
    return sets


@dataclass(frozen=True)
class Column:
    """One world column of Table I: a world with its suite's tasks, or a family of generated worlds
    (``clutter``: one world and task per seed of the suite, named by its world in the results)."""

    name: str
    runs: tuple[tuple[str, World, Task], ...]  # (reference sent to the sim, world, task)
    family: bool = False

    @property
    def world(self) -> World:
        """The world of a single-world column (the first member of a family)."""
        return self.runs[0][1]


def load_worlds(text: str, suite: str) -> list[Column]:
    """``E1,E2,E3`` (names, files or the family ``clutter``) as columns, each with ``suite``."""
    refs = [ref.strip() for ref in text.split(",") if ref.strip()]
    if not refs:
        raise UsageError("--worlds is empty")
    columns: list[Column] = []
    for ref in refs:
        try:
            members = family_worlds(ref, suite)
            if members is None:
                world = load_world(ref)
                column = Column(world.name, tuple((ref, world, task) for task in world.suite(suite)))
            else:
                worlds = [load_world(member) for member in members]
                column = Column(ref.lower(), tuple((w.name, w, t) for w in worlds for t in w.tasks), family=True)
        except WorldError as error:
            raise UsageError(str(error)) from None
        if any(c.name == column.name for c in columns):
            raise UsageError(f"world {column.name} given twice")
        columns.append(column)
    return columns


@dataclass(frozen=True)
class Episode:
    """One planned episode; ``index`` is its job key."""

    index: int
    params_set: str
    world_ref: str  # as sent to the sim
    world: str  # the column's name (the world's, or the family's), the key of results
    task: str
    seed: int
    plant: str
    record_trace: bool
    time_budget_s: float  # [s] sim time the task may take
    label: str = ""  # the task in the results: its name, or in a family its world's

    @property
    def task_label(self) -> str:
        return self.label or self.task


def plan_episodes(
    sets: Sequence[ParamsSet],
    worlds: Sequence[Column],
    seeds: Sequence[int],
    perturbed: Column | None,
    trace_world: str | None,
    family_seeds: Sequence[int] | None = None,
) -> list[Episode]:
    """Every (world, task, seed, params set) nominal, then the perturbed world's; traces of the first seed.

    A family's worlds (clutter) run with ``family_seeds`` (default ``seeds``): a hundred generated
    worlds already vary what one world's seeds would. Trajectories are recorded on ``trace_world``
    (nominal) and the perturbed world, first seed only: they feed the trajectory figures and cost
    a few hundred kB per episode.
    """
    runs = [(NOMINAL, column) for column in worlds]
    if perturbed is not None:
        runs.append((PERTURBED, perturbed))
    episodes: list[Episode] = []
    for plant, column in runs:
        for ref, world, task in column.runs:
            for seed in family_seeds if column.family and family_seeds is not None else seeds:
                for params_set in sets:
                    trace = seed == seeds[0] and (plant == PERTURBED or column.name == trace_world)
                    episodes.append(
                        Episode(
                            len(episodes),
                            params_set.name,
                            ref,
                            column.name,
                            task.name,
                            seed,
                            plant,
                            trace,
                            float(task.time_budget_s),
                            label=world.name if column.family else "",
                        )
                    )
    return episodes


@dataclass
class Outcome:
    """A finished episode: its result, or why the farm could not run it."""

    episode: Episode
    result: EpisodeResult | None
    error: str = ""
    worker: str = ""
    attempts: int = 0
