"""The reproduction report: ``report.md`` and ``report.html`` from one list of sections.

Both files are written from the same blocks (headings, paragraphs, markdown tables, figures,
code), so no markdown converter is needed: the HTML is self-contained (figures embedded as
base64 PNG), the markdown links the figures by relative path. ``report.json`` is the manifest:
every figure and table of the report with its source file, which the tests check.

A docs copy (``docs_copy``) writes ``report.md`` with downscaled, palette-quantized PNGs under
``img/`` (small enough to commit).
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.runs import write_atomic

PAPER_REDUCTION_PCT = 14.89
REF_SPACING, REF_VB = 12.5, 5.0

Block = tuple[str, Any]


@dataclass
class Report:
    """Sections of blocks: ``("p", text)``, ``("table", (name, markdown lines))``,
    ``("img", (name, path, caption))``, ``("code", text)``."""

    title: str
    sections: list[tuple[str, list[Block]]] = field(default_factory=list)

    def section(self, heading: str) -> list[Block]:
        blocks: list[Block] = []
        self.sections.append((heading, blocks))
        return blocks


# Helpers -------------------------------------------------------------------------------------
def _load(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _fmt(mean: float | None, ci: float | None = None, d: int = 1) -> str:
    return format_mean_ci(mean, ci, d)


def _table_lines(md: str) -> list[str]:
    return [ln for ln in md.splitlines() if ln.startswith("|")]


def _rel(path: Path, root: Path) -> str:
    return os.path.relpath(path, root).replace(os.sep, "/")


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
            red = ref["reduction_vs_siren"].get(sys_name)
            paper = str(PAPER_REDUCTION_PCT) if sys_name.startswith("rl_") else "-"
            sumo_ref.append(
                f"| {name} | {sys_name} | {_short(st['policy'])} | "
                f"{_fmt(pt['mean'], pt['ci95'], 2) if pt else '-'} (n={pt['n'] if pt else 0}) |"
                f" {_fmt(red['reduction_pct'], red['ci95']) if red else '-'} | {paper} |")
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
            red = s["reduction_vs_siren"].get(sys_name, {}).get("all")
            lines.append(
                f"| {sys_name} | {_fmt(*t['emv_passing_time'][:2], 2)} | "
                f"{_fmt(*t['clear_time'][:2], 2)} | {t['collision_rate']:.3f} | "
                f"{_fmt(*t['n_instructed'][:2], 2)} | "
                f"{_fmt(red['reduction_pct'], red['ci95']) if red else '-'} |")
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
                f"{_fmt(*r['mdp_emv_passing_time'][:2], 2)} | "
                f"{_fmt(*r['sumo_emv_passing_time'][:2], 2)} | "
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


def _mdp_vs_sumo_figure(csv_path: Path, path: Path) -> bool:
    """Scatter of MDP against SUMO EMV passing time per scenario and system pair."""
    import csv

    import numpy as np
    from matplotlib.figure import Figure

    if not csv_path.is_file():
        return False
    with csv_path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return False
    fig = Figure(figsize=(4.6, 4.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    pairs = sorted({(r["mdp_policy"], r["sumo_system"]) for r in rows})
    hi = 0.0
    for k, (m, s) in enumerate(pairs):
        sel = [r for r in rows if r["mdp_policy"] == m and r["sumo_system"] == s]
        x = np.array([float(r["mdp_emv_passing_time"]) for r in sel])
        y = np.array([float(r["sumo_emv_passing_time"]) for r in sel])
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            hi = max(hi, float(x[ok].max()), float(y[ok].max()))
        ax.scatter(x[ok], y[ok], s=8, alpha=0.6, color=f"C{k}", label=f"{m} / {s}")
    ax.plot([0, hi], [0, hi], color="0.5", lw=1, ls=":")
    ax.set_xlabel("MDP EMV passing time [s]")
    ax.set_ylabel("SUMO EMV passing time [s]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    write_atomic(path, fig.savefig)
    return True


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
        r = s["reference_cell"]["reduction_vs_siren"].get("rl_replay")
        if r and math.isfinite(r["reduction_pct"]):
            rl_ref.append(f"{_fmt(r['reduction_pct'], r['ci95'])}% (study `{name}`, policy "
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


# Writers -------------------------------------------------------------------------------------
_INLINE = [(re.compile(r"\*\*(.+?)\*\*"), r"<b>\1</b>"), (re.compile(r"`([^`]+)`"),
                                                        r"<code>\1</code>")]


def _inline_html(text: str) -> str:
    s = html.escape(text, quote=False)
    for pat, rep in _INLINE:
        s = pat.sub(rep, s)
    return s


def _md_table_html(lines: list[str]) -> str:
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines
            if not re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", ln.strip())]
    if not rows:
        return ""
    head = "".join(f"<th>{_inline_html(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>"
                   for r in rows[1:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def render_markdown(rep: Report, root: Path, image_map: dict[Path, str] | None = None) -> str:
    out = [f"# {rep.title}", ""]
    for heading, blocks in rep.sections:
        out += [f"## {heading}", ""]
        for kind, val in blocks:
            if kind == "p":
                out += [val, ""]
            elif kind == "list":
                out += [f"- {item}" for item in val] + [""]
            elif kind == "code":
                out += ["```bash", val, "```", ""]
            elif kind == "table":
                out += [*val[1], ""]
            elif kind == "img":
                _name, path, cap = val
                ref = image_map[path] if image_map else _rel(path, root)
                out += [f"![{cap}]({ref})", "", f"*{cap}*", ""]
    return "\n".join(out)


_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
        "line-height:1.4}table{border-collapse:collapse;margin:1em 0;font-size:0.85em}"
        "td,th{border:1px solid #ccc;padding:3px 6px}th{background:#eee}img{max-width:100%}"
        "pre{background:#f4f4f4;padding:0.6em;overflow-x:auto}figcaption{font-size:0.85em;"
        "color:#444}")


def render_html(rep: Report) -> str:
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
           f"<title>{html.escape(rep.title)}</title><style>{_CSS}</style></head><body>",
           f"<h1>{html.escape(rep.title)}</h1>"]
    for heading, blocks in rep.sections:
        out.append(f"<h2>{_inline_html(heading)}</h2>")
        for kind, val in blocks:
            if kind == "p":
                out.append(f"<p>{_inline_html(val)}</p>")
            elif kind == "list":
                out.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in val)
                           + "</ul>")
            elif kind == "code":
                out.append(f"<pre>{html.escape(val)}</pre>")
            elif kind == "table":
                out.append(_md_table_html(val[1]))
            elif kind == "img":
                _name, path, cap = val
                data = base64.b64encode(Path(path).read_bytes()).decode()
                out.append(f"<figure><img alt='{html.escape(cap, quote=True)}' "
                           f"src='data:image/png;base64,{data}'><figcaption>"
                           f"{_inline_html(cap)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def manifest(rep: Report, root: Path) -> dict[str, Any]:
    """Every figure (path, bytes) and table (data rows) of the report."""
    figs, tables = {}, {}
    for _h, blocks in rep.sections:
        for kind, val in blocks:
            if kind == "img":
                figs[val[0]] = {"path": _rel(val[1], root), "bytes": Path(val[1]).stat().st_size}
            elif kind == "table":
                rows = [ln for ln in val[1][2:] if ln.startswith("|")]
                tables[val[0]] = {"rows": len(rows)}
    return {"figures": figs, "tables": tables}


def _small_png(src: Path, dst: Path, max_px: int = 900, colors: int = 64) -> None:
    """A downscaled, palette-quantized copy of a PNG (Pillow, a matplotlib dependency)."""
    from PIL import Image

    with Image.open(src) as im:
        im = im.convert("RGB")
        im.thumbnail((max_px, max_px))
        im = im.quantize(colors=colors)
        write_atomic(dst, lambda tmp: im.save(tmp, optimize=True))


def _atomic(path: Path, text: str) -> None:
    write_atomic(path, text)


def write_report(out: Path, prof, markers: dict[str, Any], timings: dict[str, float],
                 command: str, executor: str, versions: dict[str, str], machine: str,
                 docs_copy: str | Path | None = None) -> dict[str, Any]:
    """Write ``report.md``, ``report.html`` and ``report.json`` into ``out`` (and a small copy
    into ``docs_copy``); returns the manifest."""
    out = Path(out)
    rep = Report(f"Reproduction of Su et al. (TRB 2021): profile `{prof.name}`")
    _header(rep, out, prof, markers, timings, command, executor, versions, machine)
    _training(rep, out, markers)
    ev = markers["evaluate"]["outputs"]
    comp = _policies(rep, out, ev)
    summaries = _sumo(rep, out, markers, comp)
    _time_space(rep, out, ev)
    _differences(rep, comp, summaries, prof)
    _atomic(out / "report.md", render_markdown(rep, out))
    _atomic(out / "report.html", render_html(rep))
    man = manifest(rep, out)
    _atomic(out / "report.json", json.dumps(man, indent=2))
    if docs_copy:
        man["docs_copy"] = copy_for_docs(rep, docs_copy)
    return man


def copy_for_docs(rep: Report, docs_copy: str | Path) -> str:
    """``report.md`` with downscaled, palette-quantized PNGs under ``img/`` (small enough to
    commit) in ``docs_copy``; returns that folder."""
    dst = Path(docs_copy)
    (dst / "img").mkdir(parents=True, exist_ok=True)
    imap: dict[Path, str] = {}
    for _h, blocks in rep.sections:
        for kind, val in blocks:
            if kind == "img":
                _small_png(val[1], dst / "img" / f"{val[0]}.png")
                imap[val[1]] = f"img/{val[0]}.png"
    _atomic(dst / "report.md", render_markdown(rep, dst, imap))
    return str(dst)


__all__ = ["PAPER_REDUCTION_PCT", "Report", "render_html", "render_markdown", "write_report"]
