"""``report.md`` / ``report.html`` / ``report.json`` of a finished folder, from its files alone.

:func:`build_report` is what ``dqjl report RUN_DIR`` runs and what the ``report`` stage of
``dqjl reproduce`` calls. It recognises two folders:

- a ``dqjl reproduce`` folder (``profile.yaml``, ``stages/<stage>.json`` markers, ``run_info.json``
  with the command, executor, versions and machine): the full reproduction report of
  :mod:`dqjl_marl.report.report`;
- a ``dqjl variants`` folder (``summary.json`` with ``rows``, ``table.md``, ``comparison.png``
  and one run folder per variant and seed): the learning curves, the final table and one row per
  run (its summary and final evaluation).

Nothing here imports the layers that wrote the files (train, experiments): the folder is the
interface (see :mod:`dqjl_marl.runs` for the run-folder contract).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

from dqjl_marl import runs
from dqjl_marl.config import read_yaml
from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.report.document import Report, write_documents
from dqjl_marl.report.report import write_report

#: The stages of a reproduce folder whose markers the report reads (in this order).
REPRODUCE_STAGES = ("train", "evaluate", "sumo")
RUN_INFO = "run_info.json"


def folder_kind(run_dir: str | Path) -> str:
    """``reproduce`` or ``variants``; a ValueError names what a folder must hold."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ValueError(f"{d} is not a folder")
    if (d / "profile.yaml").is_file() and (d / "stages").is_dir():
        return "reproduce"
    summary = runs.read_json(d / "summary.json")
    if isinstance(summary, dict) and "rows" in summary and (d / "table.md").is_file():
        return "variants"
    raise ValueError(
        f"{d} is neither a finished `dqjl reproduce` folder (profile.yaml + stages/) nor a "
        "`dqjl variants` folder (summary.json with rows + table.md)"
    )


def _namespace(obj: Any) -> Any:
    """A YAML mapping as attribute access (the report reads ``prof.evaluate.suite`` etc.)."""
    if isinstance(obj, dict):
        return SimpleNamespace(**{k: _namespace(v) for k, v in obj.items()})
    if isinstance(obj, list):
        return [_namespace(v) for v in obj]
    return obj


def write_run_info(out: str | Path, command: str, executor: str) -> dict[str, Any]:
    """Record how a reproduce folder was made (``run_info.json``) for :func:`build_report`."""
    info = {"command": command, "executor": executor, "versions": runs.versions(),
            "machine": runs.machine()}
    runs.write_json(Path(out) / RUN_INFO, info)
    return info


def _reproduce_report(out: Path, docs_copy: str | Path | None) -> dict[str, Any]:
    prof = _namespace(read_yaml(out / "profile.yaml"))
    markers: dict[str, Any] = {}
    for stage in REPRODUCE_STAGES:
        marker = runs.read_json(out / "stages" / f"{stage}.json")
        if marker is None:
            raise ValueError(f"{out} is not a finished reproduce folder: stage {stage!r} has "
                             f"no marker (stages/{stage}.json); run `dqjl reproduce` first")
        markers[stage] = marker
    info = runs.read_json(out / RUN_INFO) or {}
    timings = {k: v["wall_s"] for k, v in markers.items()}
    return write_report(
        out, prof, markers, timings,
        command=info.get("command", f"dqjl reproduce --profile {prof.name}"),
        executor=info.get("executor", "unknown"), versions=info.get("versions", {}),
        machine=info.get("machine", "unknown"), docs_copy=docs_copy,
    )


def _run_rows(out: Path) -> list[str]:
    lines = ["| run | algorithm | seed | episodes | env steps | wall [s] | final eval return | "
             "EMV passing time [s] | collision rate |", "|---|---|---|---|---|---|---|---|---|"]
    for r in runs.find_runs(out):
        ident, s, e = runs.run_identity(r), runs.read_summary(r) or {}, runs.read_eval(r)
        pol = (e or {}).get("policies", {}).get((e or {}).get("model"), {})

        def cell(key: str, d: int, pol=pol) -> str:
            st = pol.get(key) or {}
            return format_mean_ci(st.get("mean"), st.get("ci"), d)

        lines.append(
            f"| {r.relative_to(out).as_posix()} | {ident['algorithm']} | {ident['seed']} | "
            f"{s.get('episodes', '-')} | {s.get('env_steps', '-')} | "
            f"{format_mean_ci(s.get('wall_s'), None, 0)} | {cell('return', 1)} | "
            f"{cell('emv_passing_time', 2)} | {cell('collided', 3)} |")
    return lines


def _variants_report(out: Path, docs_copy: str | Path | None) -> dict[str, Any]:
    summary = runs.read_json(out / "summary.json")
    rep = Report(f"Variant comparison: recipe `{summary.get('recipe')}`, "
                 f"seeds {', '.join(map(str, summary.get('seeds', [])))}")
    b = rep.section("Learning curves")
    if (out / "comparison.png").is_file():
        b.append(("img", ("learning_curves", out / "comparison.png",
                          "Running-mean training return per variant (mean over seeds, band "
                          "min..max); the paper's DDQN and Dueling curves settle near -250.")))
    else:
        b.append(("p", "No comparison.png in this folder."))
    b = rep.section("Final evaluation on the held-out suite")
    md = (out / "table.md").read_text(encoding="utf-8")
    b.append(("table", ("variants_table", [ln for ln in md.splitlines() if ln.startswith("|")])))
    note = [ln for ln in md.splitlines() if ln and not ln.startswith("|")]
    if note:
        b.append(("p", " ".join(note)))
    b = rep.section("Runs")
    b.append(("table", ("runs_table", _run_rows(out))))
    b.append(("p", "Each run folder follows the run-folder contract (config.yaml, metrics.csv, "
                   "checkpoints/, eval.json, summary.json); identities are read from config.yaml."))
    return write_documents(rep, out, docs_copy)


def build_report(run_dir: str | Path, docs_copy: str | Path | None = None) -> dict[str, Any]:
    """Write ``report.md``, ``report.html`` and ``report.json`` into ``run_dir`` from its files
    (and a small-PNG copy of ``report.md`` into ``docs_copy``); returns the manifest.

    Raises:
        ValueError: ``run_dir`` is not a finished reproduce folder nor a variants folder.
    """
    out = Path(run_dir)
    if folder_kind(out) == "reproduce":
        return _reproduce_report(out, docs_copy)
    return _variants_report(out, docs_copy)


__all__ = ["build_report", "folder_kind", "write_run_info"]
