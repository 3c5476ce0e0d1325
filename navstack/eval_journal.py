"""The journal of ``navstack eval``: every finished episode, one JSON line, so that a stopped
evaluation (a Table I run takes hours) runs only the episodes it had not finished.

A lock-step episode is a function of its world, task, seed, plant, params and the stack's code,
so a result of the same code and the same episode is the result a re-run would give. The
journal's first line holds the fingerprint of the code (every Python source of the stack); a
journal of other code is set aside and every episode runs again. An episode is known by its
params (the set's whole TOML, theta included), world, task, seed, plant and whether it records
its trajectory. Episodes the farm could not run are not journaled: a resume tries them again.
A last line cut short by a kill is skipped.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path

from pydantic import ValidationError

from navstack.eval_plan import Episode, Outcome, ParamsSet
from shared.schemas import EpisodeResult

JOURNAL_NAME = "episodes.jsonl"
STACK_PACKAGES = ("navstack", "services", "shared", "deploy")  # the code an episode's result depends on
_ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger(__name__)


def code_fingerprint(root: Path = _ROOT, packages: Iterable[str] = STACK_PACKAGES) -> str:
    """sha256 over the path and bytes of every ``*.py`` of the stack's packages under ``root``."""
    digest = hashlib.sha256()
    for path in sorted(p for package in packages for p in (root / package).rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def episode_keys(episodes: Sequence[Episode], sets: Sequence[ParamsSet]) -> dict[int, str]:
    """Each episode's identity (by index): what its result depends on besides the code."""
    tomls = {s.name: hashlib.sha256(s.toml.encode()).hexdigest() for s in sets}
    return {
        e.index: json.dumps([tomls[e.params_set], e.world_ref, e.task, e.seed, e.plant, e.record_trace])
        for e in episodes
    }


class Journal:
    """``OUT/episodes.jsonl`` of one code fingerprint: read back on start, appended to as episodes
    end. ``keys``: each planned episode's identity by index (``episode_keys``)."""

    def __init__(self, path: Path, fingerprint: str, keys: dict[int, str]) -> None:
        self.path = path
        self.fingerprint = fingerprint
        self.keys = keys

    def load(self, episodes: Sequence[Episode]) -> dict[int, Outcome]:
        """The outcomes already journaled for ``episodes`` (by index). A missing journal, or one of
        other code (then moved aside to ``*.old``), gives none, and a fresh journal is begun."""
        lines = self.path.read_text().splitlines() if self.path.exists() else []
        header = _parse(lines[0]) if lines else None
        if header is None or header.get("code") != self.fingerprint:
            if lines:
                log.warning("%s: written by other code; set aside, every episode runs", self.path)
            self.start_afresh()
            return {}
        by_key: dict[str, list[Episode]] = {}
        for episode in episodes:
            by_key.setdefault(self.keys[episode.index], []).append(episode)
        found: dict[int, Outcome] = {}
        for line in lines[1:]:
            entry = _parse(line)
            try:
                result = EpisodeResult.model_validate(entry["result"]) if entry is not None else None
            except (KeyError, ValidationError):
                result = None
            if entry is None or result is None:
                log.warning("%s: skipped a line that is not a whole entry", self.path)
                continue
            for episode in by_key.get(str(entry.get("key")), []):
                attempts = entry.get("attempts")
                found[episode.index] = Outcome(
                    episode, result, "", str(entry.get("worker", "")), attempts if isinstance(attempts, int) else 0
                )
        return found

    def start_afresh(self) -> None:
        """An empty journal of this code; an old one is kept beside it as ``*.old``."""
        if self.path.exists():
            self.path.replace(self.path.with_name(self.path.name + ".old"))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps({"code": self.fingerprint}) + "\n")

    def add(self, outcome: Outcome) -> None:
        """Append a finished episode (one with a result); flushed at once, a kill may come any time."""
        if outcome.result is None:
            return
        entry = {
            "key": self.keys[outcome.episode.index],
            "worker": outcome.worker,
            "attempts": outcome.attempts,
            "result": outcome.result.model_dump(mode="json"),
        }
        with self.path.open("a") as journal:
            journal.write(json.dumps(entry) + "\n")


def _parse(line: str) -> dict[str, object] | None:
    try:
        value = json.loads(line)
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None
