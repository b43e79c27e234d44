"""``dqjl reproduce``: the paper's experiments end to end, from a profile, resumable by stage.

A profile (``configs/reproduce/{tiny,quick,paper}.yaml`` or a YAML path; loaded strictly) says
what to train, evaluate and simulate. The run folder ``OUT`` (default ``runs/reproduce-<name>``)::

    profile.yaml           the resolved profile
    stages/<stage>.json    done-markers: inputs' hash, wall time, outputs (written last)
    train/central/         ``dqjl variants`` layout: one run per (variant, seed), comparison.png
    train/learners/        one ``dqjl train`` run per (decentralized recipe, seed)
    train/best/            one ``dqjl train`` run per (best recipe, model, seed):
                           ``<recipe>__<scenario>__s<seed>``, learning_curves.png
    eval/<policy>/         ``dqjl evaluate`` folders (paper-grid subset, siren baseline)
    eval/compare_all/      the table of all policies (``dqjl compare``)
    eval/compare/          heatmaps (reduction with 95% CIs), time-space diagrams
    eval/learned/<model>/  the best runs on their own training model beside none, siren and
                           safe_sequential, and one recorded reference episode
                           (:mod:`~dqjl_marl.experiments.learned`)
    sumo/<study>/          ``dqjl sensitivity`` folders (sensitivity and heatmap figures,
                           MDP against SUMO)
    report.md, report.html, report.json (the manifest of every figure and table)

Stages run in order ``train -> evaluate -> sumo -> report``. A stage whose marker holds the
hash of its current inputs (its profile section and the upstream markers) is skipped; an
interrupted stage is rerun and resumes through the resumable pieces below it (every training
run, of any algorithm, is trained in-process through
:func:`dqjl_marl.train.registry.train_or_resume`: finished runs are skipped, checkpointed ones
resumed, started ones set aside; evaluation shards and SUMO episodes already written are
kept). The independent units (training runs, evaluation shards, SUMO episodes) go through one
:mod:`~dqjl_marl.experiments.executor` (``process`` or ``ray``); results are the same with
either.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dqjl_marl.config import ConfigError
from dqjl_marl.config import to_dict as _to_dict
from dqjl_marl.experiments.learned import mean_return
from dqjl_marl.experiments.profiles import (  # noqa: F401 (re-exported)
    BestSpec,
    CentralSpec,
    EvalSpec,
    LearnerSpec,
    Profile,
    SumoSpec,
    SumoStudy,
    _check_overrides,
    load_profile,
    profile_path,
)
from dqjl_marl.runs import find_runs, read_json, run_identity, safe_name, write_atomic

STAGES = ("train", "evaluate", "sumo", "report")
BEST_TRAINED = "best_trained"
"""SUMO policy placeholder: the best realistic-trained run of the profile's ``best`` recipes
(highest mean return on the realistic model) when there is one, else the trained run with the
highest mean MDP return in the evaluation."""


# Stage bookkeeping ---------------------------------------------------------------------------
def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_marker(out: Path, stage: str) -> dict[str, Any] | None:
    """The done-marker of ``stage`` (None while it is missing or half-written)."""
    return read_json(Path(out) / "stages" / f"{stage}.json")


def _subset(suite_ref: str, per_cell: int | None) -> list[int] | None:
    """Suite indices of the first ``per_cell`` scenarios of every cell (None: all)."""
    if per_cell is None:
        return None
    from dqjl_marl.suites import load_suite

    suite = load_suite(suite_ref)
    return [it["index"] for it in suite.items() if it["index"] % suite.scenarios_per_cell
            < per_cell]


@dataclass
class Context:
    profile: Profile
    out: Path
    executor: Any
    workers: int
    command: str
    progress: bool = False
    log: Callable[[str], None] = print


# Stage: train --------------------------------------------------------------------------------
def learner_job(recipe: str, seed: int, overrides: dict[str, Any], run_dir: str) -> dict:
    """Train, resume or skip one recipe's run in ``run_dir`` (an executor unit), in-process:
    the recipe with ``seed``, ``progress: false`` and the profile's ``overrides``, through
    :func:`dqjl_marl.train.registry.train_or_resume` (the rule of ``dqjl variants`` too: a
    complete run is skipped, a checkpointed one resumed, a partial one set aside). Returns the
    run's summary."""
    from dqjl_marl.train.registry import load_config, train_or_resume

    cfg = load_config(recipe, {"seed": seed, "progress": False, **overrides})
    return train_or_resume(cfg, Path(run_dir))


