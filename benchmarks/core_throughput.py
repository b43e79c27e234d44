"""Env-steps per second of the batched core and of the single Gymnasium / PettingZoo envs.

Pinned to one thread (the targets of issue 2 are per core). Each figure runs for ``--seconds``
after a short warm-up, under random valid actions:

- ``core_B<B>``: ``core.step`` + ``observation.central`` + ``observation.action_mask`` on a batch
  of ``B`` episodes, uniformly random valid centralized actions, finished rows replaced every
  step by freshly sampled episodes (``core.replace_rows``; their first observations are computed on
  the new rows only); counts ``B`` env-steps per batch step.
- ``gym_raw`` / ``gym_make``: ``CentralEnv`` directly and through ``gymnasium.make`` (env
  checker and order enforcing wrappers), uniformly random valid actions, reset at episode end;
  ``gym_raw_no_emv_completion``: the same with ``complete_emv=False`` (``info["metrics"]``
  without simulating the EMV's remaining drive, which dominates after collisions).
- ``pettingzoo_parallel``: ``dqjl_v0.parallel_env()`` (local observations, team reward), every
  live agent picks uniformly among its valid actions, reset when ``agents`` is empty.

Resets and the Gym env's ``info["metrics"]`` are part of the loop; the PettingZoo env computes
its ``episode_metrics`` only when read, so they cost nothing there. Usage::

    python benchmarks/core_throughput.py --seconds 3
    python benchmarks/core_throughput.py --seconds 0.2 --batch 1 64   # smoke run

The last line of the output is one JSON object with every figure, the versions and the machine.
"""

from __future__ import annotations

import os

for _var in (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from dqjl_marl import core  # noqa: E402


def timed(step: Callable[[], int], seconds: float, warmup: float) -> float:
    """Calls ``step`` (which returns the env-steps it did) for ``seconds``; env-steps/s."""
    end = time.perf_counter() + warmup
    while time.perf_counter() < end:
        step()
    n = 0
    t0 = time.perf_counter()
    end = t0 + seconds
    while True:
        n += step()
        t = time.perf_counter()
        if t >= end:
            return n / (t - t0)


def bench_core(params: core.Params, B: int, seconds: float, warmup: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    K = params.K
    state = core.sample(params, core.keys_from_generator(rng, B))
    box = [state]

    def step() -> int:
        state = box[0]
        mask = core.observation.action_mask(state)
        u = rng.random((B, K + 1))
        u[~mask] = -1.0
        actions = u.argmax(axis=1)
        state, res = core.step(state, core.central_instructions(state, actions), params)
        obs = core.observation.central(state)  # next (for finished rows: final) observations
        done = res.terminated | res.truncated
        m = int(np.count_nonzero(done))
        if m:
            fresh = core.sample(params, core.keys_from_generator(rng, m))
            obs[done] = core.observation.central(fresh)  # first observations of the new episodes
            state = core.replace_rows(state, np.flatnonzero(done), fresh)
        box[0] = state
        return B

    return timed(step, seconds, warmup)


def bench_gym(env, seconds: float, warmup: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    box = [info["action_mask"]]

    def step() -> int:
        valid = np.flatnonzero(box[0])
        _, _, term, trunc, info = env.step(int(valid[rng.integers(valid.size)]))
        if term or trunc:
            _, info = env.reset()
        box[0] = info["action_mask"]
        return 1

    return timed(step, seconds, warmup)


def bench_parallel(env, seconds: float, warmup: float, seed: int) -> float:
    rng = np.random.default_rng(seed)
    _, infos = env.reset(seed=seed)
    box = [infos]

    def step() -> int:
        infos = box[0]
        agents = env.agents
        u = rng.random(len(agents)) < 0.5
        actions = {
            a: int(yes and infos[a]["action_mask"][1]) for a, yes in zip(agents, u, strict=True)
        }
        _, _, _, _, infos = env.step(actions)
        if not env.agents:
            _, infos = env.reset()
        box[0] = infos
        return 1

    return timed(step, seconds, warmup)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("gymnasium", "pettingzoo", "dqjl_marl"):
        try:
            out[name] = __import__(name).__version__
        except Exception:
            out[name] = "unavailable"
    return out


def machine() -> dict[str, object]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "threads": 1,
    }


def main(argv: list[str] | None = None) -> dict[str, object]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="measured seconds per figure")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up seconds (default 10%%)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-envs", action="store_true", help="only the batched core")
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error(f"--seconds must be > 0, got {args.seconds}")
    if any(b < 1 for b in args.batch):
        ap.error(f"--batch sizes must be >= 1, got {args.batch}")
    warmup = 0.1 * args.seconds if args.warmup is None else args.warmup
    params = core.make_params(args.preset)

    figures: dict[str, float] = {}
    for B in args.batch:
        figures[f"core_B{B}"] = bench_core(params, B, args.seconds, warmup, args.seed)
        print(f"core B={B:5d}: {figures[f'core_B{B}']:14,.0f} env-steps/s", flush=True)
    if not args.skip_envs:
        import gymnasium as gym

        import dqjl_marl.envs  # noqa: F401  (registers dqjl/Central-v0)
        from dqjl_marl.envs import dqjl_v0
        from dqjl_marl.envs.central import CentralEnv

        runs = {
            "gym_raw": lambda: bench_gym(CentralEnv(args.preset), args.seconds, warmup, args.seed),
            "gym_raw_no_emv_completion": lambda: bench_gym(
                CentralEnv(args.preset, complete_emv=False), args.seconds, warmup, args.seed
            ),
            "gym_make": lambda: bench_gym(
                gym.make("dqjl/Central-v0", preset=args.preset), args.seconds, warmup, args.seed
            ),
            "pettingzoo_parallel": lambda: bench_parallel(
                dqjl_v0.parallel_env(preset=args.preset), args.seconds, warmup, args.seed
            ),
        }
        for name, run in runs.items():
            figures[name] = run()
            print(f"{name:>20}: {figures[name]:12,.0f} env-steps/s", flush=True)
    result = {
        "benchmark": "core_throughput",
        "unit": "env-steps/s",
        "preset": args.preset,
        "seconds": args.seconds,
        "figures": {k: round(v, 1) for k, v in figures.items()},
        "versions": versions(),
        "machine": machine(),
        "argv": sys.argv[1:] if argv is None else argv,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
