"""The run-folder contract, the statistics record of result files and the one atomic writer
(files only; below ``train``).

A training run folder, written by ``dqjl train`` (every algorithm) and read by evaluation,
``dqjl variants``, ``dqjl learners``, ``dqjl reproduce`` and ``dqjl report``::

    <run>/config.yaml         the resolved recipe (strict; its algorithm: :func:`algorithm_name`)
    <run>/metrics.csv         one row per logged event, ``kind`` = episode | update | eval | ...
    <run>/checkpoints/        last.pt (resume) and best.pt (best held-out score)
    <run>/eval.json           the final evaluation on the recipe's suite
    <run>/summary.json        written last; ``complete: true`` once training finished

A run is *complete* when ``summary.json`` says so; a folder with ``checkpoints/last.pt`` but no
complete summary is *resumable*; any other existing folder is *partial* (started, never
checkpointed) and is moved aside by :func:`set_aside`; :func:`run_state` is the one rule that
``dqjl variants`` and ``dqjl reproduce`` apply before training into a folder. A run's identity
(scenario, algorithm, seed) is read from its ``config.yaml`` (:func:`run_identity`), never
parsed from the folder name.

Every mean in a result file is one record ``{"mean", "ci", "n"}`` (:func:`stat_record`,
:func:`reduction_record`; the paired EMV reduction against siren is always named
:data:`REDUCTION_KEY`); :func:`read_stat` also reads the older forms still on disk.

:func:`write_atomic` is the one atomic writer of the package (text, bytes, or a callback that
writes a file such as ``fig.savefig``/``torch.save``): every result file is either absent or
whole. This module imports only the standard library, numpy, :mod:`dqjl_marl.config` and
:mod:`dqjl_marl.core` (``params`` for :func:`scenario_params`, ``metrics`` for the records).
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
from dqjl_marl.core.metrics import MeanCI, mean_ci, paired_reduction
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


# Statistics records ---------------------------------------------------------------------------
REDUCTION_KEY = "emv_reduction_vs_siren"
"""The one name of the paired EMV passing time reduction against ``siren`` [%] in result files:
a run's ``eval.json``, an evaluation's and a SUMO study's ``summary.json``."""


def stat_record(values: Any) -> dict[str, float | int]:
    """``{"mean", "ci", "n"}`` of the finite ``values`` (mean, 95% CI half-width, count:
    :func:`dqjl_marl.core.mean_ci`): the one statistics record of every result file."""
    return mean_ci(values).as_dict("ci")


def reduction_record(baseline: Any, candidate: Any) -> dict[str, float | int]:
    """:func:`stat_record`'s form of the paired reduction [%] of ``candidate`` against
    ``baseline`` on the same scenarios (:func:`dqjl_marl.core.paired_reduction`)."""
    return MeanCI(*paired_reduction(baseline, candidate)).as_dict("ci")


OLD_KEYS = {"ci95": "ci", "reduction_pct": "mean",
            "emv_time_reduction_vs_siren_pct": REDUCTION_KEY, "reduction_vs_siren": REDUCTION_KEY}
"""Keys of result files written before the records were unified -> this version's keys: a
run's ``eval.json`` had ``ci95`` and ``emv_time_reduction_vs_siren_pct``, a SUMO study's
``summary.json`` ``ci95``, ``reduction_pct`` and ``reduction_vs_siren``."""


