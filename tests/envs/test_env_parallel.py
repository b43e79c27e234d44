"""The PettingZoo env ``dqjl_v0``: PettingZoo's checkers, agents leaving, masks, bad input."""

from __future__ import annotations

import functools
import pickle
import types
import warnings

import numpy as np
import pytest
from _envs_util import SCENARIO, same
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
)
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from dqjl_marl import core
from dqjl_marl.envs import dqjl_v0
from dqjl_marl.envs.parallel import INFO_KEYS, DQJLParallelEnv


def random_actions(env, infos, rng, p_yield=0.05):
    """Random valid actions of the live agents (yield only where the mask allows it)."""
    return {a: int(infos[a]["action_mask"][1] and rng.random() < p_yield) for a in env.agents}


def _checker_warnings():
    """Warnings as errors, except the expected ones: padding slots (n < K) are possible agents
    that never take part, and the checkers' ``reset(options={"options": 1})`` probe is ignored
    with a warning (a misspelt real option is an error: tests/test_bad_inputs.py)."""
    warnings.simplefilter("error")  # no "live agent was not given ..." complaints
    warnings.filterwarnings("ignore", "No agents present but not all possible_agents")
    warnings.filterwarnings("ignore", "ignoring unknown reset option")
    warnings.filterwarnings("ignore", ".*observation space value is -?infinity")


@pytest.mark.parametrize("observation", ["local", "global"])
def test_parallel_api_test(observation):
    # The stock env, no test subclass.
    with warnings.catch_warnings():
        _checker_warnings()
        parallel_api_test(dqjl_v0.parallel_env(observation=observation), num_cycles=1000)


def test_api_test_on_aec():
    with warnings.catch_warnings():
        _checker_warnings()
        api_test(dqjl_v0.env(), 400)
        api_test(dqjl_v0.raw_env(reward="individual", observation="global"), 400)
    assert isinstance(dqjl_v0.raw_env(), type(parallel_to_aec(DQJLParallelEnv())))
    assert isinstance(dqjl_v0.env(), wrappers.OrderEnforcingWrapper)


def test_max_cycles_test():
    # The stock constructors on a documented setting: full, slow traffic (every slot is an
    # agent and nobody departs within the few test cycles, as PettingZoo's check, the median
    # agent count over all possible agents, assumes) and collisions that do not end the episode
    # (the check samples random yields from unseeded spaces).
    fixed = dict(n_min=20, n_max=20, speed_min=2.0, speed_max=2.0, terminate_on_collision=False)
    mod = types.SimpleNamespace(
        env=functools.partial(dqjl_v0.env, **fixed),
        parallel_env=functools.partial(dqjl_v0.parallel_env, **fixed),
    )
    for _ in range(5):
        max_cycles_test(mod)


