"""The report's leading section, "Learned controllers": the runs of the profile's ``best``
recipes, one table per training model against none, siren and safe_sequential on that model and
the same scenarios, their training curves and one animated reference episode per model.

Reads only files of a reproduce folder: ``train/best/`` (run folders, learning_curves.png),
``eval/learned/<model>/compare_all/compare.json`` and ``eval/learned/<model>/episode/``
(written by :mod:`dqjl_marl.experiments.learned`); the GIF is drawn here from the recorded
strips (:func:`dqjl_marl.report.animation.episode_gif`), so ``dqjl report`` rebuilds it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.report.animation import episode_gif
from dqjl_marl.report.document import Report
from dqjl_marl.runs import read_json

RULES = ("siren", "none", "safe_sequential")


def _row(label: str, st: dict) -> str:
    def cell(key: str, d: int, scale: float = 1.0) -> str:
        v = st.get(key) or {}
        m, c = v.get("mean"), v.get("ci")
        return format_mean_ci(None if m is None else scale * m, None if c is None else scale * c,
                              d)

    # The share of episodes in which the EMV gets through: the passing time's mean covers only
    # those (under `realistic` a stopped lane-0 car without a gap blocks it for good).
    n, n_emv = st.get("n"), (st.get("emv_passing_time") or {}).get("n")
    passes = f"{100.0 * n_emv / n:.1f}" if n and n_emv is not None else "-"
    return (f"| {label} | {st.get('n', '-')} | {cell('emv_passing_time', 2)} | {passes} | "
            f"{cell('emv_reduction_vs_siren', 1)} | {cell('collided', 1, 100.0)} | "
            f"{cell('return', 1)} |")


def model_table(comp: dict) -> list[str]:
    """Markdown lines: the learned runs first, then the rules, from a ``compare.json``."""
    lines = ["| policy | n | EMV passing time [s] | EMV passes [%] | reduction vs siren [%] "
             "| collision rate [%] | return |", "|---|---|---|---|---|---|---|"]
    pols = comp.get("policies", {})
    order = [k for k in pols if k not in RULES] + [k for k in RULES if k in pols]
    lines += [_row(f"**{k}**" if k not in RULES else k, pols[k]["overall"]) for k in order]
    return lines


def learned_section(rep: Report, out: Path, markers: dict[str, Any]) -> None:
    """Append the "Learned controllers" section (nothing when the profile has no ``best``)."""
    runs = markers["train"]["outputs"].get("best") or []
    if not runs:
        return
    ev = markers["evaluate"]["outputs"]
    learned = ev.get("learned") or {}
    b = rep.section("Learned controllers (the project's recipes)")
    b.append(("p", "The project's learning recipes (`configs/train/best_*.yaml`: n-step Double "
                   "DQN from demonstrations over a set network of the vehicle rows; the "
                   "decentralized one per agent), each run evaluated greedily, with no shield, "
                   "heuristic or planner in the loop, on the suite under **its own training "
                   "model**, beside `none`, `siren` and `safe_sequential` on that model and the "
                   "same scenarios. Means with 95% CIs over scenarios; the reduction is the "
                   "paired reduction of EMV passing time against `siren`. The paper recipe's "
                   "reproduction follows in the next sections."))
    for model, g in learned.items():
        ldir = out / "eval" / "learned" / model
        comp = read_json(ldir / "compare_all" / "compare.json") or {}
        b.append(("p", f"**Model `{g.get('scenario', model)}`**"
                       + (f" (overrides {g['env_overrides']})" if g.get("env_overrides") else "")
                       + f": suite `{comp.get('suite')}`, {comp.get('n_common')} scenarios."))
        b.append(("table", (f"learned_{model}", model_table(comp))))
        gif = episode_gif(ldir / "episode", ldir / "episode.gif")
        info = read_json(ldir / "episode" / "episode.json")
        if gif is not None and info:
            b.append(("img", (f"episode_{model}", gif,
                              f"One episode on the `{model}` model: scenario {info['index']} of "
                              f"`{info['suite']}` (n = {info['n']}, {info['spacing']:g} m/veh, "
                              f"v_b = {info['v_b']:g} m/s), top to bottom "
                              f"{', '.join(info['labels'])}. Blue: driving; yellow: instructed, "
                              "reacting; orange: braking; purple: stopped; magenta: crashed; "
                              "red: the EMV.")))
    lines = ["| run | model | seed | episodes | env steps | wall [s] | last-100 training score |",
             "|---|---|---|---|---|---|---|"]
    for r in runs:
        r = out / "train" / "best" / Path(r).name  # the folder itself: it may have moved
        s = read_json(r / "summary.json") or {}
        cfg = _load_yaml(r / "config.yaml")
        lines.append(f"| {Path(r).name} | {cfg.get('scenario', '-')} | {cfg.get('seed', '-')} | "
                     f"{s.get('episodes', '-')} | {s.get('env_steps', '-')} | "
                     f"{format_mean_ci(s.get('wall_s'), None, 0)} | "
                     f"{format_mean_ci(s.get('train_score_last100'), None, 1)} |")
    b.append(("table", ("best_runs", lines)))
    curves = out / "train" / "best" / "learning_curves.png"
    if curves.is_file():
        b.append(("img", ("best_curves", curves,
                          "The learning recipes' runs: running-mean training return.")))
    if ev.get("best_trained"):
        b.append(("p", f"The SUMO study `learned` uses `{Path(ev['best_trained']).name}` as its "
                       f"RL system: {ev.get('best_trained_why', 'the best trained run')}."))


def _load_yaml(path: Path) -> dict:
    from dqjl_marl.config import read_yaml

    return read_yaml(path) if path.is_file() else {}


__all__ = ["learned_section", "model_table"]
