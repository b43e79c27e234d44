"""The learned controllers of ``dqjl reproduce``: the runs of the profile's ``best`` recipes.

Each run is evaluated on the suite under *its own training model* (``scenario`` and
``env_overrides`` of its config.yaml, read with :func:`dqjl_marl.runs.run_identity`, never
from the folder name), beside ``none``, ``siren`` and ``safe_sequential`` on that same model
and the same scenarios. The layout under ``eval/learned/``::

    <model>/<policy>/        ``dqjl evaluate`` folders (siren first: the others' baseline)
    <model>/compare_all/     ``dqjl compare`` of them (compare.json: the report's table)
    <model>/episode/         one recorded reference episode: ``frames.npz`` (road strips of
                             the best run, siren and safe_sequential, subsampled) and
                             ``episode.json``; the report draws the GIF from these files

``<model>`` is the preset (``paper``, ``realistic``), with the overrides appended when a run
has some. Rolling out and rendering the strips happens here (it needs the policies); the report
(:mod:`dqjl_marl.report.animation`) only reads the arrays and writes the GIF.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.runs import run_identity, safe_name, write_atomic

#: The rules every learned controller is tabled against (on its own model).
BASELINES = ("siren", "none", "safe_sequential")
#: The policies of the animated episode beside the learned controller.
EPISODE_RULES = ("siren", "safe_sequential")
REALISTIC = "realistic"


def mean_return(folder: str | Path) -> float:
    """Mean return of an evaluation folder's ``summary.json`` (-inf when undefined)."""
    s = json.loads((Path(folder) / "summary.json").read_text())
    ret = s["overall"]["return"]["mean"]
    return ret if ret == ret else -float("inf")


def group_by_model(run_dirs: list[str]) -> dict[str, dict[str, Any]]:
    """``{model name: {"scenario", "env_overrides", "runs"}}`` from the runs' configs."""
    groups: dict[str, dict[str, Any]] = {}
    for r in run_dirs:
        ident = run_identity(r)
        scenario, ov = str(ident["scenario"]), dict(sorted(ident["env_overrides"].items()))
        name = safe_name(Path(scenario).stem + ("__" + ",".join(f"{k}={v}" for k, v in ov.items())
                                            if ov else ""))
        g = groups.setdefault(name, {"scenario": scenario, "env_overrides": ov, "runs": []})
        g["runs"].append(str(r))
    return groups


def evaluate_learned(run_dirs: list[str], suite: str, indices: list[int] | None, out: Path,
                     reference_index: int | None, *, workers: int, shard_size: int,
                     executor: Any, progress: bool = False,
                     log: Callable[[str], None] = print) -> dict[str, Any]:
    """Evaluate every run of ``run_dirs`` on its own model (module docstring); returns
    ``{model: {"scenario", "env_overrides", "runs", "folders", "compare", "best", "episode"}}``.
    """
    from dqjl_marl.experiments.compare import compare
    from dqjl_marl.experiments.evaluate import evaluate, policy_label

    result: dict[str, Any] = {}
    for name, g in group_by_model(run_dirs).items():
        folders: dict[str, str] = {}
        for spec in (*BASELINES, *g["runs"]):
            label = policy_label(spec)
            folder = out / name / safe_name(label)
            log(f"[evaluate] learned controllers, model {name}: {label}")
            evaluate(spec, suite, out=folder, workers=workers, shard_size=shard_size,
                     preset=g["scenario"], overrides=g["env_overrides"] or None,
                     indices=indices, progress=progress, executor=executor,
                     baseline=None if spec == "siren" else folders["siren"])
            folders[label] = str(folder)
        compare(list(folders.values()), out / name / "compare_all", figures=False)
        best = max(g["runs"], key=lambda r: mean_return(folders[policy_label(r)]))
        episode = None
        if reference_index is not None:
            specs = {policy_label(best): best, **{r: r for r in EPISODE_RULES}}
            episode = str(record_episode(specs, suite, reference_index, g["scenario"],
                                         g["env_overrides"], out / name / "episode"))
        result[name] = {**g, "folders": folders, "compare": str(out / name / "compare_all"),
                        "best": best, "episode": episode}
    return result


def realistic_best(learned: dict[str, Any]) -> str | None:
    """The best run trained (and evaluated) on the plain ``realistic`` model, if any."""
    g = learned.get(REALISTIC)
    return g["best"] if g and g["scenario"] == REALISTIC and not g["env_overrides"] else None


def record_episode(specs: dict[str, str], suite_ref: str, index: int, preset: str,
                   overrides: dict[str, Any], out: Path, width: int = 480, height: int = 64,
                   max_frames: int = 60) -> Path:
    """Roll out each policy of ``specs`` (label -> spec) on scenario ``index`` of the suite
    under ``preset`` and write the road strips (:func:`dqjl_marl.envs.render.road_strip`) of
    at most ``max_frames`` common steps to ``out/frames.npz`` (uint8 ``(P, F, H, W, 3)``), the
    labels, steps and metrics to ``out/episode.json``; returns ``out``."""
    from dqjl_marl.core import make_params
    from dqjl_marl.core.dynamics import step
    from dqjl_marl.core.metrics import episode_metrics
    from dqjl_marl.envs.render import road_strip
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.resolve import resolve_policy

    suite = load_suite(suite_ref)
    params = make_params(preset, **(overrides or {}))
    item = suite.items()[index]
    strips: list[list[np.ndarray]] = []
    metrics: dict[str, dict[str, float]] = {}
    for label, spec in specs.items():
        state = suite.build([index], params=params)
        policy = resolve_policy(spec)
        policy.reset(state, params, seed=index)
        frames = [road_strip(state, params, 0, width, height)]
        for _ in range(int(state.t_max.max()) + 1):
            if bool((state.terminated | state.truncated).all()):
                break
            state, _res = step(state, policy(state, params), params)
            frames.append(road_strip(state, params, 0, width, height))
        m = episode_metrics(state, params)
        metrics[label] = {k: float(m[k][0]) for k in ("emv_passing_time", "collided", "return",
                                                      "n_instructed") if k in m}
        strips.append(frames)
    n_steps = max(len(f) for f in strips)
    stride = max(1, math.ceil(n_steps / max_frames))
    steps = sorted({*range(0, n_steps, stride), n_steps - 1})
    arr = np.stack([np.stack([f[min(s, len(f) - 1)] for s in steps]) for f in strips])
    buf = io.BytesIO()
    np.savez_compressed(buf, frames=arr)
    write_atomic(out / "frames.npz", buf.getvalue())
    info = {"suite": suite.name, "index": index, "preset": preset, "overrides": overrides,
            "spacing": item["spacing"], "v_b": item["v_b"], "n": item["n"],
            "labels": list(specs), "dt": float(params.dt), "steps": steps,
            "episode_steps": {lab: len(f) - 1 for lab, f in zip(specs, strips, strict=True)},
            "metrics": metrics}
    write_atomic(out / "episode.json", json.dumps(info, indent=2))
    return out
