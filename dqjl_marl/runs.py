"""The run-folder contract and the one atomic writer (files only; below ``train``).

A training run folder, written by ``dqjl train`` (either trainer) and read by evaluation,
``dqjl variants``, ``dqjl learners``, ``dqjl reproduce`` and ``dqjl report``::

    <run>/config.yaml         the resolved recipe (strict; a ``learner`` key: multi-agent run)
    <run>/metrics.csv         one row per logged event, ``kind`` = episode | update | eval | ...
    <run>/checkpoints/        last.pt (resume) and best.pt (best held-out score)
    <run>/eval.json           the final evaluation on the recipe's suite
    <run>/summary.json        written last; ``complete: true`` once training finished

A run is *complete* when ``summary.json`` says so; a folder with ``checkpoints/last.pt`` but no
complete summary is *resumable*; any other existing folder is *partial* (started, never
checkpointed) and is moved aside by :func:`set_aside`. A run's identity (scenario, algorithm,
seed) is read from its ``config.yaml`` (:func:`run_identity`), never parsed from the folder
name.

:func:`write_atomic` is the one atomic writer of the package (text, bytes, or a callback that
writes a file such as ``fig.savefig``/``torch.save``): every result file is either absent or
whole. This module imports only the standard library, numpy, :mod:`dqjl_marl.config` and
:mod:`dqjl_marl.core.params` (for :func:`scenario_params`).
"""

from __future__ import annotations

import csv
import datetime as _dt
import itertools
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.config import from_mapping, read_yaml
from dqjl_marl.core.params import Params, load_preset, make_params

_COUNTER = itertools.count()


# The one atomic writer ------------------------------------------------------------------------
def write_atomic(
    path: str | Path, data: str | bytes | Callable[[Path], Any], *, fsync: bool = False,
    mkdir: bool = True,
) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, then a rename.

    ``data``: text (UTF-8), bytes, or a function called with the temporary path that writes the
    file (e.g. ``fig.savefig``, ``torch.save``); the temporary name keeps ``path``'s suffix so
    such writers infer the format. With ``fsync`` the bytes are flushed to disk before the
    rename (results that a resumed run appends to). A failed write leaves ``path`` untouched and
    no temporary file behind. Returns ``path``.
    """
    path = Path(path)
    if mkdir:
        path.parent.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}-{threading.get_ident()}-{next(_COUNTER)}"
    tmp = path.with_name(f".{path.stem}.tmp{tag}{path.suffix}")
    try:
        if callable(data):
            data(tmp)
        else:
            mode, enc = ("wb", None) if isinstance(data, bytes) else ("w", "utf-8")
            with open(tmp, mode, encoding=enc) as fh:
                fh.write(data)
                if fsync:
                    fh.flush()
                    os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json(path: str | Path, obj: Any, **kwargs: Any) -> Path:
    """``obj`` as indented JSON (NaN and other non-JSON values as null) via :func:`write_atomic`."""
    text = json.dumps(obj, indent=2, default=lambda o: None) + "\n"
    return write_atomic(path, text, **kwargs)


def read_json(path: str | Path) -> Any | None:
    """A JSON file, or None when it is missing or not (yet) valid JSON."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return None


# Run folders ----------------------------------------------------------------------------------
def scenario_params(scenario: str, overrides: dict[str, Any] | None = None) -> Params:
    """A preset name or a scenario YAML path (plus a recipe's ``env_overrides``) -> Params."""
    params = load_preset(scenario)
    return make_params(params, **overrides) if overrides else params


def read_run_config(run_dir: str | Path, schema: type):
    """The resolved config of a run folder, strictly as ``schema`` (both trainers' runs)."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.yaml)")
    data = read_yaml(path)
    # Runs written before recipes had ``env_overrides`` trained on the plain preset.
    data.setdefault("env_overrides", {})
    if "learner" in data:  # multi-agent runs from before the batched env trained on PettingZoo
        data.setdefault("env_backend", "pettingzoo")
        data.setdefault("num_envs", 1)
    return from_mapping(schema, data, source=str(path))


def read_run_mapping(run_dir: str | Path) -> dict[str, Any]:
    """The raw ``config.yaml`` mapping of a run folder (no schema; for identity and dispatch)."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.yaml)")
    return read_yaml(path)


def is_marl_run(run_dir: str | Path) -> bool:
    """Whether a run folder holds a multi-agent run (its config has a ``learner`` key)."""
    return "learner" in read_run_mapping(run_dir)


def run_identity(run_dir: str | Path) -> dict[str, Any]:
    """``{"scenario", "algorithm", "seed", "env_overrides"}`` of a run, from its config.yaml.

    ``algorithm`` is the centralized ``variant`` or the multi-agent ``learner``.
    """
    data = read_run_mapping(run_dir)
    return {"scenario": data.get("scenario"),
            "algorithm": data.get("learner", data.get("variant")),
            "seed": data.get("seed"), "env_overrides": dict(data.get("env_overrides") or {})}


def read_summary(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's ``summary.json`` (None while it is missing or half-written)."""
    return read_json(Path(run_dir) / "summary.json")


def read_eval(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's final evaluation ``eval.json`` (None if missing)."""
    return read_json(Path(run_dir) / "eval.json")


def is_complete(run_dir: str | Path) -> bool:
    """Whether the run's ``summary.json`` says training finished."""
    summary = read_summary(run_dir)
    return bool(summary and summary.get("complete"))


def is_resumable(run_dir: str | Path) -> bool:
    """Whether the run has a ``last`` checkpoint to continue from."""
    return (Path(run_dir) / "checkpoints" / "last.pt").is_file()


def set_aside(run_dir: str | Path) -> Path:
    """Rename a partial run folder to ``<name>.partial-<utc>`` so a fresh run can start."""
    run_dir = Path(run_dir)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    dst = run_dir.with_name(f"{run_dir.name}.partial-{stamp}")
    run_dir.rename(dst)
    return dst


def find_runs(root: str | Path) -> list[Path]:
    """The training run folders (a ``config.yaml`` and a ``summary.json``) under ``root``,
    sorted by path; set-aside ``.partial-`` folders are skipped."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.parent for p in root.rglob("summary.json")
                  if (p.parent / "config.yaml").is_file() and ".partial-" not in p.parent.name)


EPISODE_COLUMNS = ("episode", "return", "length", "collided", "clear_time", "env_step")


def read_episodes(metrics_csv: str | Path,
                  columns: tuple[str, ...] = EPISODE_COLUMNS) -> dict[str, np.ndarray]:
    """The ``kind=episode`` rows of a run's ``metrics.csv`` as float arrays (empty cell: NaN)."""
    cols: dict[str, list[float]] = {k: [] for k in columns}
    with Path(metrics_csv).open(newline="") as f:
        for row in csv.DictReader(f):
            if row["kind"] != "episode":
                continue
            for k in cols:
                v = row.get(k, "")
                cols[k].append(float(v) if v not in ("", None) else float("nan"))
    return {k: np.asarray(v) for k, v in cols.items()}


# How a folder was made -------------------------------------------------------------------
def versions() -> dict[str, str]:
    """Versions of Python and the libraries the results depend on."""
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for dist in ("dqjl_marl", "numpy", "torch", "torchrl", "tensordict", "gymnasium",
                 "pettingzoo", "eclipse-sumo", "matplotlib", "ray"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True,
                               text=True, cwd=Path(__file__).parent, timeout=10)
        if head.returncode == 0:
            out["git"] = head.stdout.strip() + (" (modified)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def machine() -> str:
    import platform

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU(s) {cpu}".strip()