def test_max_cycles_truncates():
    env = dqjl_v0.parallel_env(max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, _ = env.step({})
    assert env.agents == [] and all(trunc.values()) and not any(term.values())
    assert env.episode_metrics["truncated"] and env.episode_metrics["length"] == 3


def test_render_test():
    render_test(lambda render_mode=None: dqjl_v0.env(render_mode=render_mode))


def test_parallel_seed_test():
    parallel_seed_test(lambda: dqjl_v0.parallel_env())


def test_spaces_cached_and_state():
    env = dqjl_v0.parallel_env()
    assert env.possible_agents == [f"vehicle_{i}" for i in range(20)]
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
    assert env.observation_space("vehicle_0").shape == (core.observation.LOCAL_DIM,)
    assert dqjl_v0.parallel_env(observation="global").observation_space("vehicle_3").shape == (140,)
    env.reset(seed=0)
    s = env.state()
    assert s.shape == (20, 6) and s.dtype == np.float32 and env.state_space.contains(s)


def run(env, seed, rng, steps, options=None):
    out = [env.reset(seed=seed, options=options)]
    infos = out[0][1]
    n = 0
    while n < steps:
        if not env.agents:
            out.append(env.reset())
            infos = out[-1][1]
            continue
        res = env.step(random_actions(env, infos, rng, 0.1))
        infos = res[4]
        out.append(res)
        n += 1
    return out


@pytest.mark.parametrize("kw", [{}, {"observation": "global", "reward": "individual"}])
def test_multistep_determinism(kw):
    a = run(dqjl_v0.parallel_env(**kw), 21, np.random.default_rng(3), 200)
    b = run(dqjl_v0.parallel_env(**kw), 21, np.random.default_rng(3), 200)
    assert same(a, b)
    c = run(dqjl_v0.parallel_env(**kw), 22, np.random.default_rng(3), 5)
    assert not same(a[0][0], c[0][0])


def test_reset_dicts_and_info_keys_constant():
    env = dqjl_v0.parallel_env()
    obs, infos = env.reset(seed=0, options={"n": 7, "v_b": 5.0})
    assert list(obs) == env.agents == [f"vehicle_{i}" for i in range(7)]
    assert list(infos) == env.agents
    # padding slots answer too (TorchRL reads every possible agent at reset)
    assert np.all(obs["vehicle_15"] == 0) and set(infos["vehicle_15"]) == set(INFO_KEYS)
    assert not infos["vehicle_15"]["action_mask"][1]
    with pytest.raises(KeyError):
        obs["vehicle_99"]
    rng = np.random.default_rng(0)
    while env.agents:
        *_, infos = env.step(random_actions(env, infos, rng))
        for name, info in infos.items():
            assert list(info) == list(INFO_KEYS), name
            assert info["action_mask"].shape == (2,) and info["action_mask"].dtype == np.int8


def test_departure_and_episode_end():
    env = dqjl_v0.parallel_env(complete_emv=False)
    obs, infos = env.reset(seed=0, options={"scenario": SCENARIO})
    # slot 0 is the lane-0 front vehicle at x = 149: it departs within a few steps
    departed_at = None
    t = 0
    while env.agents:
        before = list(env.agents)
        obs, rew, term, trunc, infos = env.step({})
        t += 1
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == set(before)
        if departed_at is None and "vehicle_0" not in env.agents:
            departed_at = t
            assert term["vehicle_0"] and not trunc["vehicle_0"]
            assert obs["vehicle_0"][0] > 150.0  # its final own row is returned once
            assert len(env.agents) == 4 and not any(term[a] for a in env.agents)
    assert departed_at is not None and departed_at < 10
    assert "vehicle_0" not in obs  # not returned again
    m = env.episode_metrics
    assert m is not None and m["length"] == t
    assert all(term.values()) != all(trunc.values())  # one kind of end for the rest


def test_team_and_individual_rewards():
    team = dqjl_v0.parallel_env()
    ind = dqjl_v0.parallel_env(reward="individual")
    team.reset(seed=4, options={"n": 10, "v_b": 5.0})
    ind.reset(seed=4, options={"n": 10, "v_b": 5.0})
    _, r_team, *_ = team.step({"vehicle_1": 1})
    _, r_ind, _, _, i_ind = ind.step({"vehicle_1": 1})
    n0 = int(team._state.n_lane0[0])
    assert set(r_team.values()) == {-float(n0)}
    assert sum(r_ind.values()) == -n0
    lane = ind._state.lane[0]
    for a, r in r_ind.items():
        i = int(a.split("_")[1])
        assert r == (-1.0 if lane[i] == 0 else 0.0) == i_ind[a]["reward_lane0"]


def test_individual_collision_reward_goes_to_crashed_vehicles():
    # follower 1 m behind a leader that brakes hard at once: they collide
    scen = {
        "x": [100.0, 94.5],
        "lane": [1, 1],
        "length": [4.5, 4.5],
        "b_star": [6.0, 1.0],
        "v_b": 8.0,
    }
    scen = {
        "x": [120.0, 100.0, 94.5],
        "lane": [0, 1, 1],
        "length": [4.5, 4.5, 4.5],
        "b_star": [3.0, 6.0, 1.0],
        "v_b": 8.0,
    }
    env = dqjl_v0.parallel_env(reward="individual")
    env.reset(seed=0, options={"scenario": scen})
    rew = {}
    for _ in range(100):
        _, rew, _, _, infos = env.step({"vehicle_1": 1})
        if not env.agents:
            break
    assert env.episode_metrics["collided"]
    assert rew["vehicle_1"] == rew["vehicle_2"] == -2000.0
    assert rew["vehicle_0"] == -1.0 and infos["vehicle_0"]["reward_collision"] == 0.0


def test_simultaneous_yields_and_limit():
    env = dqjl_v0.parallel_env()
    _, infos = env.reset(seed=1, options={"n": 10, "v_b": 5.0})
    _, _, _, _, infos = env.step({a: 1 for a in env.agents})
    assert sum(i["instructed"] for i in infos.values()) == 10
    lim = dqjl_v0.parallel_env(max_yields_per_step=2)
    lim.reset(seed=1, options={"n": 10, "v_b": 5.0})
    _, _, _, _, infos = lim.step({a: 1 for a in lim.agents})
    got = [a for a, i in infos.items() if i["instructed"]]
    x = lim._state.x[0]
    assert len(got) == 2
    assert sorted(x[[int(a.split("_")[1]) for a in got]]) == sorted(np.sort(x[:10])[-2:])
    # a second yield request of an instructed vehicle is masked: a flagged no-op
    _, _, _, _, infos = lim.step({got[0]: 1})
    assert infos[got[0]]["invalid_action"] and not infos[got[0]]["instructed"]


@pytest.mark.parametrize(
    "actions, match",
    [
        ({"vehicle_99": 0}, "unknown agent"),
        ({"car_0": 1}, "unknown agent"),
        ({"vehicle_0": 2}, r"0\.\.1"),
        ({"vehicle_0": 1.0}, r"0\.\.1"),
        ({"vehicle_0": True}, r"0\.\.1"),
        ({"vehicle_0": "1"}, r"0\.\.1"),
    ],
)
def test_bad_actions(actions, match):
    env = dqjl_v0.parallel_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_actions_of_absent_agents_are_ignored():
    env = dqjl_v0.parallel_env()
    env.reset(seed=0, options={"n": 4})
    _, _, _, _, infos = env.step({a: 1 for a in env.possible_agents})
    assert set(infos) == {f"vehicle_{i}" for i in range(4)}


def test_bad_construction_and_options():
    with pytest.raises(ValueError, match="observation"):
        DQJLParallelEnv(observation="image")
    with pytest.raises(ValueError, match="reward"):
        DQJLParallelEnv(reward="selfish")
    with pytest.raises(ValueError, match="max_cycles"):
        DQJLParallelEnv(max_cycles=0)
    with pytest.raises(ValueError, match="max_yields_per_step"):
        DQJLParallelEnv(max_yields_per_step=1.5)
    with pytest.raises(ValueError, match="wheels"):
        DQJLParallelEnv(wheels=4)
    env = DQJLParallelEnv()
    with pytest.warns(UserWarning, match="ignoring unknown reset option"):
        env.reset(options={"density": 3})
    with pytest.raises(ValueError, match="did you mean 'spacing'"):
        env.reset(options={"spaceing": 3})
    with pytest.raises(ValueError, match="NaN"):
        env.reset(options={"scenario": {**SCENARIO, "length": [4.0, np.nan, 4.0, 4.0, 4.0]}})
    with pytest.raises(ValueError, match="infeasible"):
        env.reset(options={"scenario": {**SCENARIO, "x": [30.0, 33.0, 149.0, 45.0, 90.0]}})
    with pytest.raises(RuntimeError, match="reset"):
        DQJLParallelEnv().step({})
    env.reset(seed=0, options={"n": 3})
    env.max_cycles = 1
    env.step({})
    with pytest.raises(RuntimeError, match="ended"):
        env.step({})


def test_options_honoured():
    env = dqjl_v0.parallel_env()
    env.reset(seed=0, options={"n": 9, "v_b": 3.5})
    assert len(env.agents) == 9 and env._state.v_b[0] == 3.5
    env.reset(seed=0, options={"spacing": 10.0})
    assert len(env.agents) == 15
    obs, _ = env.reset(seed=0, options={"scenario": SCENARIO})
    assert obs["vehicle_0"][0] == 149.0 and obs["vehicle_3"][:2].tolist() == [90.0, 1.0]


def test_pickle_and_render():
    env = dqjl_v0.parallel_env(observation="global", max_cycles=50, render_mode="rgb_array")
    clone = pickle.loads(pickle.dumps(env))
    assert clone.observation == "global" and clone.max_cycles == 50
    a, b = env.reset(seed=3), clone.reset(seed=3)
    assert same(a, b)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3
    human = dqjl_v0.parallel_env(render_mode="human")
    human.reset(seed=0)
    human.step({})
    assert human.render() is None
    human.close()


def test_parallel_env_matches_batched_core():
    """B parallel envs seeded s_i play rows i of one batched core run (yields, limit)."""
    import gymnasium as gym

    B, seeds = 4, [7, 8, 9, 10]
    envs = [dqjl_v0.parallel_env(max_yields_per_step=2, complete_emv=False) for _ in range(B)]
    for e, s in zip(envs, seeds, strict=True):
        e.reset(seed=s, options={"n": 12, "v_b": 6.0})
    keys = np.concatenate(
        [core.keys_from_generator(gym.utils.seeding.np_random(s)[0], 1) for s in seeds]
    )
    params = envs[0].params
    state = core.sample(params, keys, n=12, v_b=6.0)
    rng = np.random.default_rng(5)
    for _ in range(40):
        req = rng.random((B, params.K)) < 0.05
        instr = core.limit_yields(state, req & core.observation.yield_mask(state)[..., 1], 2)
        state, res = core.step(state, instr, params)
        local = core.observation.local(state, params)
        for i, e in enumerate(envs):
            if not e.agents:
                continue
            acts = {a: int(req[i, int(a.split("_")[1])]) for a in e.agents}
            obs, rew, term, trunc, _ = e.step(acts)
            assert np.array_equal(e.state(), core.observation.central(state)[i])
            for a, o in obs.items():
                j = int(a.split("_")[1])
                gone = bool(state.departed[i, j])
                assert np.array_equal(o, local[i, j])
                assert rew[a] == res.reward[i]
                assert term[a] == (bool(res.terminated[i]) or gone)
                assert trunc[a] == (bool(res.truncated[i]) and not gone)


def test_reset_dict_copies_and_pickles():
    import copy

    env = dqjl_v0.parallel_env()
    obs, _ = env.reset(seed=0, options={"n": 5})
    for d in (copy.deepcopy(obs), pickle.loads(pickle.dumps(obs))):
        assert list(d) == list(obs) and np.array_equal(d["vehicle_10"], obs["vehicle_10"])
        assert "vehicle_10" in d and len(d) == 5
    assert obs.get("vehicle_99") is None


# Partial connectivity (rho < 1): only connected vehicles are agents -------------------------
@pytest.mark.parametrize("observation", ["local", "global"])
def test_parallel_api_test_partial_connectivity(observation):
    with warnings.catch_warnings():
        _checker_warnings()
        parallel_api_test(dqjl_v0.parallel_env(observation=observation, rho=0.5),
                          num_cycles=1000)


def test_only_connected_vehicles_are_agents_and_unconnected_follow_the_siren():
    from dqjl_marl.core.emv import siren_instructions

    env = dqjl_v0.parallel_env(rho=0.5, complete_emv=False)
    seen_unconnected = 0
    for seed in range(25):
        env.reset(seed=seed)
        s = env._state
        conn = s.connected[0]
        assert env.agents == [f"vehicle_{i}" for i in np.flatnonzero(conn)]
        seen_unconnected += int(s.unconnected[0].sum())
        while env.agents:  # every agent asks to yield at every step
            pre = env._state
            expect = siren_instructions(pre, env.params)[0] & pre.unconnected[0]
            _, _, _, _, infos = env.step(dict.fromkeys(env.agents, 1))
            post = env._state
            assert not any(f"vehicle_{i}" in env.agents for i in np.flatnonzero(~conn))
            assert all(conn[int(a.split("_")[1])] for a in infos)
            if post.t[0] == pre.t[0] + 1:  # (not run on past the last agent)
                np.testing.assert_array_equal((post.z[0] & ~pre.z[0]) & ~conn, expect)
        final = env._final
        assert env.episode_metrics["length"] == int(final.t[0])
        assert (final.instructed_at[0][conn] == 0).all()  # every agent yielded at once
    assert seen_unconnected > 0


def test_episode_outlives_its_agents_and_no_connected_vehicle():
    scen = {**SCENARIO, "connected": [False, False, True, False, False]}  # only x = 149
    env = dqjl_v0.parallel_env(complete_emv=False)
    obs, infos = env.reset(seed=0, options={"scenario": scen})
    assert env.agents == ["vehicle_0"] and list(obs) == ["vehicle_0"]
    assert "vehicle_1" in obs  # TorchRL's lookup of non-agents still works
    while env.agents:
        env.step({"vehicle_0": 0})
    # vehicle_0 departed; the rest of the episode was run on to its end for the metrics.
    assert env._final.done[0] and env.episode_metrics is not None
    assert env._final.t[0] > 5 and env.episode_metrics["clear_time"] > 0
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step({})
    # Nobody connected: reset returns empty dicts and the episode is already over.
    obs, infos = env.reset(seed=0, options={"scenario": {**SCENARIO, "connected": [False] * 5}})
    assert env.agents == [] and list(obs) == [] and list(infos) == []
    m = env.episode_metrics
    assert m is not None and m["n_instructed"] > 0  # they yielded by the siren rule
    same_rho0 = dqjl_v0.parallel_env(complete_emv=False, rho=0.0)
    same_rho0.reset(seed=0, options={"scenario": SCENARIO})
    assert same(same_rho0.episode_metrics, m)
    limited = dqjl_v0.parallel_env(complete_emv=False, max_cycles=7)
    limited.reset(seed=0, options={"scenario": {**SCENARIO, "connected": [False] * 5}})
    assert limited.episode_metrics["length"] == 7 and limited.episode_metrics["truncated"]
