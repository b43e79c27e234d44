"""Tables and figures of the centralized sections of docs/results_learning.md.

From the `dqjl evaluate` folders of the learning study (``EV/<model>/<name>/episodes.csv``,
``<model>`` = paper, realistic; ``<name>`` = none, siren, safe_sequential, all_now, teacher
(``distill_central``'s planner teacher, ``dqjl_marl.train.teachers.PLANNER_TEACHER``),
``best_central__s<seed>``, ``distill_central__s<seed>``, ``ablation_<what>``) and the run folders
(``RUNS/best_central__<model>__s<seed>``):

- ``table``: per model, per seed and pooled over seeds: EMV passing time, its paired reduction
  against siren, collision rate, return and the paired return difference against
  safe_sequential, each mean ± 95% CI over the paper_grid scenarios; then the ablation rows.
- ``curves OUT.png``: training return (running mean over 100 episodes, mean over seeds)
  against env steps and against wall time, per model, with the none / siren / safe_sequential /
  planner levels of the training distribution drawn in (``train_dist`` suite: 200 scenarios for
  the rules, 50 for the planner).
- ``differ``: how often and where the learned policy's decision differs from what
  safe_sequential would do in the same state, along the learned policy's own episodes (first
  ``--n`` paper_grid scenarios of each model).
- ``bound SIREN [EVAL ...]``: the free-road bound of the EMV passing time
  (``core.free_road_passing_time``: the EMV alone on the segment, from ``v_b``) as a paired
  reduction against siren's evaluation folder, overall and per ``v_b``, and for each other
  folder of the same suite its own reduction beside the bound on the same pairs (the share of
  the possible saving it reaches); beside it the tighter one-vehicle bound
  (``core.one_vehicle_passing_time``: the EMV cannot pass before the rearmost lane-0 vehicle,
  reduced to that vehicle alone and instructed at its best step; ``--samples 0`` leaves it
  out), both also at the paper's reference cell (5 m/s, 12.5 m/veh) where the suite has it,
  and each folder's reduction per ``v_b``. Then the same comparison over *all* scenarios, where a
  blocked EMV (NaN: it never passes in the model) is charged a finite time: the free-road time
  plus ``D`` seconds, with the break-even ``D`` at which the policy ties siren, and (with
  ``--none NONE_EVAL``) the scenario's passing time under ``none``.

``python scripts/learning_report.py table runs/learning/eval``;
``python scripts/learning_report.py curves runs/learning docs/img/learning_curves.png``;
``python scripts/learning_report.py differ runs/learning --n 280``;
``python scripts/learning_report.py bound runs/eval/siren runs/eval/distill_central__s3``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from dqjl_marl import core
from dqjl_marl.runs import run_identity

KEYS = ("return", "collided", "emv_passing_time")
MODELS = ("paper", "realistic")
RECIPES = ("best_central", "distill_central")  # run evaluations named <recipe>__s<seed>


def load(ev: Path, model: str, name: str) -> dict[str, np.ndarray] | None:
    f = ev / model / name / "episodes.csv"
    if not f.is_file():
        return None
    rows = sorted(csv.DictReader(f.open()), key=lambda r: int(r["index"]))
    return {k: np.array([float(r[k]) for r in rows]) for k in KEYS}


def cell(x: np.ndarray, digits: int = 1) -> str:
    m = core.mean_ci(np.asarray(x, dtype=float))
    return core.format_mean_ci(m.mean, m.ci, digits)


def reduction(siren: np.ndarray, emv: np.ndarray) -> str:
    red, ci, _ = core.paired_reduction(siren, emv)
    return core.format_mean_ci(red, ci, 1)


def row(name: str, m: dict, base: dict, reps: int = 1) -> str:
    siren = np.tile(base["siren"]["emv_passing_time"], reps)
    safe = np.tile(base["safe_sequential"]["return"], reps)
    emv = m["emv_passing_time"]
    # Passing time is NaN where the EMV never gets through (blocked for good by a stopped lane-0
    # vehicle that finds no gap: docs/model.md §15); its mean covers the other episodes only.
    passes = 100.0 * np.isfinite(emv).mean()
    return (f"| {name} | {cell(emv, 2)} | {passes:.1f} | {reduction(siren, emv)} | "
            f"{cell(100 * m['collided'], 2)} | {cell(m['return'])} | "
            f"{cell(m['return'] - safe)} |")


def table(ev: Path) -> None:
    head = ("| policy | EMV passing time [s] | EMV passes [%] | vs siren [%] | collisions [%] | "
            "return | return − safe_sequential |\n|---|---|---|---|---|---|---|")
    for model in MODELS:
        base = {p: load(ev, model, p)
                for p in ("none", "siren", "safe_sequential", "all_now", "teacher")}
        if base["siren"] is None or base["safe_sequential"] is None:
            continue
        print(f"\n#### {model}\n\n{head}")
        for p, m in base.items():
            if m is not None:
                print(row(p, m, base))
        for recipe in RECIPES:
            seeds = [(s, m) for s in range(10)
                     if (m := load(ev, model, f"{recipe}__s{s}")) is not None]
            for s, m in seeds:
                print(row(f"{recipe} seed {s}", m, base))
            if len(seeds) > 1:
                pool = {k: np.concatenate([m[k] for _, m in seeds]) for k in KEYS}
                print(row(f"**{recipe}, {len(seeds)} seeds pooled**", pool, base, len(seeds)))
        for d in sorted((ev / model).glob("ablation_*")):
            m = load(ev, model, d.name)
            if m is not None:
                print(row(f"ablation: {d.name[len('ablation_'):]} (seed 0)", m, base))


def _levels(model: str) -> dict[str, float]:
    from dqjl_marl.policies import make_policy, rollout
    from dqjl_marl.suites import load_suite

    params = core.load_preset(model)
    suite = load_suite("train_dist")
    out = {}
    for name, n in (("none", 200), ("siren", 200), ("safe_sequential", 200), ("planner", 50)):
        state = suite.build(np.arange(n), params=params)
        _, m, _ = rollout(params, make_policy(name), state, seed=0)
        out[name] = float(np.mean(m["return"]))
    return out


def curves(runs: Path, out: Path) -> None:
    from dqjl_marl.report.style import grid, new_figure, save
    from dqjl_marl.runs import read_episodes

    fig, axes = new_figure((11, 7), nrows=2, ncols=2, squeeze=False)
    for r, model in enumerate(MODELS):
        levels = _levels(model)
        dirs = sorted(runs.glob(f"best_central__{model}__s*"))
        for c, xkey in enumerate(("env_step", "wall_s")):
            ax = axes[r][c]
            grid(ax)
            for d in dirs:
                ep = read_episodes(d / "metrics.csv", ("return", "env_step", "wall_s"))
                x, y = ep[xkey], ep["return"]
                k = min(100, len(y))
                run_mean = np.convolve(y, np.ones(k) / k, mode="valid")
                ax.plot(x[k - 1:], run_mean, lw=1.2, label=f"s{run_identity(d)['seed']}")
            for (name, v), style in zip(levels.items(), (":", "--", "-.", "-"), strict=True):
                ax.axhline(v, color="grey", ls=style, lw=1, label=f"{name} ({v:.0f})")
            ax.set_xlabel("env steps" if xkey == "env_step" else "wall time [s]")
            ax.set_ylabel("training return (running mean of 100)")
            ax.set_title(f"{model}")
            ax.set_ylim(-1600, -150)
            if c == 1:
                ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("best_central: training return; levels on the training distribution")
    save(fig, out)
    print(f"wrote {out}")


def differ(runs: Path, n: int) -> None:
    from dqjl_marl.policies.rules import to_central_action
    from dqjl_marl.policies.safe_sequential import safe_instructions
    from dqjl_marl.runs import is_complete
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.policy import load_policy

    suite = load_suite("paper_grid")
    for model in MODELS:
        params = core.load_preset(model)
        for d in sorted(runs.glob(f"best_central__{model}__s*")):
            if not is_complete(d):
                continue
            pol = load_policy(d)
            s = suite.build(np.arange(n), params=params)
            K = s.n_slots
            counts = {"decisions": 0, "same": 0, "learner waits, rule instructs": 0,
                      "learner instructs, rule waits": 0, "different vehicle": 0}
            where = {"lane 0": 0, "lane 1": 0}
            while not s.done.all():
                live = ~s.done
                a = pol.actions(s)
                e = to_central_action(s, safe_instructions(s, params))
                a_l, e_l = a[live], e[live]
                counts["decisions"] += int(live.sum())
                counts["same"] += int((a_l == e_l).sum())
                counts["learner waits, rule instructs"] += int(((a_l == K) & (e_l < K)).sum())
                counts["learner instructs, rule waits"] += int(((a_l < K) & (e_l == K)).sum())
                counts["different vehicle"] += int(((a_l < K) & (e_l < K) & (a_l != e_l)).sum())
                extra = live & (a < K) & (a != e)
                rows = np.nonzero(extra)[0]
                for lane in (0, 1):
                    where[f"lane {lane}"] += int((s.lane[rows, a[rows]] == lane).sum())
                s, _ = core.step(s, core.central_instructions(s, a), params)
            tot = counts["decisions"]
            pct = {k: f"{100 * v / tot:.2f}%" for k, v in counts.items() if k != "decisions"}
            print(f"{model} {d.name}: {tot} decisions; {pct}; learner's own instructions that "
                  f"differ, by lane of the vehicle: {where}")


def _episodes(folder: Path) -> tuple[dict[str, np.ndarray], str]:
    """An evaluation folder's per-scenario columns (by index) and its preset."""
    cols, meta = _evaluation(folder)
    return cols, meta["preset"]


