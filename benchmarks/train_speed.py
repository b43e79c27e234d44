"""Training speed of the centralized DQN family (issue 3 acceptance; results go to
docs/benchmarks.md, recorded by the lead on a quiet machine).

Measures, on this machine:

1. wall time of the paper recipe for ``--episodes`` episodes (default 2000) per variant, against
   the paper's 150 s per 2000 episodes (1.4 GHz 4-core CPU);
2. wall time for the fast recipe to reach the paper recipe's final evaluation score (mean return
   of the greedy policy on the first ``--eval-episodes`` held-out scenarios), measured in one
   run: the fast run is trained in chunks of ``--fast-chunk`` episodes and evaluated after each
   (evaluation time excluded); the ratio paper wall / fast wall is reported;
3. decision latency of the trained policy for one state (target < 1 ms);
4. peak memory (``resource.getrusage``);
5. ``--learners``: for every learner (the centralized recipes and the decentralized ones), a
   short run of ``--learner-episodes`` episodes on one thread: collection frames per second
   (env steps / time spent collecting: policy, env step, storage, resets) and gradient updates
   per second (updates / time spent updating), from the run's ``summary.json``.
   ``python benchmarks/train_speed.py --learners paper_ddqn,fast_ddqn,marl_iql,marl_vdn,
   marl_qmix,marl_mappo,marl_ippo --learner-episodes 200`` (skips 1-4).

6. ``--race``: wall time to reach ``none``'s, ``siren``'s and ``safe_sequential``'s held-out
   return (the greedy policy on the first ``--eval-episodes`` scenarios of ``heldout``, on the
   recipe's model), for each recipe given, measured in one run: each recipe is trained in
   chunks of ``--race-chunk`` episodes (``--resume`` between them) and evaluated after each
   chunk (evaluation time excluded) up to ``--race-max`` episodes. ``python
   benchmarks/train_speed.py --race best_central,paper_ddqn --scenario paper`` (skips 1-5).

Smoke run: ``python benchmarks/train_speed.py --episodes 30 --variants ddqn --fast-chunk 20
--fast-max-episodes 40 --eval-episodes 20``. Full: ``python benchmarks/train_speed.py``.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _train(recipe: str, variant: str, out: Path, overrides: dict) -> dict:
    from dqjl_marl.train.central_dqn import train
    from dqjl_marl.train.config import load_config

    cfg = load_config(f"{recipe}_{variant}", {"progress": False, "eval_episodes": 0,
                                              "out_dir": str(out), **overrides})
    run = out / f"{recipe}_{variant}"
    summary = train(cfg, run)["summary"]
    return {"run": str(run), **summary}


def learner_speed(recipes: list[str], episodes: int, seed: int, work: Path) -> dict:
    """Collection frames/s and updates/s of each recipe over a short run (one thread)."""
    from dqjl_marl.config import to_dict
    from dqjl_marl.train.config import load_config, trainer_module

    out = {}
    for recipe in recipes:
        cfg = load_config(recipe, {"progress": False, "eval_episodes": 0, "seed": seed,
                                       "episodes": episodes, "threads": 1,
                                       "out_dir": str(work)})
        trainer = trainer_module(to_dict(cfg))  # every registered algorithm, dqfd included
        s = trainer.train(cfg, work / recipe)["summary"]
        out[recipe] = {
            "episodes": s["episodes"], "env_steps": s["env_steps"], "updates": s["updates"],
            "wall_s": s["wall_s"],
            "collect_frames_per_s": s["env_steps"] / max(s["collect_s"], 1e-9),
            "updates_per_s": s["updates"] / max(s["update_s"], 1e-9) if s["updates"] else 0.0,
            "wall_s_per_100_episodes": 100 * s["wall_s"] / max(s["episodes"], 1),
        }
        r = out[recipe]
        print(f"{recipe}: {r['collect_frames_per_s']:.0f} frames/s collecting, "
              f"{r['updates_per_s']:.0f} updates/s, {r['wall_s_per_100_episodes']:.1f} s "
              f"per 100 episodes ({s['env_steps']} env steps, {s['updates']} updates)",
              flush=True)
    return out


def _score(run: str, n: int) -> float:
    from dqjl_marl.train.evaluate import evaluate_policies
    from dqjl_marl.train.policy import QPolicy, load_model

    model, _cfg, params = load_model(run, "last")
    res = evaluate_policies(params, [QPolicy(model, "q")], "heldout", n)
    return float(res["policies"]["q"]["return"]["mean"])


LEVELS = ("none", "siren", "safe_sequential")


def race(recipes: list[str], scenario: str, chunk: int, max_episodes: int, n_eval: int,
         seed: int, work: Path, extra: dict | None = None) -> dict:
    """Wall time of each recipe to reach the held-out return of each policy of ``LEVELS``."""
    from dqjl_marl import core
    from dqjl_marl.config import to_dict
    from dqjl_marl.policies import make_policy
    from dqjl_marl.train.config import load_config, trainer_module
    from dqjl_marl.train.evaluate import evaluate_policies
    from dqjl_marl.train.policy import load_policy

    params = core.load_preset(scenario)
    base = evaluate_policies(params, [make_policy(p) for p in LEVELS], "heldout", n_eval)
    levels = {p: float(base["policies"][p]["return"]["mean"]) for p in LEVELS}
    out: dict = {"scenario": scenario, "eval_episodes": n_eval, "levels": levels, "recipes": {}}
    print(f"levels on {n_eval} held-out scenarios ({scenario}): {levels}", flush=True)
    for recipe in recipes:
        ov = {"progress": False, "eval_episodes": 0, "seed": seed, "scenario": scenario,
              "episodes": chunk, "out_dir": str(work), **(extra or {})}
        cfg = load_config(recipe, ov)
        trainer = trainer_module(to_dict(cfg))
        run = work / f"race_{recipe}"
        trainer.train(cfg, run)
        curve, reached, episodes = [], {}, chunk
        while True:
            pol = load_policy(run, "last")
            ev = evaluate_policies(params, [pol], "heldout", n_eval)["policies"][pol.name]
            wall = json.loads((run / "summary.json").read_text())["wall_s"]
            ret, coll = float(ev["return"]["mean"]), float(ev["collided"]["mean"])
            curve.append({"episodes": episodes, "wall_s": wall, "return": ret, "collided": coll})
            for lv, target in levels.items():
                if lv not in reached and ret >= target:
                    reached[lv] = wall
            print(f"{recipe}: {episodes} episodes, {wall:.1f} s, held-out return {ret:.1f}, "
                  f"collisions {100 * coll:.1f}%", flush=True)
            if len(reached) == len(levels) or episodes >= max_episodes:
                break
            episodes += chunk
            trainer.resume(run, {"episodes": episodes, "eval_episodes": 0})
        out["recipes"][recipe] = {"wall_s_to_reach": {lv: reached.get(lv) for lv in levels},
                                  "curve": curve}
    return out


def _done(res: dict, work: Path, args: argparse.Namespace) -> dict:
    """Remove the work folder (unless ``--keep``), print ``res`` and write it to ``--out``."""
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=2))
    if args.out is not None:
        args.out.write_text(json.dumps(res, indent=2))
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2000, help="paper-recipe episodes per run")
    ap.add_argument("--variants", default="dqn,ddqn,dueling,d3qn")
    ap.add_argument("--reference", default="ddqn", help="variant of the time-to-score race")
    ap.add_argument("--fast-chunk", type=int, default=100, help="episodes between evaluations")
    ap.add_argument("--fast-max-episodes", type=int, default=3000)
    ap.add_argument("--eval-episodes", type=int, default=200, help="held-out scenarios scored")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of the paper-recipe runs (the recipes say 1)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--keep", action="store_true", help="keep the temporary run folders")
    ap.add_argument("--learners", default=None,
                    help="comma-separated recipes: measure frames/s and updates/s only")
    ap.add_argument("--learner-episodes", type=int, default=200)
    ap.add_argument("--race", default=None,
                    help="comma-separated recipes: wall time to reach none/siren/"
                         "safe_sequential held-out return (skips everything else)")
    ap.add_argument("--scenario", default="paper", help="model of the --race runs")
    ap.add_argument("--race-chunk", type=int, default=250, help="episodes between evaluations")
    ap.add_argument("--race-max", type=int, default=3000, help="episodes at most per recipe")
    ap.add_argument("--race-set", action="append", default=[], metavar="KEY=VALUE",
                    help="recipe override for every --race run (repeatable; smoke runs)")
    args = ap.parse_args(argv)
    if args.race:
        from dqjl_marl.config import parse_overrides

        work = Path(tempfile.mkdtemp(prefix="dqjl-race-"))
        res = {"race": race(args.race.split(","), args.scenario, args.race_chunk,
                            args.race_max, args.eval_episodes, args.seed, work,
                            parse_overrides(args.race_set))}
        return _done(res, work, args)
    if args.learners:
        work = Path(tempfile.mkdtemp(prefix="dqjl-learner-speed-"))
        res = {"learners": learner_speed(args.learners.split(","), args.learner_episodes,
                                         args.seed, work)}
        res["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return _done(res, work, args)

    from dqjl_marl import core
    from dqjl_marl.train.central_dqn import resume

    work = Path(tempfile.mkdtemp(prefix="dqjl-train-speed-"))
    res: dict = {"episodes": args.episodes, "paper_reference_s_per_2000": 150.0,
                 "threads": args.threads, "paper": {}}
    # 1. paper recipe per variant
    for v in args.variants.split(","):
        s = _train("paper", v, work, {"episodes": args.episodes, "seed": args.seed,
                                      "threads": args.threads})
        res["paper"][v] = {
            "wall_s": s["wall_s"], "env_steps": s["env_steps"], "updates": s["updates"],
            "wall_s_per_2000_episodes": s["wall_s"] * 2000 / max(s["episodes"], 1),
            "ms_per_env_step": 1e3 * s["wall_s"] / max(s["env_steps"], 1), "run": s["run"],
        }
        print(f"paper {v}: {s['wall_s']:.1f} s for {s['episodes']} episodes "
              f"({res['paper'][v]['ms_per_env_step']:.2f} ms/step)", flush=True)

    # 2. fast recipe: time to reach the paper recipe's final score
    ref = args.reference
    if ref not in res["paper"]:
        res["paper"][ref] = {"run": _train("paper", ref, work, {"episodes": args.episodes,
                                                                "seed": args.seed})["run"]}
    target = _score(res["paper"][ref]["run"], args.eval_episodes)
    fast_run = _train("fast", ref, work, {"episodes": args.fast_chunk, "seed": args.seed})["run"]
    reached, score, wall, episodes = False, -np.inf, 0.0, args.fast_chunk
    while True:
        score = _score(fast_run, args.eval_episodes)
        wall = json.loads((Path(fast_run) / "summary.json").read_text())["wall_s"]
        print(f"fast {ref}: {episodes} episodes, {wall:.1f} s, score {score:.1f} "
              f"(target {target:.1f})", flush=True)
        if score >= target:
            reached = True
            break
        if episodes >= args.fast_max_episodes:
            break
        episodes += args.fast_chunk
        resume(Path(fast_run), {"episodes": episodes, "eval_episodes": 0})
    paper_wall = res["paper"][ref].get("wall_s")
    res["fast"] = {
        "variant": ref, "target_score": target, "score": score, "reached": reached,
        "episodes": episodes, "wall_s": wall,
        "speedup_vs_paper": (paper_wall / wall) if (reached and paper_wall) else None,
    }

    # 3. decision latency for one state
    from dqjl_marl.train.policy import load_policy

    pol = load_policy(res["paper"][ref]["run"], "last")
    params = core.make_params("paper")
    state = core.sample(params, core.keys_from_seeds([0]), n=12, v_b=5.0)
    for _ in range(50):
        pol(state, params)
    lat = []
    for _ in range(1000):
        t = time.perf_counter()
        pol(state, params)
        lat.append(time.perf_counter() - t)
    lat_ms = np.asarray(lat) * 1e3
    res["decision_latency_ms"] = {"median": float(np.median(lat_ms)),
                                  "p99": float(np.percentile(lat_ms, 99)), "target": 1.0}

    # 4. peak memory
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res["peak_rss_mib"] = self_kb / 1024
    if args.keep:
        res["work_dir"] = str(work)
    return _done(res, work, args)


if __name__ == "__main__":
    main(sys.argv[1:])
