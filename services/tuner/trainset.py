"""What a study tunes on: the scenarios of a suite or train set, and their weights.

``navstack tune --suite S`` takes one world's suite (``--world W``), the tuning worlds' suite
without ``--world`` (E1 and E2; ``train`` is their 8 tuning tasks), or a *train set* that joins
several such parts (:data:`TRAIN_SETS`):

* ``train+clutter``: E1 + E2 ``train`` (8 tasks) and the first :data:`CLUTTER_TRAIN_SEEDS`
  worlds of ``clutter-train`` (seeds 100-107; the generator spreads the densities of any first
  seeds over its whole range, from open fields to the narrowest gaps). On the E1/E2 tasks alone
  theta_0 succeeds everywhere and, with the paper's time reference, scores near the bound; the
  clutter worlds add tight, slow crossings where it scores lower. Each part weighs the same in
  eq. 16: its tasks' weights are scaled to sum to 1 within the part.

Never tuned on, whatever the suite: the clutter evaluation seeds (suite ``clutter``, 0-99) and
the held-out world E3 (:data:`HELD_OUT_WORLDS`); a suite that holds either is refused.
"""

from __future__ import annotations

from services.tuner.farm import FarmError, suite_weights
from shared.worlds import Task, World, WorldError, clutter, family_worlds, select_tasks

CLUTTER_TRAIN_SEEDS = 8  # clutter-train worlds in train+clutter
# name -> parts (world or None for the tuning worlds E1 + E2, suite)
TRAIN_SETS: dict[str, tuple[tuple[str | None, str], ...]] = {
    "train+clutter": ((None, "train"), (clutter.FAMILY, f"clutter-train:{CLUTTER_TRAIN_SEEDS}")),
}
HELD_OUT_WORLDS = ("E3",)  # evaluation only: never tuned on

Pair = tuple[World, Task]


def _refuse(world: str) -> None:
    if clutter.is_evaluation_world(world):
        raise FarmError(f"{world}: the clutter evaluation seeds are never tuned on (use clutter-train)")
    if world in HELD_OUT_WORLDS:
        raise FarmError(f"{world} is held out of tuning (the evaluation's unseen world)")


def _part(world: str | None, suite: str) -> list[Pair]:
    try:
        for name in (family_worlds(world, suite) or []) if world is not None else []:
            _refuse(name)  # before generating a family's worlds
        pairs = select_tasks(world, suite)
    except WorldError as error:
        raise FarmError(str(error)) from None
    for w, _ in pairs:
        _refuse(w.name)
    return pairs


def training_pairs(world: str | None, suite: str) -> tuple[list[Pair], list[float]]:
    """The (world, task) pairs of a suite or train set with their eq. 16 weights; refuses the
    clutter evaluation seeds and the held-out worlds, and a suite without tasks."""
    if suite in TRAIN_SETS:
        if world is not None:
            raise FarmError(f"train set '{suite}' spans its own worlds: drop --world {world}")
        pairs, weights = [], []
        for part_world, part_suite in TRAIN_SETS[suite]:
            part = _part(part_world, part_suite)
            part_weights = suite_weights([task.weight for _, task in part])
            total = sum(part_weights)
            pairs += part
            weights += [w / total for w in part_weights]
    else:
        pairs = _part(world, suite)
        weights = suite_weights([task.weight for _, task in pairs])
    if not pairs:
        raise FarmError(f"suite '{suite}' has no tasks")
    return pairs, weights
