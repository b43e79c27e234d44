"""``summarize``: a SUMO study's ``episodes.csv`` -> ``summary.json`` / ``summary.md``,
``cells.csv``, ``mdp_vs_sumo.csv`` and the figures (drawn by
:mod:`dqjl_marl.report.sensitivity_plots`)."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.experiments.sensitivity_store import (
    REFERENCE,
    read_rows,
)
from dqjl_marl.report.sensitivity_plots import plot_heatmap, plot_sensitivity
from dqjl_marl.runs import REDUCTION_KEY, read_stat, reduction_record, stat_record, write_atomic


def _num(v: str) -> float:
    try:
        if v in ("True", "False"):
            return float(v == "True")
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _table(rows: list[dict[str, str]]) -> dict[str, Any]:
    """Per system: index -> row (status ok)."""
    out: dict[str, dict[int, dict[str, str]]] = {}
    for r in rows:
        out.setdefault(r["system"], {})[int(r["index"])] = r
    return out


def mdp_metrics(suite_name: str, policy: str | None, indices: list[int]) -> dict[str, dict]:
    """Core (MDP) metrics of ``none``, ``siren`` and the policy on the suite's scenarios."""
    from dqjl_marl.policies import make_policy, rollout
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.resolve import resolve_policy

    suite = load_suite(suite_name)
    params = suite.params()
    state = suite.build(indices, params=params)
    pols: dict[str, Any] = {"none": make_policy("none"), "siren": make_policy("siren")}
    if policy:
        pols["rl"] = resolve_policy(policy)
    out = {}
    for name, pol in pols.items():
        _final, m, _ = rollout(params, pol, state)
        out[name] = {int(i): {k: float(m[k][j]) for k in ("emv_passing_time", "clear_time",
                                                         "collided", "n_instructed")}
                     for j, i in enumerate(indices)}
    return out


def summarize(out: str | Path, with_mdp: bool = True) -> dict[str, Any]:
    """Write ``summary.json``, ``summary.md``, the figures and ``mdp_vs_sumo.csv`` into ``out``."""
    out = Path(out)
    study = json.loads((out / "study.json").read_text())
    rows = read_rows(out / "episodes.csv")
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    by = _table(ok)
    from dqjl_marl.sumo.systems import SYSTEMS

    systems = [s for s in SYSTEMS if s in by]
    cells = sorted({(_num(r["spacing"]), _num(r["v_b"])) for r in rows})
    per_cell: dict[str, dict[str, Any]] = {}
    for s in systems:
        per_cell[s] = {}
        for sp, vb in cells:
            vals = [_num(r["emv_passing_time"]) for r in by[s].values()
                    if _num(r["spacing"]) == sp and _num(r["v_b"]) == vb]
            per_cell[s][f"{sp:g}/{vb:g}"] = {"spacing": sp, "v_b": vb,
                                            **stat_record(np.array(vals))}
    reductions: dict[str, dict[str, Any]] = {}
    if "siren" in by:
        base = by["siren"]
        for s in systems:
            if s == "siren":
                continue
            reductions[s] = {}
            for sp, vb in cells:
                idx = [i for i, r in base.items() if _num(r["spacing"]) == sp
                       and _num(r["v_b"]) == vb and i in by[s]]
                b = np.array([_num(base[i]["emv_passing_time"]) for i in idx])
                c = np.array([_num(by[s][i]["emv_passing_time"]) for i in idx])
                reductions[s][f"{sp:g}/{vb:g}"] = {"spacing": sp, "v_b": vb,
                                                  **reduction_record(b, c)}
            allidx = [i for i in base if i in by[s]]
            reductions[s]["all"] = reduction_record(
                np.array([_num(base[i]["emv_passing_time"]) for i in allidx]),
                np.array([_num(by[s][i]["emv_passing_time"]) for i in allidx]))
    ref_key = f"{REFERENCE['spacing']:g}/{REFERENCE['v_b']:g}"
    reference = {
        "cell": REFERENCE,
        "passing_time": {s: per_cell[s].get(ref_key) for s in systems},
        REDUCTION_KEY: {s: reductions.get(s, {}).get(ref_key) for s in reductions},
    }
    totals = {}
    for s in systems:
        r_s = list(by[s].values())
        totals[s] = {
            "episodes": len(r_s),
            "emv_passing_time": stat_record(np.array([_num(r["emv_passing_time"])
                                                      for r in r_s])),
            "clear_time": stat_record(np.array([_num(r["clear_time"]) for r in r_s])),
            "collision_rate": float(np.mean([_num(r["collided"]) for r in r_s])) if r_s else 0,
            "blocked_rate": float(np.mean([not np.isfinite(_num(r["emv_passing_time"]))
                                           for r in r_s])) if r_s else 0,
            "emergency_brake_rate": float(np.mean([_num(r["n_emergency_brakes"]) > 0
                                                   for r in r_s])) if r_s else 0,
            "n_instructed": stat_record(np.array([_num(r["n_instructed"]) for r in r_s])),
            "wall_s_median": float(np.median([_num(r["wall_s"]) for r in r_s])) if r_s else 0,
        }
    seeds = sorted({int(r["seed"]) for r in rows})
    summary = {
        "study": study,
        "sumo_version": sorted({r["sumo_version"] for r in ok}) or [study.get("sumo_version")],
        "backend": sorted({r["backend"] for r in ok}),
        "seeds": {"first": seeds[0] if seeds else None, "last": seeds[-1] if seeds else None,
                  "count": len(seeds), "rule": "scenario i of the suite has seed suite.seed + i;"
                  " SUMO --seed = episode_key mod (2^31 - 1)"},
        "policy": study.get("policy"),
        "episodes_ok": len(ok),
        "episodes_failed": len(failed),
        "failed": [{"index": r["index"], "system": r["system"], "error": r["error"]}
                   for r in failed],
        "totals": totals,
        "passing_time_per_cell": per_cell,
        REDUCTION_KEY: reductions,
        "reference_cell": reference,
    }
    if with_mdp:
        idx = sorted({int(r["index"]) for r in ok})
        if idx:
            summary["mdp_vs_sumo"] = _mdp_vs_sumo(out, study, by, idx)
    write_atomic(out / "summary.json", json.dumps(summary, indent=2, default=_json) + "\n")
    write_atomic(out / "summary.md", _markdown(summary))
    write_atomic(out / "cells.csv", _cells_csv(per_cell, reductions))
    with contextlib.suppress(ImportError):
        plot_sensitivity(per_cell, out / "sensitivity.png")
        if reductions:
            plot_heatmap(reductions, out / "heatmap.png")
    return summary