def upgrade_keys(obj: Any) -> Any:
    """A result file's parsed JSON with the keys of :data:`OLD_KEYS` renamed (recursively), so
    that readers of this version's files read older ones too (:func:`read_eval`; the report
    reads SUMO summaries through it)."""
    if isinstance(obj, dict):
        return {OLD_KEYS.get(k, k): upgrade_keys(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [upgrade_keys(v) for v in obj]
    return obj


def read_stat(record: Any) -> MeanCI | None:
    """A statistics record of a result file as :class:`~dqjl_marl.core.MeanCI`, in the form
    this version writes (:func:`stat_record`) or an older one, so that folders written before
    the formats were unified stay readable: ``ci95`` for ``ci`` (runs' ``eval.json``, SUMO
    summaries), ``reduction_pct`` for ``mean`` (SUMO reductions), a ``[mean, ci, n]`` list
    (SUMO totals). None for None or an empty record."""
    if not record:
        return None
    if isinstance(record, dict):
        mean = record.get("mean", record.get("reduction_pct"))
        ci = record.get("ci", record.get("ci95"))
        n = record.get("n")
    else:
        mean, ci, n = [*record, None, None, None][:3]
    nan = float("nan")
    return MeanCI(nan if mean is None else float(mean), nan if ci is None else float(ci),
                  0 if n is None else int(n))


# Run folders ----------------------------------------------------------------------------------
def safe_name(label: str) -> str:
    """``label`` as a folder name: every character but letters, digits and ``-_.+=`` -> ``_``
    (the evaluation folders of ``dqjl evaluate``, ``dqjl reproduce`` and its learned
    controllers)."""
    return "".join(ch if ch.isalnum() or ch in "-_.+=" else "_" for ch in label)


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
    return from_mapping(schema, with_legacy_defaults(schema, data), source=str(path))


def with_legacy_defaults(schema: type, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with the values that keys added to ``schema`` after a run was written had
    before they existed (``schema.LEGACY_DEFAULTS``, e.g. the per-agent recipe's ``demo_loss:
    margin``; a callable value is applied to ``data``), so that old run folders and checkpoints
    load, evaluate and resume as trained."""
    for key, value in getattr(schema, "LEGACY_DEFAULTS", {}).items():
        if key not in data:
            data[key] = value(data) if callable(value) else value
    return data


def read_run_mapping(run_dir: str | Path) -> dict[str, Any]:
    """The raw ``config.yaml`` mapping of a run folder (no schema; for identity and dispatch)."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.yaml)")
    return read_yaml(path)


ALGORITHM_KEYS = ("algorithm", "learner", "variant")
"""The config keys that name a run's algorithm, in the order they are looked up: ``algorithm``
(the learning recipes ``dqfd``, ``marl_dqfd``), ``learner`` (the multi-agent learners),
``variant`` (the DQN family); :mod:`dqjl_marl.train.registry` dispatches on the same keys."""


def algorithm_name(config: dict[str, Any]) -> str | None:
    """The algorithm a recipe or run config mapping names (:data:`ALGORITHM_KEYS`), or None."""
    for key in ALGORITHM_KEYS:
        if config.get(key):
            return str(config[key])
    return None


def run_identity(run_dir: str | Path) -> dict[str, Any]:
    """``{"scenario", "algorithm", "seed", "env_overrides"}`` of a run, from its config.yaml.

    ``algorithm`` is :func:`algorithm_name` of the config (``dqfd``, ``iql``, ``ddqn``, ...).
    """
    data = read_run_mapping(run_dir)
    return {"scenario": data.get("scenario"), "algorithm": algorithm_name(data),
            "seed": data.get("seed"), "env_overrides": dict(data.get("env_overrides") or {})}


def read_summary(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's ``summary.json`` (None while it is missing or half-written)."""
    return read_json(Path(run_dir) / "summary.json")


def read_eval(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's final evaluation ``eval.json`` (None if missing), in this version's keys
    (:func:`upgrade_keys`: files from before the records were unified read the same)."""
    data = read_json(Path(run_dir) / "eval.json")
    return None if data is None else upgrade_keys(data)


def is_complete(run_dir: str | Path) -> bool:
    """Whether the run's ``summary.json`` says training finished."""
    summary = read_summary(run_dir)
    return bool(summary and summary.get("complete"))


def is_resumable(run_dir: str | Path) -> bool:
    """Whether the run has a ``last`` checkpoint to continue from."""
    return (Path(run_dir) / "checkpoints" / "last.pt").is_file()


RUN_STATES = ("new", "complete", "resumable", "partial")


def run_state(run_dir: str | Path, episodes: int | None = None) -> str:
    """What to do with a run folder before training into it: the one skip/resume rule of
    ``dqjl variants`` and ``dqjl reproduce`` (every algorithm).

    ``complete``: :func:`is_complete` and at least ``episodes`` trained (skip it);
    ``resumable``: :func:`is_resumable` (continue it, to ``episodes`` when that is more);
    ``partial``: it exists but has nothing to resume (:func:`set_aside`, then train afresh);
    ``new``: no folder.
    """
    run_dir = Path(run_dir)
    if is_complete(run_dir):
        done = (read_summary(run_dir) or {}).get("episodes", 0)
        if episodes is None or done >= episodes:
            return "complete"
    if is_resumable(run_dir):
        return "resumable"
    return "partial" if run_dir.exists() else "new"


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