def stage_train(ctx: Context) -> dict[str, Any]:
    from dqjl_marl.experiments.variants import run_comparison

    prof = ctx.profile
    c = prof.centralized
    central = ctx.out / "train" / "central"
    runs: list[str] = []
    if c.variants:
        ctx.log(f"[train] {len(c.variants)} variant(s) x {len(c.seeds)} seed(s), recipe "
                f"{c.recipe}")
        run_comparison(c.recipe, list(c.seeds), central, episodes=c.episodes,
                       workers=ctx.workers, variants=list(c.variants), extra=dict(c.overrides),
                       executor=ctx.executor)
        runs += [str(p.resolve()) for p in find_runs(central) if p.parent == central
                 and (ident := run_identity(p))["algorithm"] in c.variants
                 and ident["seed"] in c.seeds]
    learners = ctx.out / "train" / "learners"
    jobs = [(ls.recipe, s, dict(ls.overrides), str((learners / ls.run_name(s)).resolve()))
            for ls in prof.decentralized for s in ls.seeds]
    best = ctx.out / "train" / "best"
    best_jobs = [(bs.recipe, s, {"scenario": bs.scenario, **dict(bs.overrides)},
                  str((best / bs.run_name(s)).resolve())) for bs in prof.best for s in bs.seeds]
    if jobs or best_jobs:
        ctx.log(f"[train] {len(jobs)} decentralized run(s), {len(best_jobs)} best-recipe run(s)")
        for _ in ctx.executor.map(learner_job, jobs + best_jobs):  # one pool: both in parallel
            pass
    learner_runs = [j[3] for j in jobs]
    if learner_runs:
        _learner_curves(learner_runs, learners / "learning_curves.png")
    best_runs = [j[3] for j in best_jobs]
    if best_runs:
        _learner_curves(best_runs, best / "learning_curves.png")
    return {"central": runs, "learners": learner_runs, "best": best_runs}


def _learner_curves(run_dirs: list[str], path: Path, window: int = 100) -> None:
    """Running-mean training return of every learner run (:func:`report.curves.runs_curves`)."""
    from dqjl_marl.report.curves import runs_curves

    runs_curves(run_dirs, path, window)


# Stage: evaluate ------------------------------------------------------------------------------
def stage_evaluate(ctx: Context, trained: dict[str, Any]) -> dict[str, Any]:
    from dqjl_marl.experiments.compare import compare
    from dqjl_marl.experiments.evaluate import evaluate, policy_label

    e = ctx.profile.evaluate
    indices = _subset(e.suite, e.scenarios_per_cell)
    specs = list(e.policies)
    if e.trained:
        specs += trained["central"] + trained["learners"]
    ev_dir = ctx.out / "eval"
    folders: dict[str, str] = {}
    order = ["siren", *[s for s in specs if s != "siren"]]  # siren first: the others' baseline
    for spec in order:
        label = policy_label(spec)
        folder = ev_dir / safe_name(label)
        ctx.log(f"[evaluate] {label}")
        evaluate(spec, e.suite, out=folder, workers=ctx.workers, shard_size=e.shard_size,
                 indices=indices, progress=ctx.progress,
                 baseline=None if spec == "siren" else folders["siren"], executor=ctx.executor)
        folders[label] = str(folder)
    labels = list(folders)
    compare([folders[k] for k in labels], ev_dir / "compare_all", figures=False)
    key = _key_policies(labels, trained, folders, ctx.profile)
    ts = e.time_space_index if e.time_space_index is not None else _reference_index(e.suite,
                                                                                  indices)
    compare([folders[k] for k in key], ev_dir / "compare", figures=True, time_space_index=ts)
    learned = {}
    if trained.get("best"):
        from dqjl_marl.experiments.learned import evaluate_learned

        learned = evaluate_learned(
            trained["best"], e.suite, indices, ev_dir / "learned",
            ts if ts is not None else (indices[0] if indices else 0), workers=ctx.workers,
            shard_size=e.shard_size, executor=ctx.executor, progress=ctx.progress, log=ctx.log)
    best, why = _best_trained(folders, trained, learned)
    return {"folders": folders, "key_policies": key, "best_trained": best,
            "best_trained_why": why, "time_space_index": ts, "learned": learned}