def _cells_csv(per_cell: dict[str, dict], reductions: dict[str, dict]) -> str:
    """One row per (system, cell): mean passing time with CI, reduction against siren with CI."""
    lines = [f"system,spacing,v_b,n,emv_passing_time_mean,emv_passing_time_ci,"
             f"{REDUCTION_KEY}_mean,{REDUCTION_KEY}_ci"]
    for s, cells in per_cell.items():
        for key, c in sorted(cells.items(), key=lambda kv: (kv[1]["spacing"], kv[1]["v_b"])):
            r = reductions.get(s, {}).get(key, {})
            lines.append(
                f"{s},{c['spacing']:g},{c['v_b']:g},{c['n']},{c['mean']:.4f},{c['ci']:.4f},"
                f"{r.get('mean', math.nan):.4f},{r.get('ci', math.nan):.4f}")
    return "\n".join(lines) + "\n"


def _json(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _mdp_vs_sumo(out: Path, study: dict, by: dict, idx: list[int]) -> list[dict[str, Any]]:
    core = mdp_metrics(study["suite"], study.get("policy"), idx)
    pairs = [("none", "none"), ("siren", "siren"), ("rl", "rl_replay"), ("rl", "rl_closed_loop")]
    table = []
    lines = ["index,mdp_policy,sumo_system,mdp_emv_passing_time,sumo_emv_passing_time,"
             "mdp_clear_time,sumo_clear_time,mdp_collided,sumo_collided"]
    for core_name, sys_name in pairs:
        if core_name not in core or sys_name not in by:
            continue
        common = [i for i in idx if i in by[sys_name]]
        mp_ = np.array([core[core_name][i]["emv_passing_time"] for i in common])
        sp_ = np.array([_num(by[sys_name][i]["emv_passing_time"]) for i in common])
        mc = np.array([core[core_name][i]["clear_time"] for i in common])
        sc = np.array([_num(by[sys_name][i]["clear_time"]) for i in common])
        mcol = np.array([core[core_name][i]["collided"] for i in common])
        scol = np.array([_num(by[sys_name][i]["collided"]) for i in common])
        for j, i in enumerate(common):
            lines.append(f"{i},{core_name},{sys_name},{mp_[j]:.4f},{sp_[j]:.4f},{mc[j]:.4f},"
                         f"{sc[j]:.4f},{int(mcol[j])},{int(scol[j])}")
        table.append({
            "mdp_policy": core_name, "sumo_system": sys_name, "n": len(common),
            "mdp_emv_passing_time": stat_record(mp_), "sumo_emv_passing_time": stat_record(sp_),
            "mdp_clear_time": stat_record(mc), "sumo_clear_time": stat_record(sc),
            "mdp_clear_rate": float(np.isfinite(mc).mean()),
            "sumo_clear_rate": float(np.isfinite(sc).mean()),
            "mdp_collision_rate": float(mcol.mean()), "sumo_collision_rate": float(scol.mean()),
            "passing_time_diff_mean": float(np.nanmean(sp_ - mp_)),
        })
    write_atomic(out / "mdp_vs_sumo.csv", "\n".join(lines) + "\n")
    return table


def _fmt(record: Any) -> str:
    st = read_stat(record)
    return "-" if st is None else format_mean_ci(st.mean, st.ci, 2, n=st.n)


def _markdown(s: dict[str, Any]) -> str:
    st = s["study"]
    lines = [
        f"# SUMO sensitivity study: suite `{st['suite']}`", "",
        f"- SUMO {', '.join(map(str, s['sumo_version']))}, backend {', '.join(s['backend'])}",
        f"- policy for the RL systems: `{s['policy']}`",
        f"- seeds: {s['seeds']['count']} scenarios, seeds {s['seeds']['first']}.."
        f"{s['seeds']['last']} ({s['seeds']['rule']})",
        f"- episodes: {s['episodes_ok']} ok, {s['episodes_failed']} failed", "",
        "## All scenarios", "",
        "| system | EMV passing time [s] | clear time [s] | collision rate | "
        "emergency-brake rate | EMV blocked | vehicles instructed |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, t in s["totals"].items():
        lines.append(f"| {name} | {_fmt(t['emv_passing_time'])} | {_fmt(t['clear_time'])} | "
                     f"{t['collision_rate']:.3f} | {t['emergency_brake_rate']:.3f} | "
                     f"{t['blocked_rate']:.3f} | "
                     f"{_fmt(t['n_instructed'])} |")
    lines += ["", "## Reduction of EMV passing time against siren (all scenarios)", "",
              "| system | reduction [%] |", "|---|---|"]
    for name, r in s[REDUCTION_KEY].items():
        a = r["all"]
        lines.append(f"| {name} | {format_mean_ci(a['mean'], a['ci'], n=a['n'])} |")
    ref = s["reference_cell"]
    lines += ["", f"## Reference cell: v_b = {ref['cell']['v_b']} m/s, "
              f"{ref['cell']['spacing']} m/veh (the paper: {ref['cell']['paper_reduction_pct']}%"
              " for its RL system against siren)", "",
              "| system | EMV passing time [s] | reduction vs siren [%] |", "|---|---|---|"]
    for name, pt in ref["passing_time"].items():
        red = ref[REDUCTION_KEY].get(name)
        red_s = format_mean_ci(red["mean"], red["ci"]) if red else "-"
        lines.append(f"| {name} | {_fmt(pt)} | {red_s} |")
    if s.get("mdp_vs_sumo"):
        lines += ["", "## MDP (core) against SUMO on the same scenarios", "",
                  "| MDP policy | SUMO system | n | EMV passing MDP [s] | EMV passing SUMO [s] | "
                  "clear MDP [s] | clear SUMO [s] | cleared MDP/SUMO | collisions MDP/SUMO |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in s["mdp_vs_sumo"]:
            lines.append(
                f"| {r['mdp_policy']} | {r['sumo_system']} | {r['n']} | "
                f"{_fmt(r['mdp_emv_passing_time'])} | {_fmt(r['sumo_emv_passing_time'])} | "
                f"{_fmt(r['mdp_clear_time'])} | {_fmt(r['sumo_clear_time'])} | "
                f"{r['mdp_clear_rate']:.2f}/{r['sumo_clear_rate']:.2f} | "
                f"{r['mdp_collision_rate']:.3f}/{r['sumo_collision_rate']:.3f} |")
    if s["failed"]:
        lines += ["", "## Failed episodes", ""]
        lines += [f"- {f['index']} / {f['system']}: {f['error']}" for f in s["failed"][:50]]
    return "\n".join(lines) + "\n"