def _evaluation(folder: Path) -> tuple[dict[str, np.ndarray], dict]:
    """An evaluation folder's per-scenario columns (by index, ``index`` among them) and its
    meta.json."""
    from dqjl_marl.experiments.compare import load_evaluation

    ev = load_evaluation(folder)
    rows = [ev["rows"][i] for i in sorted(ev["rows"])]
    keys = ("index", "seed", "v_b", "spacing", "emv_passing_time")
    return {k: np.array([float(r[k]) for r in rows]) for k in keys}, ev["meta"]


def _one_vehicle(meta: dict, index: np.ndarray, samples: int) -> np.ndarray:
    """``core.one_vehicle_passing_time`` of an evaluation's scenarios (rebuilt from its suite,
    preset and overrides as ``dqjl evaluate`` built them)."""
    from dqjl_marl.experiments.evaluate import suite_scenarios

    _, params, state = suite_scenarios(meta.get("suite_ref", meta["suite"]), meta["preset"],
                                       index.astype(np.int64), meta.get("overrides"))
    return core.one_vehicle_passing_time(state, params, samples=samples)[0]


def bound(siren_dir: Path, others: list[Path], none_dir: Path | None = None,
          samples: int = 32) -> None:
    siren, meta = _evaluation(siren_dir)
    preset = meta["preset"]
    free = core.free_road_passing_time(core.load_preset(preset), siren["v_b"])
    red, ci, n = core.paired_reduction(siren["emv_passing_time"], free)
    print(f"{siren_dir} ({preset}, {len(free)} scenarios): the EMV alone on the segment is "
          f"{red:.1f} ± {ci:.1f}% faster than siren over siren's {n} passing episodes")
    one = None
    if samples > 0:
        one = _one_vehicle(meta, siren["index"], samples)
        r1, c1, _ = core.paired_reduction(siren["emv_passing_time"], one)
        print(f"  the one-vehicle bound (core.one_vehicle_passing_time, {samples} samples): "
              f"{r1:.1f} ± {c1:.1f}% faster than siren on the same episodes")

    def subset(label: str, m: np.ndarray) -> None:
        r, c, k = core.paired_reduction(siren["emv_passing_time"][m], free[m])
        line = f"  {label}: free road {free[m][0]:.2f} s, {r:.1f} ± {c:.1f}% (n = {k})"
        if one is not None:
            r1, c1, _ = core.paired_reduction(siren["emv_passing_time"][m], one[m])
            line += f"; one vehicle {np.mean(one[m]):.2f} s, {r1:.1f} ± {c1:.1f}%"
        print(line)

    for vb in np.unique(siren["v_b"]):
        subset(f"v_b = {vb:g} m/s", siren["v_b"] == vb)
    # the paper's reference cell (5 m/s, 12.5 m/veh: its 14.89%), where the suite has it
    ref = np.isclose(siren["v_b"], 5.0) & np.isclose(siren["spacing"], 12.5)
    if ref.any():
        subset("reference cell (5 m/s, 12.5 m/veh)", ref)

    def same(d: Path) -> dict[str, np.ndarray]:
        ev, p = _episodes(d)
        if p != preset or not np.array_equal(ev["seed"], siren["seed"]):
            raise SystemExit(f"{d}: not the scenarios of {siren_dir} (preset {p!r} against "
                             f"{preset!r}, or other scenario seeds); evaluate it on the same "
                             "suite and preset")
        return ev

    none = None if none_dir is None else same(none_dir)["emv_passing_time"]
    for d in others:
        ev = same(d)
        pair = np.isfinite(ev["emv_passing_time"])  # the pairs of its own reduction
        r, c, k = core.paired_reduction(siren["emv_passing_time"], ev["emv_passing_time"])
        b, _, _ = core.paired_reduction(siren["emv_passing_time"][pair], free[pair])
        line = (f"{d}: {r:.1f} ± {c:.1f}% vs siren (n = {k}); the bound on the same pairs "
                f"{b:.1f}%: {100 * r / b:.0f}% of the possible saving")
        if one is not None:
            b1, _, _ = core.paired_reduction(siren["emv_passing_time"][pair], one[pair])
            line += f"; the one-vehicle bound {b1:.1f}%: {100 * r / b1:.0f}% of it"
        print(line)
        per = []
        for vb in np.unique(siren["v_b"]):
            m = siren["v_b"] == vb
            r, c, _ = core.paired_reduction(siren["emv_passing_time"][m], ev["emv_passing_time"][m])
            per.append(f"{vb:g}: {r:+.1f} ± {c:.1f}%")
        print(f"  per v_b [m/s] vs siren: {'; '.join(per)}")
        _charged(siren["emv_passing_time"], ev["emv_passing_time"], free, none)