def _key_policies(labels: list[str], trained: dict[str, Any], folders: dict[str, str],
                  prof: Profile) -> list[str]:
    """The policies of the figures: the rules and the planner, the best centralized run and
    the best run of each decentralized recipe (every run makes the figures unreadable; the
    full table has them all). A trained run's label is its folder's name; the recipes' runs
    are named by the profile (:meth:`LearnerSpec.run_name`), never parsed."""
    central = {Path(p).name for p in trained["central"]}
    learners = {Path(p).name for p in trained["learners"]}
    fams: dict[str, list[str]] = {"central": [lab for lab in labels if lab in central]}
    for ls in prof.decentralized:
        members = fams.setdefault(Path(ls.recipe).stem, [])
        members += [n for s in ls.seeds if (n := ls.run_name(s)) in labels and n in learners
                    and n not in members]
    key = [lab for lab in labels if lab not in central | learners]
    for members in fams.values():
        if members:
            key.append(max(members, key=lambda lab: mean_return(folders[lab])))
    return key


def _reference_index(suite_ref: str, indices: list[int] | None) -> int | None:
    """First evaluated scenario of the paper's reference cell (12.5 m/veh, 5 m/s)."""
    from dqjl_marl.experiments.sensitivity import REFERENCE
    from dqjl_marl.suites import load_suite

    wanted = None if indices is None else set(indices)
    for it in load_suite(suite_ref).items():
        if (it["v_b"] == REFERENCE["v_b"] and it["spacing"] == REFERENCE["spacing"]
                and (wanted is None or it["index"] in wanted)):
            return int(it["index"])
    return None


def _best_trained(folders: dict[str, str], trained: dict[str, Any],
                  learned: dict[str, Any] | None = None) -> tuple[str | None, str]:
    """The SUMO studies' ``best_trained`` and why: the best realistic-trained run of the
    ``best`` recipes when the profile trains one (SUMO's car-following is closer to the
    realistic model), else the trained run folder with the highest mean return in the
    evaluation."""
    from dqjl_marl.experiments.learned import realistic_best

    real = realistic_best(learned or {})
    if real is not None:
        return real, "the best realistic-trained run of the best recipes (mean return on realistic)"
    runs = [p for p in trained["central"] + trained["learners"] if Path(p).name in folders]
    if not runs:
        return None, "no trained run"
    return (max(runs, key=lambda p: mean_return(folders[Path(p).name])),
            "the trained run with the highest mean return in the MDP evaluation")


# Stage: sumo ---------------------------------------------------------------------------------
def stage_sumo(ctx: Context, evaluated: dict[str, Any]) -> dict[str, Any]:
    from dqjl_marl.experiments.sensitivity import StudySpec, run_study

    s = ctx.profile.sumo
    indices = _subset(s.suite, s.scenarios_per_cell)
    out: dict[str, Any] = {}
    for st in s.studies:
        policy = st.policy
        if policy == BEST_TRAINED:
            policy = evaluated.get("best_trained")
            if policy is None:
                ctx.log(f"[sumo] study {st.name}: no trained run to use; skipped")
                continue
        ctx.log(f"[sumo] study {st.name}: {', '.join(st.systems)} (policy {policy})")
        spec = StudySpec(suite=s.suite, systems=tuple(st.systems), policy=policy,
                         indices=None if indices is None else tuple(indices))
        folder = ctx.out / "sumo" / st.name
        run_study(spec, folder, workers=ctx.workers, timeout_s=s.timeout_s,
                  progress=ctx.progress, executor=ctx.executor)
        out[st.name] = {"folder": str(folder), "policy": policy}
    return out


