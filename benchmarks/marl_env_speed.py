"""Speed of the batched multi-agent and vector envs against their reference paths (issue 12),
measured in one run so that ratios are comparable on a shared machine.

1. ``env``: :class:`dqjl_marl.envs.DQJLMultiAgentEnv` with random masked actions
   (``step_and_maybe_reset``) at ``B = 1, 64, 1024`` against TorchRL's ``PettingZooWrapper``
   over ``dqjl_v0`` (env-steps/s: rows x steps per second).
2. ``learners``: each decentralized learner's collection frames/s and updates/s on the batched
   path (``--num-envs`` rows) and on the ``pettingzoo`` path, from short runs' summary.json.
3. ``vector``: ``gymnasium.make_vec("dqjl/Central-v0", num_envs=N,
   vectorization_mode="vector_entry_point")`` against the core itself (step, central
   observation, action mask and partial resets) at ``N = 1024``, random valid actions.

Targets (issue 12): ``B = 1024`` >= 200,000 env-steps/s; every learner >= 50x its wrapper
path's frames/s; vector env >= half the core's env-steps/s. One torch thread throughout.

``python benchmarks/marl_env_speed.py [--out results.json]``; smoke: ``--quick``.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

LEARNERS = ("iql", "vdn", "qmix", "mappo", "ippo")


def _rate(fn, rows: int, seconds: float) -> float:
    """Rows x calls per second of ``fn`` over about ``seconds`` (after two warm-up calls)."""
    fn()
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return rows * n / dt


def multi_agent_env(batch_sizes: list[int], seconds: float) -> dict:
    from torchrl.envs import PettingZooWrapper

    from dqjl_marl.envs import DQJLMultiAgentEnv, dqjl_v0

    out = {}
    gen = torch.Generator().manual_seed(0)

    def runner(env, shape):
        state = {"td": env.reset()}

        def one():
            td = state["td"]
            can = td["vehicle", "action_mask"][..., 1]
            td["vehicle", "action"] = ((torch.rand(shape, generator=gen) < 0.05) & can).long()
            _, state["td"] = env.step_and_maybe_reset(td)

        return one

    for B in batch_sizes:
        env = DQJLMultiAgentEnv(batch_size=B, seed=0)
        out[f"batched_B{B}"] = _rate(runner(env, (B, 20)), B, seconds)
        print(f"DQJLMultiAgentEnv B={B}: {out[f'batched_B{B}']:,.0f} env-steps/s", flush=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "PettingZoo in TorchRL is tested")
        wrapped = PettingZooWrapper(dqjl_v0.parallel_env(complete_emv=False),
                                    categorical_actions=True, use_mask=True,
                                    done_on_any=False, return_state=True)
    wrapped.set_seed(0)
    out["pettingzoo_wrapper"] = _rate(runner(wrapped, (20,)), 1, seconds)
    print(f"PettingZooWrapper: {out['pettingzoo_wrapper']:,.0f} env-steps/s", flush=True)
    for B in batch_sizes:
        out[f"ratio_B{B}_vs_wrapper"] = out[f"batched_B{B}"] / out["pettingzoo_wrapper"]
    return out


def learners(num_envs: int, episodes_batched: int, episodes_pz: int, work: Path) -> dict:
    from dqjl_marl.train import marl
    from dqjl_marl.train.config import load_config

    out = {}
    for learner in LEARNERS:
        res = {}
        for backend, n, eps in (("batched", num_envs, episodes_batched),
                                ("pettingzoo", 1, episodes_pz)):
            cfg = load_config(f"marl_{learner}", {
                "progress": False, "eval_episodes": 0, "threads": 1, "seed": 0,
                "episodes": eps, "env_backend": backend, "num_envs": n,
                "out_dir": str(work),
                # the wrapper path's short runs must reach their first update too
                "learning_starts": 500 if backend == "batched" else 64,
            })
            s = marl.train(cfg, work / f"{learner}_{backend}")["summary"]
            res[backend] = {
                "num_envs": n, "episodes": s["episodes"], "env_steps": s["env_steps"],
                "updates": s["updates"],
                "collect_frames_per_s": s["env_steps"] / max(s["collect_s"], 1e-9),
                "updates_per_s": s["updates"] / max(s["update_s"], 1e-9) if s["updates"] else 0.0,
            }
        res["frames_ratio"] = (res["batched"]["collect_frames_per_s"]
                               / res["pettingzoo"]["collect_frames_per_s"])
        out[learner] = res
        b, p = res["batched"], res["pettingzoo"]
        print(f"{learner}: batched {b['collect_frames_per_s']:,.0f} frames/s, "
              f"{b['updates_per_s']:,.0f} updates/s | pettingzoo "
              f"{p['collect_frames_per_s']:,.0f} frames/s, {p['updates_per_s']:,.0f} updates/s"
              f" | {res['frames_ratio']:.0f}x", flush=True)
    return out


def vector_vs_core(n: int, seconds: float) -> dict:
    import gymnasium as gym

    import dqjl_marl.envs
    from dqjl_marl import core

    rng = np.random.default_rng(0)

    def masked(mask):
        return (rng.random(mask.shape) * mask).argmax(1)

    venv = gym.make_vec(dqjl_marl.envs.CENTRAL_ID, num_envs=n,
                        vectorization_mode="vector_entry_point", complete_emv=False)
    box = {"info": venv.reset(seed=0)[1]}

    def vstep():
        box["info"] = venv.step(masked(box["info"]["action_mask"]))[4]

    p = core.make_params("paper")
    krng = np.random.default_rng(1)
    cs = {"s": core.sample(p, core.keys_from_generator(krng, n))}
    cs["mask"] = core.observation.action_mask(cs["s"])

    def cstep():  # what the vector env does, without the Gymnasium layer
        s, _ = core.step(cs["s"], core.central_instructions(cs["s"], masked(cs["mask"])), p)
        if s.done.any():
            rows = np.flatnonzero(s.done)
            s = core.replace_rows(s, rows, core.sample(p, core.keys_from_generator(krng,
                                                                                   len(rows))))
        core.observation.central(s)
        cs["s"], cs["mask"] = s, core.observation.action_mask(s)

    out = {}
    for _ in range(2):  # alternate, keep the best of each (the machine is shared)
        out["vector"] = max(out.get("vector", 0.0), _rate(vstep, n, seconds))
        out["core"] = max(out.get("core", 0.0), _rate(cstep, n, seconds))
    out["ratio"] = out["vector"] / out["core"]
    print(f"vector env N={n}: {out['vector']:,.0f} env-steps/s, core {out['core']:,.0f} "
          f"({out['ratio']:.2f}x)", flush=True)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per env case")
    ap.add_argument("--num-envs", type=int, default=256, help="rows of the batched learners")
    ap.add_argument("--episodes-batched", type=int, default=600)
    ap.add_argument("--episodes-pz", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="smoke run (tiny sizes)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import gymnasium
    import torchrl

    sizes = [1, 64, 1024]
    if args.quick:
        args.seconds, args.num_envs = 0.2, 16
        args.episodes_batched, args.episodes_pz, sizes = 20, 1, [1, 8]
    res: dict = {
        "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(), "numpy": np.__version__,
        "torch": torch.__version__, "torchrl": torchrl.__version__,
        "gymnasium": gymnasium.__version__, "torch_threads": 1,
    }
    res["env"] = multi_agent_env(sizes, args.seconds)
    work = Path(tempfile.mkdtemp(prefix="dqjl-marl-speed-"))
    try:
        res["learners"] = learners(args.num_envs, args.episodes_batched, args.episodes_pz, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    res["vector"] = vector_vs_core(64 if args.quick else 1024, args.seconds)
    print(json.dumps(res, indent=2))
    if args.out is not None:
        args.out.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