def _charged(siren: np.ndarray, cand: np.ndarray, free: np.ndarray,
             none: np.ndarray | None) -> None:
    """Reductions over all scenarios with a blocked EMV charged a finite passing time."""

    def red(charge: np.ndarray) -> tuple[float, float, int]:
        return core.paired_reduction(np.where(np.isnan(siren), charge, siren),
                                     np.where(np.isnan(cand), charge, cand))

    # bisection on D for the sign change of the reduction (it moves monotonically with D: up
    # where siren blocks more often, down where the policy does)
    lo, hi = 0.0, 1000.0
    sign_lo = red(free + lo)[0] >= 0
    if sign_lo == (red(free + hi)[0] >= 0):
        even = "no D in [0, 1000] s"
    else:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if (red(free + mid)[0] >= 0) == sign_lo else (lo, mid)
        even = f"D = {lo:.1f} s"
    parts = [f"D = {D:g} s: {core.format_mean_ci(*red(free + D)[:2], 1)}%" for D in (0, 10, 20)]
    if none is not None:
        parts.append(f"at none's time: {core.format_mean_ci(*red(none)[:2], 1)}%")
    print(f"  all scenarios, a blocked EMV charged free road + D (blocked: siren "
          f"{100 * np.isnan(siren).mean():.1f}%, this {100 * np.isnan(cand).mean():.1f}%): "
          f"{'; '.join(parts)}; ties siren at {even}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("table")
    t.add_argument("ev", type=Path)
    c = sub.add_parser("curves")
    c.add_argument("runs", type=Path)
    c.add_argument("out", type=Path)
    d = sub.add_parser("differ")
    d.add_argument("runs", type=Path)
    d.add_argument("--n", type=int, default=280)
    b = sub.add_parser("bound")
    b.add_argument("siren", type=Path)
    b.add_argument("evals", type=Path, nargs="*")
    b.add_argument("--none", type=Path, default=None, help="a none evaluation of the same suite")
    b.add_argument("--samples", type=int, default=32,
                   help="episodes per scenario and instruction step of the one-vehicle bound "
                        "(0: leave it out; ~8 min for paper_grid's 1680 scenarios at 32)")
    args = ap.parse_args()
    if args.cmd == "table":
        table(args.ev)
    elif args.cmd == "curves":
        curves(args.runs, args.out)
    elif args.cmd == "bound":
        from dqjl_marl.config import ConfigError

        if args.samples < 0:
            raise SystemExit(f"--samples = {args.samples} is invalid; valid: >= 0 (0 leaves "
                             "the one-vehicle bound out)")

        try:
            bound(args.siren, args.evals, args.none, args.samples)
        except ConfigError as e:  # a folder that is no evaluation: the message, no traceback
            raise SystemExit(str(e)) from None
    else:
        differ(args.runs, args.n)


if __name__ == "__main__":
    main()
