"""SUMO harness speed: median wall time per episode (libsumo, traci) and a whole study.

Targets (issue 5): at most 50 ms per episode with libsumo; the four-system ``paper_grid`` study
within 10 minutes on 2 cores.

Usage::

    .venv/bin/python benchmarks/sumo_speed.py                       # per-episode timings
    .venv/bin/python benchmarks/sumo_speed.py --study --workers 2   # + the whole paper_grid
    .venv/bin/python benchmarks/sumo_speed.py --episodes 5 --study --suite smoke_grid  # smoke

Prints one JSON object; record the numbers in docs/benchmarks.md from a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time


def per_episode(backend: str, systems: list[str], episodes: int, policy: str) -> dict:
    from dqjl_marl.suites import load_suite
    from dqjl_marl.sumo import harness
    from dqjl_marl.sumo.systems import make_system

    suite = load_suite("paper_grid")
    params = suite.params()
    # Spread the episodes over the grid (every cell has a different density and speed).
    step = max(1, len(suite) // episodes)
    idx = list(range(0, len(suite), step))[:episodes]
    cfg = harness.SumoConfig(backend=backend)
    sess = harness.Session(backend)
    out: dict[str, dict] = {}
    try:
        t0 = time.perf_counter()
        harness.run_episode(
            suite.build([idx[0]], params=params), params, make_system("none"), cfg, sess=sess
        )  # start (not timed below)
        start_s = time.perf_counter() - t0
        for name in systems:
            ctrl = make_system(name, policy)
            walls = []
            for i in idx:
                state = suite.build([i], params=params)
                t = time.perf_counter()
                harness.run_episode(state, params, ctrl, cfg, sess=sess)
                walls.append(time.perf_counter() - t)
            out[name] = {
                "median_ms": 1000 * statistics.median(walls),
                "max_ms": 1000 * max(walls),
                "episodes": len(walls),
            }
    finally:
        sess.close()
    return {"backend": backend, "first_start_s": start_s, "systems": out}


def study(suite: str, systems: list[str], policy: str, workers: int) -> dict:
    from dqjl_marl.experiments.sensitivity import StudySpec, run_study

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_study(
            StudySpec(suite=suite, systems=tuple(systems), policy=policy),
            tmp,
            workers=workers,
            progress=False,
            summarize_after=False,
        )
        wall = time.perf_counter() - t
    return {"suite": suite, "systems": systems, "workers": workers, "wall_s": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=30, help="episodes per system and backend")
    ap.add_argument("--systems", default="none,siren,rl_replay,rl_closed_loop,bluelight")
    ap.add_argument("--policy", default="all_now", help="policy of the RL systems")
    ap.add_argument("--no-traci", action="store_true", help="skip the traci timings")
    ap.add_argument("--study", action="store_true", help="also time a whole study")
    ap.add_argument("--suite", default="paper_grid", help="suite of the timed study")
    ap.add_argument("--study-systems", default="siren,rl_replay,rl_closed_loop,bluelight")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from dqjl_marl.sumo.network import sumo_version

    systems = [s for s in args.systems.split(",") if s]
    res: dict = {
        "sumo_version": sumo_version(),
        "machine": platform.processor() or platform.machine(),
        "per_episode": [],
    }
    res["per_episode"].append(per_episode("libsumo", systems, args.episodes, args.policy))
    if not args.no_traci:
        res["per_episode"].append(per_episode("traci", systems, args.episodes, args.policy))
    if args.study:
        res["study"] = study(args.suite, args.study_systems.split(","), args.policy, args.workers)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
