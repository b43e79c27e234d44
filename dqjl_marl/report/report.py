"""The reproduction report's sections (the learned controllers of :mod:`.learned` first, then
the paper recipe's reproduction: training, policies, SUMO, time-space, differences).

The document and its writers live in :mod:`dqjl_marl.report.document` (markdown and
self-contained HTML from the same blocks, ``report.json`` the manifest of every figure and table,
which the tests check); :func:`dqjl_marl.report.build.build_report` calls :func:`write_report`
with what it reads from a reproduce folder.

A docs copy (``docs_copy``) writes ``report.md`` with downscaled, palette-quantized PNGs under
``img/`` (small enough to commit).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

from dqjl_marl import runs
from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.report.document import (  # noqa: F401 (re-exported)
    Block,
    Report,
    _rel,
    _small_png,
    copy_for_docs,
    manifest,
    render_html,
    render_markdown,
    write_documents,
)
from dqjl_marl.report.learned import learned_section
from dqjl_marl.report.plots import mdp_vs_sumo_figure as _mdp_vs_sumo_figure

PAPER_REDUCTION_PCT = 14.89
REF_SPACING, REF_VB = 12.5, 5.0


# Helpers -------------------------------------------------------------------------------------
def _load(path: Path) -> Any:
    """A result file in this version's keys (:func:`dqjl_marl.runs.upgrade_keys`: SUMO
    summaries written before the records were unified read the same); None if missing."""
    data = runs.read_json(path)
    return None if data is None else runs.upgrade_keys(data)


def _fmt(mean: float | None, ci: float | None = None, d: int = 1) -> str:
    return format_mean_ci(mean, ci, d)


def _stat(record: Any, d: int = 1) -> str:
    """A statistics record of any form (:func:`dqjl_marl.runs.read_stat`) as ``mean ± ci``."""
    st = runs.read_stat(record)
    return "-" if st is None else _fmt(st.mean, st.ci, d)


def _table_lines(md: str) -> list[str]:
    return [ln for ln in md.splitlines() if ln.startswith("|")]


# Sections ------------------------------------------------------------------------------------
def _header(rep: Report, out: Path, prof, markers, timings, command, executor, versions,
            machine) -> None:
    import datetime as _dt

    b = rep.section("How this report was made")
    b.append(("code", command))
    total = sum(timings.values())
    b.append(("p", f"Date: {_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}. "
                   f"Machine: {machine}. Executor: {executor}. Profile `{prof.name}`: "
                   f"{prof.description} (stated time: about {prof.expected_minutes:g} min)."))
    b.append(("p", "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + "."))
    lines = ["| stage | wall time [s] | finished (UTC) |", "|---|---|---|"]
    for st, m in markers.items():
        lines.append(f"| {st} | {m['wall_s']:.0f} | {m['finished']} |")
    lines.append(f"| total (before the report) | {total:.0f} | |")
    b.append(("table", ("stage_timings", lines)))
    b.append(("p", "A stage is skipped when its marker (`stages/<stage>.json`) holds the hash "
                   "of its current inputs, so rerunning the command resumes an interrupted run; "
                   "the times above are those of the run that did the work."))


def _training(rep: Report, out: Path, markers) -> None:
    b = rep.section("Training: the four centralized variants (the paper's training figure)")
    central = out / "train" / "central"
    if (central / "comparison.png").is_file():
        b.append(("img", ("learning_curves", central / "comparison.png",
                          "Running-mean training return of DQN, Double DQN, Dueling DQN and "
                          "3DQN (mean over seeds, band min..max); the paper's curves settle "
                          "near -250.")))
    if (central / "table.md").is_file():
        md = (central / "table.md").read_text()
        b.append(("table", ("training_table", _table_lines(md))))
        note = [ln for ln in md.splitlines() if ln and not ln.startswith("|")]
        if note:
            b.append(("p", " ".join(note)))
    learners = markers["train"]["outputs"].get("learners") or []
    curves = out / "train" / "learners" / "learning_curves.png"
    if learners and curves.is_file():
        b.append(("img", ("learner_curves", curves,
                          "Decentralized learners: running-mean training return per run.")))
    if learners:
        lines = ["| run | episodes | env steps | wall [s] | last-100 training score |",
                 "|---|---|---|---|---|"]
        for r in learners:
            s = _load(Path(r) / "summary.json") or {}
            lines.append(f"| {Path(r).name} | {s.get('episodes', '-')} | "
                         f"{s.get('env_steps', '-')} | {_fmt(s.get('wall_s'), d=0)} | "
                         f"{_fmt(s.get('train_score_last100'))} |")
        b.append(("table", ("learners_table", lines)))
    elif not learners:
        b.append(("p", "This profile trains no decentralized learner."))


def _policies(rep: Report, out: Path, ev: dict) -> dict[str, Any]:
    comp = _load(out / "eval" / "compare_all" / "compare.json") or {}
    b = rep.section("All policies in the MDP")
    md = (out / "eval" / "compare_all" / "compare.md")
    b.append(("p", f"Suite `{comp.get('suite')}` (preset {comp.get('preset')}), "
                   f"{comp.get('n_common')} scenarios evaluated by every policy; means with "
                   "95% CIs over scenarios; the reduction is the paired reduction of EMV passing "
                   "time against `siren` on the same scenarios. Rules, the Monte Carlo planner "
                   "and every trained run (centralized variants and decentralized learners)."))
    b.append(("table", ("all_policies", _table_lines(md.read_text()))))
    b = rep.section("Reduction against siren per cell, with 95% confidence intervals")
    cmp_dir = out / "eval" / "compare"
    for name, fname, cap in (
        ("reduction_heatmap", "heatmap_reduction.png",
         "EMV passing time reduction against siren [%] per (spacing, v_b) cell; each cell "
         "shows the mean and its paired 95% CI half-width."),
        ("collision_heatmap", "heatmap_collision.png",
         "Collision rate [%] per cell (the paper's model punishes yielding: see below)."),
    ):
        if (cmp_dir / fname).is_file():
            b.append(("img", (name, cmp_dir / fname, cap)))
    return comp


def _reference_mdp(comp: dict) -> list[str]:
    lines = ["| policy | n | EMV passing time [s] | reduction vs siren [%] | collision rate [%] |"
             " the paper |", "|---|---|---|---|---|---|"]
    for lab, pol in comp.get("policies", {}).items():
        cell = next((c for c in pol["cells"] if c["spacing"] == REF_SPACING
                     and c["v_b"] == REF_VB), None)
        if cell is None:
            continue
        red = cell.get("emv_reduction_vs_siren")
        lines.append(
            f"| {lab} | {cell['n']} | {_fmt(cell['emv_passing_time']['mean'], cell['emv_passing_time']['ci'], 2)} | "  # noqa: E501
            f"{_fmt(red['mean'], red['ci']) if red else '-'} | "
            f"{_fmt(100 * cell['collided']['mean'], 100 * cell['collided']['ci'])} | "
            f"{'+' + str(PAPER_REDUCTION_PCT) + ' (RL, in SUMO)' if lab == 'siren' else ''} |")
    return lines


def _sumo(rep: Report, out: Path, markers, comp) -> dict[str, Any]:
    studies = markers.get("sumo", {}).get("outputs", {}) if "sumo" in markers else {}
    b = rep.section(f"The reference cell (n = 12, v_b = 5 m/s) against the paper's "
                    f"{PAPER_REDUCTION_PCT}%")
    b.append(("p", "The paper reports that its RL system saves 14.89% of the EMV passing time "
                   "against the siren benchmark in SUMO at v_b = 5 m/s and about 12 m/veh "
                   "(paper_grid: 12.5 m/veh, n = 12). First the MDP, then SUMO."))
    ref_lines = _reference_mdp(comp)
    if len(ref_lines) > 2:
        b.append(("table", ("reference_cell_mdp", ref_lines)))
    sumo_ref = ["| study | system | RL policy | EMV passing time [s] | reduction vs siren [%] |"
                " the paper [%] |", "|---|---|---|---|---|---|"]
    summaries: dict[str, Any] = {}
    for name, st in studies.items():
        s = _load(Path(st["folder"]) / "summary.json")
        if not s:
            continue
        summaries[name] = s
        ref = s["reference_cell"]
        for sys_name, pt in ref["passing_time"].items():
            red = ref[runs.REDUCTION_KEY].get(sys_name)
            paper = str(PAPER_REDUCTION_PCT) if sys_name.startswith("rl_") else "-"
            sumo_ref.append(
                f"| {name} | {sys_name} | {_short(st['policy'])} | "
                f"{_stat(pt, 2)} (n={pt['n'] if pt else 0}) | {_stat(red)} | {paper} |")
    if summaries:
        b.append(("table", ("reference_cell_sumo", sumo_ref)))
    b = rep.section("SUMO sensitivity study (the paper's sensitivity figure)")
    if not summaries:
        b.append(("p", "No SUMO study in this run."))
    for name, s in summaries.items():
        folder = Path(studies[name]["folder"])
        b.append(("p", f"Study `{name}`: systems {', '.join(s['study']['systems'])}, policy of "
                       f"the RL systems `{_short(s['policy'])}`, SUMO "
                       f"{', '.join(map(str, s['sumo_version']))}; {s['episodes_ok']} "
                       f"episodes ok, {s['episodes_failed']} failed."))
        if (folder / "sensitivity.png").is_file():
            b.append(("img", (f"sensitivity_{name}", folder / "sensitivity.png",
                              "EMV passing time against spacing, one line per background "
                              "speed, one panel per system (band: 95% CI).")))
        if (folder / "heatmap.png").is_file():
            b.append(("img", (f"sumo_heatmap_{name}", folder / "heatmap.png",
                              "SUMO: reduction against siren per cell with 95% CIs.")))
        lines = ["| system | EMV passing time [s] | clear time [s] | collision rate | "
                 "vehicles instructed | reduction vs siren [%] |", "|---|---|---|---|---|---|"]
        for sys_name, t in s["totals"].items():
            red = s[runs.REDUCTION_KEY].get(sys_name, {}).get("all")
            lines.append(
                f"| {sys_name} | {_stat(t['emv_passing_time'], 2)} | "
                f"{_stat(t['clear_time'], 2)} | {t['collision_rate']:.3f} | "
                f"{_stat(t['n_instructed'], 2)} | {_stat(red)} |")
        b.append(("table", (f"sumo_totals_{name}", lines)))
    b = rep.section("MDP against SUMO on the same scenarios")
    for name, s in summaries.items():
        rows = s.get("mdp_vs_sumo") or []
        if not rows:
            continue
        lines = ["| study | MDP policy | SUMO system | n | EMV passing MDP [s] | "
                 "EMV passing SUMO [s] | collisions MDP/SUMO |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(
                f"| {name} | {r['mdp_policy']} | {r['sumo_system']} | {r['n']} | "
                f"{_stat(r['mdp_emv_passing_time'], 2)} | "
                f"{_stat(r['sumo_emv_passing_time'], 2)} | "
                f"{r['mdp_collision_rate']:.3f}/{r['sumo_collision_rate']:.3f} |")
        b.append(("table", (f"mdp_vs_sumo_{name}", lines)))
        fig = Path(studies[name]["folder"]) / "mdp_vs_sumo.png"
        if _mdp_vs_sumo_figure(Path(studies[name]["folder"]) / "mdp_vs_sumo.csv", fig):
            b.append(("img", (f"mdp_vs_sumo_{name}", fig,
                              "EMV passing time of each scenario in the MDP (x) and in SUMO "
                              "(y); the diagonal is agreement.")))
    if not summaries:
        b.append(("p", "No SUMO study in this run."))
    return summaries


def _short(policy: str | None) -> str:
    if policy is None:
        return "-"
    return Path(policy).name if "/" in str(policy) else str(policy)


def _time_space(rep: Report, out: Path, ev: dict) -> None:
    b = rep.section("Time-space diagrams")
    fig = out / "eval" / "compare" / "time_space.png"
    idx = ev.get("time_space_index")
    if fig.is_file():
        b.append(("img", ("time_space", fig,
                          f"Scenario {idx} of the suite (the reference cell when it is "
                          f"evaluated) under {', '.join(ev.get('key_policies', []))}: "
                          "vehicle positions against time, lane 0 (EMV lane) and lane 1.")))
    else:
        skipped = out / "eval" / "compare" / "time_space_skipped.txt"
        b.append(("p", skipped.read_text() if skipped.is_file() else "No time-space figure."))
    dist = out / "eval" / "compare" / "passing_time_distribution.png"
    if dist.is_file():
        b.append(("img", ("passing_time_distribution", dist,
                          "Distribution of EMV passing time per policy (collision rate above).")))


def _differences(rep: Report, comp: dict, summaries: dict, prof) -> None:
    b = rep.section("Where we differ from the paper, and why")
    pols = comp.get("policies", {})

    def red(label: str) -> str:
        p = pols.get(label)
        r = p and p["overall"].get("emv_reduction_vs_siren")
        return _fmt(r["mean"], r["ci"]) + "%" if r else "-"

    e = prof.evaluate
    planner = next((k for k in pols if k.startswith("planner")), None)
    rl_ref = []
    for name, s in summaries.items():
        r = s["reference_cell"][runs.REDUCTION_KEY].get("rl_replay")
        if r and math.isfinite(r["mean"]):
            rl_ref.append(f"{_stat(r)}% (study `{name}`, policy "
                          f"`{_short(s['policy'])}`)")
    items = [
        "**Learning curves.** The paper's DDQN and Dueling curves settle near -250; on the "
        "project's model (docs/model.md) the variants here learn to stop colliding and plateau "
        "near the score of "
        "never instructing anybody (`none`): clearing lane 0 safely needs a long coordinated "
        "sequence of instructions, and epsilon-greedy exploration with a -2000 penalty at the "
        "first mistake converges to doing nothing (docs/results_dqn.md)."
        + (" This run uses the short `fast` recipe, so its curves are shorter than the paper's "
           "2000 episodes." if prof.centralized.recipe != "paper" else ""),
        "**The 14.89% reference cell.** The paper's SUMO saving is not reproduced by the "
        "learned controllers (docs/results_sumo.md: the paper-recipe DDQN instructs about one "
        "vehicle per episode, so the EMV mostly follows the traffic). "
        + ("Here, in SUMO at the reference cell, the replayed RL system gives "
           + "; ".join(rl_ref) + " against the paper's +14.89%. " if rl_ref else "")
        + "Coordinated early yielding (the mechanism the paper relies on) does save time: "
        f"`safe_sequential` {red('safe_sequential')}"
        + (f" and the planner {red(planner)}" if planner else "")
        + " against siren over the evaluated MDP scenarios (docs/results_eval.md, "
        "docs/results_sumo.md).",
        "**The paper's model punishes yielding.** A vehicle that is not instructed keeps its "
        "speed (docs/model.md §4), so the follower of a braking car crashes unless it is "
        "instructed too; "
        "the siren benchmark itself collides in most MDP episodes. Compare passing times among "
        "policies with (near) zero collisions.",
        "**SUMO does not crash.** In SUMO the same scenarios are driven by Krauss car-following, "
        "so siren is collision-free and faster there than in the MDP (the MDP-against-SUMO "
        "table above).",
        f"**Scenarios and seeds.** Fixed, seeded suites: here `{e.suite}` with "
        f"{e.scenarios_per_cell or 'all'} scenarios per cell in the MDP and "
        f"{prof.sumo.scenarios_per_cell or 'all'} in SUMO (the paper: 5 per cell in SUMO; "
        "`paper_grid` has 30).",
        "**Decentralized learners** (one agent per vehicle: IQL, VDN, QMIX, MAPPO, IPPO) are not "
        "in the paper; they are this project's extension (docs/tutorial_marl.md)"
        + (f", trained here with {', '.join(ls.recipe for ls in prof.decentralized)}."
           if prof.decentralized else "; this profile trains none."),
    ]
    b.append(("list", items))
    b.append(("p", "Modelling choices that differ from the paper "
                   "(docs/model.md §14, 'Departures from the paper'):"))
    b.append(("table", ("departures", _departures() or [
        "| paper | here | why |", "|---|---|---|",
        "| collision when `x_i + d < x_j - l_j` | `follower front + d > leader rear` | the "
        "printed inequality is the wrong way round (it would flag every safe pair) |",
        "| pull-over one step after stopping | in the step the speed reaches 0 | removes a "
        "zero-speed step that only delays clearing by `dt` |",
        "| `T <= L / (v_b dt)` | `T_max = ceil(L / (v_b dt))` steps | an integer step limit |",
        "| vehicle order unspecified | lane 0 front to back, then lane 1 | the authors' code "
        "does the same |",
        "| EMV only in SUMO | EMV simulated beside the MDP (not in its state or reward) | "
        "metrics and the siren benchmark need it; the reward is unchanged |",
        "| constant speed for non-yielding cars | constant speed (`paper`), IDM optional "
        "(`realistic`) | the paper's rule makes followers of a braking car crash |",
        "| one random stream | counter-based streams keyed per episode | batched == single "
        "envs without Python loops |",
    ])))


def _departures() -> list[str] | None:
    """The departures table of ``docs/model.md`` when the package runs from a checkout (the
    table below is the fallback of an installed package)."""
    path = Path(__file__).resolve().parents[2] / "docs" / "model.md"
    if not path.is_file():
        return None
    text = path.read_text(encoding="utf-8")
    found = re.search(r"^## (?:\d+\. )?Departures from the paper", text, re.M)
    if found is None:
        return None
    head = found.start()
    lines = []
    for ln in text[head:].splitlines()[1:]:
        if ln.startswith("## "):
            break
        if ln.startswith("|"):
            lines.append(ln)
        elif lines:
            break
    return lines if len(lines) > 2 else None


def write_report(out: Path, prof, markers: dict[str, Any], timings: dict[str, float],
                 command: str, executor: str, versions: dict[str, str], machine: str,
                 docs_copy: str | Path | None = None) -> dict[str, Any]:
    """Write ``report.md``, ``report.html`` and ``report.json`` into ``out`` (and a small copy
    into ``docs_copy``); returns the manifest."""
    out = Path(out)
    rep = Report(f"Reproduction of Su et al. (TRB 2021): profile `{prof.name}`")
    _header(rep, out, prof, markers, timings, command, executor, versions, machine)
    learned_section(rep, out, markers)  # the project's recipes lead; the reproduction follows
    _training(rep, out, markers)
    ev = markers["evaluate"]["outputs"]
    comp = _policies(rep, out, ev)
    summaries = _sumo(rep, out, markers, comp)
    _time_space(rep, out, ev)
    _differences(rep, comp, summaries, prof)
    return write_documents(rep, out, docs_copy)


__all__ = ["PAPER_REDUCTION_PCT", "Report", "render_html", "render_markdown", "write_report"]
