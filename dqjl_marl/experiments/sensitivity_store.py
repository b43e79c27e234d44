"""The files of a SUMO sensitivity study: columns of ``episodes.csv``, the study spec
(``study.json``), the append-only row store (flushed and fsynced per episode, a torn last line
repaired on resume) and the failed-episode row shared by both ways of running episodes."""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dqjl_marl.runs import write_atomic

#: The paper's reference cell and its reported reduction (docs/model.md §11).
REFERENCE = {"v_b": 5.0, "spacing": 12.5, "paper_reduction_pct": 14.89}

KEY_COLS = ("index", "cell", "seed", "n", "spacing", "v_b", "system")
METRIC_COLS = (
    "emv_passing_time", "clear_time", "collided", "n_instructed", "vehicle_delay", "length",
    "terminated", "truncated", "n_collisions", "n_emergency_brakes", "n_parked",
)
EXTRA_COLS = (
    "status", "attempts", "error", "mdp_emv_passing_time", "mdp_clear_time", "t_star", "wall_s",
    "sumo_version", "backend", "sumo_seed", "episode_key",
)
COLUMNS = (*KEY_COLS, *METRIC_COLS, *EXTRA_COLS)
FAULTS = ("raise", "kill", "hang")


@dataclass(frozen=True)
class StudySpec:
    """What a study runs (written to ``study.json``; a resumed study must match it)."""

    suite: str
    systems: tuple[str, ...]
    policy: str | None
    backend: str = "libsumo"
    indices: tuple[int, ...] | None = None
    """Scenario indices of the suite to run (None: all)."""
    pullover: str = "park"
    """How EMV-lane yielders leave the lane in SUMO (``SumoConfig.pullover``)."""


@dataclass
class _Task:
    index: int
    system: str
    attempt: int = 1
    errors: list[str] = field(default_factory=list)


def _failed_row(item: dict[str, Any], task: _Task) -> dict[str, Any]:
    """The episodes.csv row of an episode that failed its last attempt (both executors)."""
    row = {c: item[c] for c in KEY_COLS if c != "system"}
    row.update(system=task.system, status="failed", attempts=task.attempt,
               error=" | ".join(task.errors)[:500], emv_passing_time="nan")
    return row


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of an ``episodes.csv`` (a partial last line from an interrupted write is dropped)."""
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [r for r in rows if None not in r and r.get("episode_key") is not None
            and len(r) == len(COLUMNS)]


def _repair_tail(path: Path) -> None:
    """Cut a partial last line (a write interrupted mid-row) so appends start on a new line."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with path.open("r+b") as fh:
            fh.truncate(cut)


class _Appender:
    def __init__(self, path: Path) -> None:
        _repair_tail(path)
        new = not path.is_file() or path.stat().st_size == 0
        self.fh = path.open("a", newline="")
        self.writer = csv.DictWriter(self.fh, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
            self._flush()

    def _flush(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({c: row.get(c, "") for c in COLUMNS})
        self._flush()

    def close(self) -> None:
        self.fh.close()


def _check_study_file(out: Path, spec: StudySpec) -> None:
    path = out / "study.json"
    from dqjl_marl.sumo.network import sumo_version

    want = {**asdict(spec), "systems": list(spec.systems), "sumo_version": sumo_version()}
    if want["indices"] is not None:
        want["indices"] = list(want["indices"])
    from dqjl_marl.sumo.systems import RL_SYSTEMS

    if not any(s in RL_SYSTEMS for s in spec.systems):
        want["policy"] = None  # the results do not depend on a policy
    if path.is_file():
        have = json.loads(path.read_text())
        if want["policy"] is None:
            want["policy"] = have.get("policy")
        elif have.get("policy") is None and not any(
            s in RL_SYSTEMS for s in have.get("systems", [])
        ):
            have["policy"] = want["policy"]  # RL systems added to a policy-free study
        have.setdefault("pullover", "park")
        for key in ("suite", "policy", "backend", "sumo_version", "pullover"):
            if have.get(key) != want[key]:
                raise ValueError(
                    f"{out} holds a study with {key} = {have.get(key)!r}, not {want[key]!r}; "
                    "use another --out folder"
                )
        from dqjl_marl.sumo.systems import SYSTEMS

        union = set(have.get("systems", [])) | set(spec.systems)
        want["systems"] = [s for s in SYSTEMS if s in union]
    write_atomic(path, json.dumps(want, indent=2) + "\n")
