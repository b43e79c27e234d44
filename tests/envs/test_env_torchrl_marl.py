"""The batched multi-agent TorchRL env DQJLMultiAgentEnv: specs, partial resets, seeding and the
same trajectories as the PettingZoo env from the same episode keys and actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _envs_util import SCENARIO
from gymnasium.utils import seeding
from torchrl.envs.utils import check_env_specs

from dqjl_marl import core
from dqjl_marl.envs import DQJLMultiAgentEnv, dqjl_v0

K = 20


@pytest.mark.parametrize(
    "kw",
    [
        {"batch_size": 1},
        {"batch_size": 4, "observation": "global"},
        {"batch_size": 3, "rho": 0.5, "reward": "individual", "max_cycles": 30,
         "max_yields_per_step": 1},
    ],
)
def test_check_env_specs(kw):
    env = DQJLMultiAgentEnv(**kw)
    check_env_specs(env, seed=0)
    td = env.reset()
    B = kw["batch_size"]
    D = 20 if kw.get("observation", "local") == "local" else 7 * K
    assert td["vehicle", "observation"].shape == (B, K, D)
    assert td["vehicle", "action_mask"].shape == (B, K, 2)
    assert td["vehicle", "mask"].shape == (B, K) and td["state"].shape == (B, K, 6)
    assert env.full_action_spec["vehicle", "action"].shape == (B, K)
    assert env.reward_keys == [("vehicle", "reward")]


def _pz_key(seed: int) -> np.ndarray:
    """The episode key ``dqjl_v0`` draws at ``reset(seed=seed)``."""
    return core.keys_from_generator(seeding.np_random(seed)[0], 1)


@pytest.mark.parametrize(
    ("kw", "options"),
    [
        ({}, None),
        ({"reward": "individual", "max_yields_per_step": 2}, {"n": 14, "v_b": 4.0}),
        ({"rho": 0.5, "max_cycles": 60}, None),
        ({"observation": "global"}, {"scenario": SCENARIO}),
    ],
)
def test_same_trajectories_as_the_pettingzoo_env(kw, options):
    rho_kw = {"rho": kw["rho"]} if "rho" in kw else {}
    pz_kw = {k: v for k, v in kw.items() if k != "rho"}
    seeds = []
    for s in range(40):  # episodes with at least one agent (rho < 1 can have none)
        pz = dqjl_v0.parallel_env(complete_emv=False, **pz_kw, **rho_kw)
        pz.reset(seed=s, options=options)
        if pz.agents:
            seeds.append(s)
        if len(seeds) == 5:
            break
    B = len(seeds)
    envs = [dqjl_v0.parallel_env(complete_emv=False, **pz_kw, **rho_kw) for _ in range(B)]
    for e, s in zip(envs, seeds, strict=True):
        e.reset(seed=s, options=options)
    benv = DQJLMultiAgentEnv(batch_size=B, **kw)
    keys = np.concatenate([_pz_key(s) for s in seeds])
    td = benv.reset(keys=keys, options=options)
    rng = np.random.default_rng(0)
    alive = np.ones(B, dtype=bool)
    for _t in range(400):
        for i, e in enumerate(envs):
            if not alive[i]:
                continue
            live = [int(a.split("_")[1]) for a in e.agents]
            mask = td["vehicle", "mask"][i].numpy()
            assert np.flatnonzero(mask).tolist() == live
            np.testing.assert_array_equal(td["state"][i].numpy(), e.state())
        actions = torch.from_numpy((rng.random((B, K)) < 0.08).astype(np.int64))
        td["vehicle", "action"] = actions
        td = benv.step(td)
        nxt = td["next"]
        for i, e in enumerate(envs):
            if not alive[i]:
                continue
            acts = {a: int(actions[i, int(a.split("_")[1])]) for a in e.agents}
            obs, rew, term, trunc, _ = e.step(acts)
            for a in obs:
                j = int(a.split("_")[1])
                np.testing.assert_array_equal(nxt["vehicle", "observation"][i, j].numpy(), obs[a])
                assert float(nxt["vehicle", "reward"][i, j]) == pytest.approx(rew[a], abs=0)
                assert bool(nxt["vehicle", "terminated"][i, j]) == term[a]
                assert bool(nxt["vehicle", "truncated"][i, j]) == trunc[a]
            assert bool(nxt["done"][i]) == (not e.agents)
            if not e.agents:
                alive[i] = False
                np.testing.assert_array_equal(nxt["state"][i].numpy(), e.state())
                m = e.episode_metrics
                assert float(benv.state.ep_return[i]) == m["return"]
                assert int(benv.state.t[i]) == m["length"]
        if not alive.any():
            break
        td = nxt
    assert not alive.any()


def test_partial_resets_restart_only_the_finished_rows():
    env = DQJLMultiAgentEnv(batch_size=6, seed=1, max_cycles=25)
    roll = env.rollout(80, break_when_any_done=False)  # random masked actions, auto resets
    done = roll["next", "done"].squeeze(-1)
    assert done.any(dim=1).all()  # every row finished at least once
    nxt_state, state = roll["next", "state"][:, :-1], roll["state"][:, 1:]
    same = (nxt_state == state).flatten(2).all(-1)  # (B, T-1): the row carried on unchanged
    assert torch.equal(same, ~done[:, :-1])  # only the finished rows were reset
    for i in range(6):
        for e in torch.nonzero(done[i, :-1]).squeeze(-1).tolist():
            assert roll["vehicle", "mask"][i, e + 1].any()  # a fresh episode with its agents
    # actions sampled by the env's action spec respect the yield masks
    yielded = roll["vehicle", "action"] == 1
    assert not (yielded & roll["vehicle", "mask"] & ~roll["vehicle", "action_mask"][..., 1]).any()


def test_set_seed_and_options_reproduce_the_episodes():
    a = DQJLMultiAgentEnv(batch_size=3, options={"n": 8, "v_b": 5.0})
    b = DQJLMultiAgentEnv(batch_size=3, options={"n": 8, "v_b": 5.0})
    a.set_seed(7)
    b.set_seed(7)
    ta, tb = a.reset(), b.reset()
    assert torch.equal(ta["state"], tb["state"])
    assert (a.state.n_vehicles == 8).all() and np.allclose(a.state.v_b, 5.0)
    c = DQJLMultiAgentEnv(batch_size=3)
    c.set_seed(8)
    assert not torch.equal(c.reset()["state"], ta["state"])
    with pytest.raises(ValueError, match="n = 0"):  # bad options fail at construction
        DQJLMultiAgentEnv(batch_size=2, options={"n": 0})


def test_rho_only_connected_vehicles_are_agents():
    env = DQJLMultiAgentEnv(batch_size=64, rho=0.5, seed=0)
    td = env.reset()
    s = env.state
    np.testing.assert_array_equal(td["vehicle", "mask"].numpy(), s.real & s.connected)
    assert (s.real & ~s.connected).any() and td["vehicle", "mask"].any(dim=1).all()


def test_partial_reset_merge_is_torchrls():
    """The env merges a partial reset row by row (``_reset_proc_data``); the tensordicts are
    those of ``EnvBase``'s ``torch.where`` merge, entry by entry and bit for bit, through
    ``step_and_maybe_reset`` and through ``reset`` of a ``step_mdp`` tensordict with
    entries of its own (zeroed in the reset rows, as TorchRL pads), and the step's ``"next"``
    entries keep the final observations."""
    from torchrl.envs import EnvBase
    from torchrl.envs.utils import step_mdp

    class Plain(DQJLMultiAgentEnv):
        _reset_proc_data = EnvBase._reset_proc_data

    class Counted(DQJLMultiAgentEnv):  # counts the resets merged row by row
        merged = 0

        def _reset_rows(self, tensordict, tensordict_reset):
            rows = super()._reset_rows(tensordict, tensordict_reset)
            self.merged += rows is not None
            return rows

    kw = {"batch_size": 12, "seed": 4, "rho": 0.7}
    envs = (Counted(**kw), Plain(**kw))
    tds = [e.reset() for e in envs]
    gen = torch.Generator().manual_seed(0)
    n_partial = 0

    def same(a, b):
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for k in b.keys(True, True):
            x, y = a.get(k), b.get(k)
            assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), k

    for t in range(40):
        actions = (torch.rand((12, K), generator=gen) < 0.1).long()
        extra = torch.rand((12, K, 3), generator=gen)
        outs, nxts = [], []
        for e, td in zip(envs, tds, strict=True):
            td = td.clone(False)
            td["vehicle", "action"] = actions
            if t % 2:
                td["vehicle", "extra"] = extra
                out = e.step(td)
                nxt = step_mdp(out, exclude_action=True)
                nxt["_reset"] = out["next", "done"].clone()
                next_obs = out["next", "vehicle", "observation"].clone()
                nxt = e.reset(nxt)
                assert torch.equal(out["next", "vehicle", "observation"], next_obs)
                del nxt["vehicle", "extra"]
            else:
                out, nxt = e.step_and_maybe_reset(td)
            outs.append(out)
            nxts.append(nxt)
        same(*outs)
        same(*nxts)
        assert "_reset" not in nxts[0].keys()
        done = outs[0]["next", "done"]
        n_partial += bool(done.any() and not done.all())
        tds = nxts
    assert n_partial >= 8 and envs[0].merged >= n_partial, (n_partial, envs[0].merged)
