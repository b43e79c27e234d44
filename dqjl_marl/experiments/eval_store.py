"""An evaluation folder's ``episodes.csv``: its columns, the row writer and the reader that
drops a torn last line (split from :mod:`dqjl_marl.experiments.evaluate`, which re-exports
every name)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.config import ConfigError
from dqjl_marl.core import METRICS
from dqjl_marl.runs import write_atomic

ID_COLUMNS = ("index", "cell", "seed", "cell_n", "cell_spacing", "cell_v_b", "policy")
COLUMNS = (*ID_COLUMNS, *METRICS)
BOOL_METRICS = ("collided", "terminated", "truncated")


def _format(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return str(int(v))
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _rows_text(rows: list[dict[str, Any]], header: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header:
        w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_format(r[c]) for c in COLUMNS])
    return buf.getvalue()


def read_episodes(path: str | Path) -> list[dict[str, Any]]:
    """The rows of an ``episodes.csv`` (numbers parsed; a torn or malformed line is dropped)."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # torn last line: no newline after it
    rows = []
    reader = csv.reader(lines)
    header = next(reader, None)
    if header is None:
        return []
    if tuple(header) != COLUMNS:
        raise ConfigError(
            f"{path}: columns {header} differ from this version's {list(COLUMNS)}; use a new --out"
        )
    for rec in reader:
        if len(rec) != len(COLUMNS):
            continue
        try:
            rows.append({c: _parse(c, v) for c, v in zip(COLUMNS, rec, strict=True)})
        except ValueError:
            continue
    return rows


def _parse(col: str, v: str) -> Any:
    if col == "policy":
        return v
    if v == "":
        return None
    if col in BOOL_METRICS:
        return bool(int(v))
    if col in ("index", "cell", "seed", "cell_n", "n_instructed", "length", "n_vehicles"):
        return int(v)
    return float(v)


def open_episodes(path: Path) -> dict[int, dict[str, Any]]:
    """The rows already in ``episodes.csv`` by scenario index, with the file made clean for
    appending: rewritten (atomically) when it had a torn line or duplicates, created with its
    header when missing."""
    done_rows = read_episodes(path)
    by_index = {r["index"]: r for r in done_rows}
    if path.is_file() and (
        len(by_index) != len(done_rows)
        or not path.read_bytes().endswith(b"\n")
        or not done_rows
    ):
        clean = sorted(by_index.values(), key=lambda r: r["index"])
        write_atomic(path, _rows_text(clean, True), fsync=True)
    if not path.is_file():
        write_atomic(path, _rows_text([], True), fsync=True)
    return by_index


def append_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Append whole rows to ``episodes.csv`` in one write, flushed to disk."""
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(_rows_text(rows, False))
        fh.flush()
        os.fsync(fh.fileno())
