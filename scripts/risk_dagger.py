"""Research probe: label the states the *deployed* policy visits (DAgger for the risk head).

Session 11 found the risk head of ``distill_central`` limited by its labels: the teacher's
rollouts cover the states of the training behaviour (teacher decisions, epsilon, the DAgger
decay), and a head fit on three runs' pooled labels masked every seed better
(docs/results_learning.md, research log, "Session 11"). This probe collects more labels for one
run with its Q-network frozen, on the states that run's masked greedy policy reaches on fresh
training scenarios (never the held-out suites): at every step the live rows' ``--top`` best
valid actions by Q-value and the masked greedy action (the one it takes) are rolled out
``--verify`` times each with the teacher's ``collision_hits`` (the first action, then
``safe_sequential`` over the planner's horizon: the labels the recipe's ``risk_verify`` adds),
the counts join the run's own risk replay, and the run's head keeps training on the whole
replay (``--updates`` steps per env step, the recipe's optimizer and its saved state). The
mask moves as the head learns, so the visited states follow it. ``--labels teacher`` stores
the recipe's own labels instead: the planner teacher decides each state (its candidates'
rollout counts) and ``--verify`` rollouts are added for the greedy action with and without
the mask (the recipe's ``risk_verify``); the policy still acts, the teacher only labels.

    python scripts/risk_dagger.py RUN[:last] STEPS OUT [--tau 0.05] [--verify 32] [--top 2]
        [--labels greedy|teacher] [--updates 4] [--envs 32] [--seed S]

``OUT`` is a new run folder: the run's config (``risk_tau`` set to ``--tau``), its training
log and summary (not its final evaluation, which was of its own head) and ``best.pt``
with the refined head and the grown risk replay, so that ``policy_probe.py``, ``dqjl evaluate
-p OUT`` and ``dqjl sensitivity -p OUT`` read it as any run; ``refine.json`` records the probe's
arguments and counts. The Q-network is the run's, bit for bit. Each seed's labels are its own
(no pooling), so seeds stay independent.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from dqjl_marl import core
from dqjl_marl.core.observation import action_mask, learner_observation
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import dqfd
from dqjl_marl.train.central_dqn import greedy_actions
from dqjl_marl.train.risk_head import RiskLearner, RiskReplay
from dqjl_marl.train.risk_rounds import label_actions  # the package's, also risk_inputs'
from dqjl_marl.train.teachers import PlannerTeacher
from dqjl_marl.train.updaters import masked_values


def advance(s, actions: np.ndarray, params, scen_rng) -> tuple:
    """One step of the batch with ``actions``; finished rows restart on fresh scenarios from
    ``scen_rng``. Returns the new state, the episodes that ended and how many collided."""
    s2, res = core.step(s, core.central_instructions(s, actions), params)
    done = int(s2.done.sum())
    if done:
        fresh = core.sample(params, core.keys_from_generator(scen_rng, s.batch_size))
        return core.where(s2.done, fresh, s2), done, int(res.collision.sum())
    return s2, 0, 0


def main(a: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    run_dir, _, ck = a.run.partition(":")
    ck = ck or "best"
    src = Path(run_dir) / "checkpoints" / f"{ck}.pt"
    out = Path(a.out)
    if out.exists():
        raise SystemExit(f"OUT {out} exists; pick a new folder (nothing was written)")
    data = ckpt.load(src, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    model, cfg, params = dqfd.load_model(Path(run_dir), ck)
    model.tau = float(a.tau)
    seed = cfg.seed if a.seed is None else a.seed
    observe, n_features = learner_observation(cfg.observation)
    rows0 = int(data["risk"]["replay"]["filled"])  # room for every new row: none overwritten
    replay = RiskReplay(rows0 + a.steps * a.envs, (params.K, n_features), params.n_actions,
                        seed + 2)
    replay.load_state_dict(data["risk"]["replay"])
    learner = RiskLearner(model.risk, cfg.lr, cfg.grad_clip, torch.device("cpu"))
    learner.load_state_dict(data["risk"]["learner"])
    teacher = PlannerTeacher(np.random.default_rng([seed, 9102]), cfg.teacher, record=True)
    scen_rng = np.random.default_rng([seed, 9101])  # fresh training scenarios, not a suite

    B = a.envs
    s = core.sample(params, core.keys_from_generator(scen_rng, B))
    episodes = collisions = added = 0
    t0 = time.perf_counter()
    for step in range(a.steps):
        obs, mask = observe(s), action_mask(s)
        model.eval()
        with torch.no_grad():
            q = model.q(torch.from_numpy(obs))
        taken = greedy_actions(model, obs, mask)
        if a.labels == "teacher":  # the recipe's labels: the teacher's decision + risk_verify
            teacher(s, params)
            raw = masked_values(q, torch.from_numpy(mask)).argmax(-1).numpy()
            teacher.verify(s, params, np.stack([taken, raw]), a.verify)
        else:
            acts = label_actions(q, mask, taken, a.top)
            teacher.counts = (np.zeros((B, params.n_actions)), np.zeros((B, params.n_actions)))
            teacher.verify(s, params, acts, a.verify)
        replay.add(obs, *teacher.counts)
        added += int((teacher.counts[0].sum(axis=1) > 0).sum())
        model.risk.train()
        for _ in range(a.updates):
            learner.update(replay.sample(cfg.batch_size))
        s, done, hit = advance(s, taken, params, scen_rng)
        episodes, collisions = episodes + done, collisions + hit
        if (step + 1) % 250 == 0 or step + 1 == a.steps:
            print(f"step {step + 1}: {added} new label rows ({len(replay)} in replay), "
                  f"{episodes} episodes, {collisions} collided, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    model.eval()

    # the new run folder: the run's files but its checkpoints, probe outputs and final
    # evaluation (that was of the run's own head)
    shutil.copytree(run_dir, out, ignore=shutil.ignore_patterns("*.pt", "eval.json"))
    conf = yaml.safe_load((out / "config.yaml").read_text())
    conf["risk_tau"] = float(a.tau)
    (out / "config.yaml").write_text(yaml.safe_dump(conf, sort_keys=False))
    data["model"] = model.state_dict()
    data["risk"] = {"learner": learner.state_dict(), "replay": replay.state_dict()}
    data.pop("format", None)
    ckpt.save(out / "checkpoints" / "best.pt", data, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    (out / "refine.json").write_text(json.dumps(
        {**vars(a), "source_rows": rows0, "new_rows": added, "episodes": episodes,
         "collided": collisions, "wall_s": round(time.perf_counter() - t0, 1)}, indent=1))
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run")
    p.add_argument("steps", type=int)
    p.add_argument("out")
    p.add_argument("--tau", type=float, default=0.05)
    p.add_argument("--verify", type=int, default=32)
    p.add_argument("--top", type=int, default=2)
    p.add_argument("--labels", choices=("greedy", "teacher"), default="greedy")
    p.add_argument("--updates", type=int, default=4)
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--seed", type=int, default=None)
    main(p.parse_args())
