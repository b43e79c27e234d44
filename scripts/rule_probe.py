"""Research probe (docs/results_learning.md, research log, "Session 22"): hand-written variants
of the rules, looking for a faster base than ``safe_sequential`` for an EMV-time teacher, on
the scenarios of ``scripts/policy_probe.py`` (same columns).

    python scripts/rule_probe.py realistic 14 siren:50 siren0:200 ss:batch1 ss:pipe=2
    python scripts/rule_probe.py realistic 14 --planner-base ss:batch1,pipe=2 \\
        "planner:candidates=none|safe|next,belief=reported,deadlock_cost=2000"

A spec is a variant below or anything ``dqjl evaluate -p`` takes:

- ``siren:R``: the siren rule with range ``R`` m (25 is siren); ``siren0:R`` the same for lane-0
  vehicles only (lane 1 never told to brake).
- ``ss:OPTS``: ``safe_sequential`` with options (comma-separated): ``batch1`` stops every
  pending lane-1 blocker of the rearmost lane-0 vehicle at once instead of one by one from the
  back (IDM followers brake behind a stopping leader under ``realistic``); ``pipe=N`` lets up to
  ``N`` lane-0 vehicles yield at once (the next one is the rearmost not yet instructed);
  ``pull_only`` allows, while a lane-0 vehicle yields, only pull-over instructions (no new
  lane-1 stops); ``reach`` instructs nothing whose rear is not beyond the furthest point where a
  lane-0 yielder still moving could stop (none while one still reacts: ``belief=reported``'s
  signal; ``b*`` lowered by 1 m/s^2 against the braking noise), so the vehicle behind never
  stops beside what is instructed ahead of it; ``early`` pulls the rearmost lane-0 vehicle
  over as soon as each of its lane-1 blockers has been told, has reacted and cannot stop closer
  than ``d`` behind its rear, instead of waiting until they stand behind it. ``ss:`` alone is
  ``safe_sequential``.

``--where`` adds, per spec and traffic density (n <= 8, 9-13, >= 14 vehicles), its EMV passing
time beside the one-vehicle bound (``core.one_vehicle_passing_time``) on the same passing
episodes, and when the rearmost lane-0 vehicle was instructed (the bound's vehicle); then, over
the episodes in which the EMV is blocked for good, what stands beside each stopped lane-0
vehicle that waits to pull over (at the end of the episode): a vehicle that pulled over, a
lane-1 vehicle stopped by instruction, or one stopped behind another (IDM).

``--save DIR`` writes each spec's per-scenario metrics to ``DIR/<position>.npz`` (with the
spec), and ``DIR/siren.npz``, for paired comparisons afterwards.

``python scripts/rule_probe.py --compare SAVED.npz EVAL_DIR`` compares saved metrics with a
``dqjl evaluate`` folder of the same scenarios (the probe's scenario ``i`` is the suite's
index ``i``: run with ``1`` for all of ``paper_grid``): the paired EMV passing-time reduction of
the saved spec against the folder's policy, and the paired return difference.

``--planner-base VARIANT`` replaces the planner's base rule (what its rollouts play after the
candidate, and its ``safe`` candidate) by an ``ss:`` variant: the planner module's
``safe_instructions`` is swapped for the variant in this process only. Neither is a shipped
policy; the variants are not collision-free by construction.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

import numpy as np
from policy_probe import report, scenarios

from dqjl_marl import core
from dqjl_marl.core.emv import siren_instructions
from dqjl_marl.policies import rollout
from dqjl_marl.policies.rules import Policy
from dqjl_marl.policies.safe_sequential import _rearmost
from dqjl_marl.train.resolve import resolve_policy


def _reach1(state, margin: float = 1.0) -> np.ndarray:
    """``(B, K)`` the furthest front position each vehicle can stop at if it yields: where it
    stands once stopped, ``x + v^2 / (2 (b* - margin))`` once its driver has reacted (``b*``
    lowered by ``margin`` against the braking noise, at least 0.5 m/s^2; IDM only brakes
    harder), ``inf`` while it still reacts (it keeps ``v_b`` for an unbounded geometric time)
    or is not instructed."""
    b = np.maximum(state.b_star - margin, 0.5)
    braking = state.z & (state.reaction <= 0)
    return np.where(braking, state.x + state.v ** 2 / (2.0 * b), np.inf)


def _reach(state) -> np.ndarray:
    """``(B,)`` the furthest of :func:`_reach1` over the lane-0 yielders still moving,
    ``-inf`` where none moves."""
    moving = state.real & ~state.departed & (state.lane == 0) & state.z & (state.v > 0.0)
    return np.where(moving, _reach1(state), -np.inf).max(axis=1)


def ss_variant(state, params, batch1: bool = False, pipe: int = 0, pull_only: bool = False,
               reach: bool = False, early: bool = False):
    """``(B, K)`` instructions of a ``safe_sequential`` variant (module docstring); with the
    defaults exactly ``policies.safe_sequential.safe_instructions`` (its steps are repeated
    here rather than given options in the package: the variants are a probe, not shipped
    rules; tests/scripts/test_rule_probe.py pins the default to the shipped rule)."""
    B, K = state.x.shape
    rows = np.arange(B)
    d = params.safety_gap
    active = state.real & ~state.departed
    lane0 = active & (state.lane == 0)
    lane1 = active & (state.lane == 1)
    stopped1 = lane1 & state.z & (state.v <= 0.0)
    moving1 = (lane1 & state.z & ~stopped1).any(axis=1)
    yielding0 = lane0 & state.z
    if pipe:
        r, has_r = _rearmost(lane0 & ~state.z, state.x)
        busy = yielding0.sum(axis=1) >= pipe
        if not batch1:
            busy |= moving1
    else:
        r, has_r = _rearmost(lane0, state.x)
        busy = yielding0.any(axis=1) | (moving1 & ~np.bool_(batch1))
    ok = has_r & ~state.z[rows, r] & ~busy & ~state.done
    x_r = state.x[rows, r][:, None]
    rear_r = (state.x - state.length)[rows, r][:, None]
    blocking = lane1 & (state.x - state.length < x_r + d)
    pending = blocking & ~stopped1
    out = np.zeros((B, K), dtype=bool)
    if batch1:
        out |= ok[:, None] & pending & ~state.z & state.connected
        has_k = pending.any(axis=1)
    else:
        k, has_k = _rearmost(pending, state.x)
        stop_k = ok & has_k & ~state.z[rows, k]
        out[rows[stop_k], k[stop_k]] = True
    if pull_only:
        out &= ~yielding0.any(axis=1)[:, None]
    clear = ~(blocking & (state.x + d > rear_r)).any(axis=1)
    if early:
        # pull r over as soon as every blocker has been told, has reacted, and cannot stop
        # closer than d behind r's rear now (r only moves forward, a blocker only up to there)
        has_k = (blocking & ~state.z).any(axis=1)
        clear = ~(blocking & (_reach1(state) + d > rear_r)).any(axis=1)
    pull_r = ok & ~has_k & clear
    out[rows[pull_r], r[pull_r]] = True
    if reach:
        # nothing new where a lane-0 yielder behind could still stop beside it: only vehicles
        # whose rear lies beyond every moving yielder's furthest stop (they only move forward)
        out &= (state.x - state.length) > (_reach(state) + d)[:, None]
    return out


class _Rule(Policy):
    def __init__(self, name: str, fn) -> None:
        self.name, self.fn = name, fn

    def __call__(self, state, params):
        return self.fn(state, params)


def _ss_options(opts: str) -> dict:
    kw: dict = {}
    for o in filter(None, opts.split(",")):
        key, _, val = o.partition("=")
        if key in ("batch1", "pull_only", "reach", "early"):
            kw[key] = True
        elif key == "pipe":
            kw["pipe"] = int(val)
        else:
            raise SystemExit(f"ss option {o!r} is invalid; valid: batch1, pipe=N, pull_only, "
                             "reach, early")
    return kw


def variant(spec: str):
    """A rule variant (module docstring) or ``None`` for a ``dqjl evaluate -p`` spec."""
    head, _, arg = spec.partition(":")
    if head in ("siren", "siren0") and arg.replace(".", "", 1).isdigit():
        lanes = (0, 1) if head == "siren" else (0,)
        return _Rule(spec, lambda s, p: siren_instructions(s, p, float(arg))
                     & np.isin(s.lane, lanes))
    if head == "ss":
        return _Rule(spec, partial(ss_variant, **_ss_options(arg)))
    return None


def where(label: str, final, m: dict, params, state, bound: np.ndarray) -> None:
    """The ``--where`` lines of one policy from its rollout (``final`` state and metrics
    ``m``) of the scenarios ``state`` (module docstring)."""
    rows = np.arange(state.batch_size)
    lane0 = state.real & (state.lane == 0)
    r = np.where(lane0, state.x, np.inf).argmin(axis=1)
    at = final.instructed_at[rows, r]
    t_r = np.where(at >= 0, at * params.dt, np.nan)
    n = state.real.sum(axis=1)
    e = m["emv_passing_time"]
    for name, g in (("n <= 8", n <= 8), ("n 9-13", (n > 8) & (n < 14)), ("n >= 14", n >= 14)):
        ok = g & np.isfinite(e)
        print(f"  {label.strip()} {name} ({g.sum()}): EMV {np.mean(e[ok]):.2f} s, the bound "
              f"{np.mean(bound[ok]):.2f} s on the same {ok.sum()} passing episodes (gap "
              f"{np.mean(e[ok] - bound[ok]):.2f} s); rearmost lane-0 vehicle instructed at "
              f"{np.nanmean(t_r[g]):.2f} s (never in {np.isnan(t_r[g]).mean():.0%})", flush=True)
    kinds = {"pulled over": 0, "lane-1, instructed": 0, "lane-1, queued": 0}
    d = params.safety_gap
    blocked = np.nonzero(np.isnan(e))[0]
    for b in blocked:
        act = final.real[b] & ~final.departed[b]
        stopped = act & (final.v[b] <= 0.0)
        for i in np.nonzero(stopped & (final.lane[b] == 0) & final.z[b])[0]:
            xi, li = final.x[b, i], final.length[b, i]
            for j in np.nonzero(stopped & (final.lane[b] == 1))[0]:
                xj, lj = final.x[b, j], final.length[b, j]
                if xi + d > xj - lj and xj + d > xi - li:  # the pull-over's own check
                    kinds["pulled over" if state.lane[b, j] == 0 else
                          "lane-1, instructed" if final.z[b, j] else "lane-1, queued"] += 1
    print(f"  {label.strip()} EMV blocked in {blocked.size} episodes; beside the waiting lane-0 "
          f"vehicles: {kinds}", flush=True)


def compare(saved: Path, folder: Path) -> None:
    """The ``--compare`` line (module docstring)."""
    from dqjl_marl.experiments.compare import load_evaluation

    m = np.load(saved)
    rows = load_evaluation(folder)["rows"]
    if sorted(rows) != list(range(len(m["return"]))):
        raise SystemExit(f"{folder}: {len(rows)} scenarios, {saved}: {len(m['return'])}; "
                         "compare a full-suite probe with an evaluation of the same suite")
    ref = {k: np.array([float(rows[i][k]) for i in sorted(rows)])
           for k in ("emv_passing_time", "return")}
    r, c, n = core.paired_reduction(ref["emv_passing_time"], m["emv_passing_time"])
    dr = core.mean_ci(m["return"] - ref["return"])
    print(f"{m['spec']} against {folder}: EMV {r:+.1f} ± {c:.1f}% (n = {n}), return "
          f"{dr.mean:+.1f} ± {dr.ci:.1f}")


def main(argv: list[str]) -> None:
    if argv[:1] == ["--compare"]:
        compare(Path(argv[1]), Path(argv[2]))
        return
    preset, which, *specs = argv
    show_where = "--where" in specs
    specs = [s for s in specs if s != "--where"]

    def option(flag: str) -> str | None:  # "--flag VALUE" anywhere among the specs
        nonlocal specs
        if flag not in specs:
            return None
        i = specs.index(flag)
        if i + 1 >= len(specs):
            raise SystemExit(f"{flag} needs a value")
        value, specs = specs[i + 1], specs[:i] + specs[i + 2:]
        return value

    save = option("--save")
    if save is not None:
        save = Path(save)
        save.mkdir(parents=True, exist_ok=True)
    base = option("--planner-base")
    if base is not None:
        import dqjl_marl.policies.planner as planner

        if not base.startswith("ss:"):
            raise SystemExit(f"--planner-base {base!r} is invalid; valid: an ss: variant")
        planner.safe_instructions = partial(ss_variant, **_ss_options(base[3:]))
    params = core.load_preset(preset)
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    bound = core.one_vehicle_passing_time(state, params)[0] if show_where else None
    if save is not None:
        np.savez(save / "siren.npz", spec="siren", **siren)
    for i, spec in enumerate(specs):
        pol = variant(spec) or resolve_policy(spec)
        final, m = report(f"{spec:55s}", pol, params, state, siren)
        if save is not None:
            np.savez(save / f"{i}.npz", spec=spec, **m)
        if show_where:
            where(spec, final, m, params, state, bound)


if __name__ == "__main__":
    main(sys.argv[1:])