# Driver --------------------------------------------------------------------------------------
def run_reproduce(
    profile: str | Path | Profile,
    out: str | Path | None = None,
    executor: str = "process",
    workers: int | None = None,
    ray_address: str | None = None,
    stages: Sequence[str] | None = None,
    docs_copy: str | Path | None = None,
    command: str | None = None,
    progress: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) the profile's stages into ``out``; returns the stage markers.

    Args:
        profile: a profile name, YAML path or :class:`Profile`.
        out: run folder (default ``runs/reproduce-<profile name>``).
        executor: ``process`` or ``ray`` (same results).
        workers: processes / Ray tasks in flight (default: the CPU count).
        ray_address: a Ray cluster (``--executor ray``); default: a local instance.
        stages: run only these stages (their upstream markers must exist); default all.
        docs_copy: also write the report with small PNGs into this folder (``docs/...``).
        command: the command line recorded in the report.
    """
    from dqjl_marl.experiments.executor import make_executor
    from dqjl_marl.folder_lock import lock_folder

    prof = profile if isinstance(profile, Profile) else load_profile(profile)
    out = Path(out) if out else Path("runs") / f"reproduce-{prof.name}"
    # One writer per folder: a second `dqjl reproduce` on it stops here (held until return).
    lock = lock_folder(out, "reproduce folder")  # noqa: F841 - released with the frame
    wanted = list(STAGES) if stages is None else list(stages)
    bad = [s for s in wanted if s not in STAGES]
    if bad:
        raise ConfigError(f"stages {bad} are invalid; valid: {', '.join(STAGES)}")
    workers = os.cpu_count() or 1 if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"workers = {workers} is invalid; valid: >= 1")
    write_atomic(out / "profile.yaml", yaml.safe_dump(_to_dict(prof), sort_keys=False))
    command = command or "dqjl reproduce --profile " + prof.name
    ex = None
    markers: dict[str, dict[str, Any]] = {}
    sections = {"train": {"centralized": _to_dict(prof.centralized),
                          "decentralized": _to_dict(prof.decentralized),
                          "best": _to_dict(prof.best)},
                "evaluate": _to_dict(prof.evaluate), "sumo": _to_dict(prof.sumo),
                "report": {"name": prof.name, "docs_copy": str(docs_copy or "")}}
    upstream: dict[str, Any] = {}
    try:
        for stage in STAGES:
            inputs = {"section": sections[stage], "upstream": upstream.copy()}
            h = _hash(inputs)
            marker = read_marker(out, stage)
            if marker and marker.get("inputs_hash") == h and stage != "report":
                log(f"[{stage}] done earlier ({marker['wall_s']:.0f} s); skipped")
                markers[stage] = marker
                upstream[stage] = h
                continue
            if stage not in wanted:
                if any(s in wanted for s in STAGES[STAGES.index(stage) + 1:]):
                    raise ConfigError(f"stage {stage!r} is not done (no current marker in "
                                      f"{out / 'stages'}); run it first")
                break
            if marker and stage in ("evaluate", "sumo"):
                # Done with other inputs (a changed profile or retrained runs): start afresh.
                stale = out / ("eval" if stage == "evaluate" else "sumo")
                log(f"[{stage}] inputs changed since {marker['finished']}; removing {stale}")
                shutil.rmtree(stale, ignore_errors=True)
            if ex is None and stage != "report":
                ex = make_executor(executor, workers=workers, address=ray_address)
            log(f"[{stage}] running")
            t0 = time.monotonic()
            if stage == "train":
                result = stage_train(Context(prof, out, ex, workers, command, progress, log))
            elif stage == "evaluate":
                result = stage_evaluate(Context(prof, out, ex, workers, command, progress, log),
                                        markers["train"]["outputs"])
            elif stage == "sumo":
                result = stage_sumo(Context(prof, out, ex, workers, command, progress, log),
                                    markers["evaluate"]["outputs"])
            else:  # the same function as `dqjl report OUT`, from the files just written
                from dqjl_marl.report.build import build_report, write_run_info

                write_run_info(out, command, ex.describe() if ex else executor)
                result = build_report(out, docs_copy=docs_copy)
            marker = {"stage": stage, "inputs_hash": h, "wall_s": time.monotonic() - t0,
                      "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                      "outputs": result}
            write_atomic(out / "stages" / f"{stage}.json", json.dumps(marker, indent=2))
            markers[stage] = marker
            upstream[stage] = h
            log(f"[{stage}] finished in {marker['wall_s']:.0f} s")
    finally:
        if ex is not None:
            ex.close()
    return markers


__all__ = ["STAGES", "Profile", "load_profile", "read_marker", "run_reproduce"]
