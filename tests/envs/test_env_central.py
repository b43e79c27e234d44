"""The Gymnasium env ``dqjl/Central-v0``: API checker, determinism, options, bad input."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from _envs_util import same
from gymnasium.utils.env_checker import check_env

import dqjl_marl.envs  # noqa: F401  (registers dqjl/Central-v0)
from dqjl_marl import core
from dqjl_marl.envs.central import CentralEnv

SCENARIO = {
    "x": [30.0, 60.0, 100.0, 45.0, 90.0],
    "lane": [0, 0, 0, 1, 1],
    "length": [4.5, 5.0, 4.0, 5.5, 4.2],
    "b_star": [3.0, 3.5, 4.0, 2.5, 3.2],
    "v_b": 5.0,
}


def random_valid(rng: np.random.Generator, mask: np.ndarray) -> int:
    valid = np.flatnonzero(mask)
    return int(valid[rng.integers(len(valid))])


@pytest.mark.filterwarnings("ignore:.*maximum value is infinity")
@pytest.mark.filterwarnings("ignore:.*minimum value is -infinity")
def test_check_env_passes():
    check_env(gym.make("dqjl/Central-v0").unwrapped, skip_render_check=True)
    check_env(gym.make("dqjl/Central-v0", render_mode="rgb_array").unwrapped)


def test_make_overrides_and_spaces():
    env = gym.make(
        "dqjl/Central-v0", preset="paper", car_following="idm", max_vehicles=10, n_max=10
    )
    assert env.unwrapped.params.car_following == "idm"
    assert env.observation_space.shape == (10, 6)
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Discrete(11)
    assert env.spec.max_episode_steps is None
    assert env.metadata["render_fps"] == pytest.approx(5.0)


def test_unknown_override_key_is_an_error():
    with pytest.raises(ValueError, match="no_such_field"):
        gym.make("dqjl/Central-v0", no_such_field=1)
    with pytest.raises(ValueError, match="dt"):
        CentralEnv(dt=-0.1)


def test_reset_step_contract():
    env = CentralEnv()
    obs, info = env.reset(seed=3, options={"n": 12, "v_b": 5.0})
    assert obs.shape == (20, 6) and obs.dtype == np.float32
    assert set(info) == {
        "action_mask",
        "invalid_action",
        "reward_lane0",
        "reward_collision",
        "n_lane0",
        "t",
    }
    mask = info["action_mask"]
    assert mask.dtype == bool and mask.shape == (21,)
    assert mask[:12].all() and not mask[12:20].any() and mask[20]
    assert np.array_equal(env.action_masks(), mask)
    assert np.all(obs[12:] == 0)
    assert np.all(obs[:12, 2] == 5.0)
    obs, r, _, _, info = env.step(0)
    assert isinstance(r, float) and r == -info["n_lane0"]
    assert info["t"] == 1 and not info["invalid_action"]
    assert obs[0, 3] == 1.0 and not info["action_mask"][0]
    # A masked in-range action is a no-op flagged invalid.
    snapshot = env.state
    _, _, _, _, info2 = env.step(0)
    assert info2["invalid_action"]
    assert env.state.z.sum() == snapshot.z.sum()
    _, _, _, _, info3 = env.step(np.int64(20))
    assert not info3["invalid_action"]
    env.step(np.array(1))


def run_episode(env, seed, rng, options=None, max_steps=400):
    out = []
    obs, info = env.reset(seed=seed, options=options)
    out.append((obs, info))
    for _ in range(max_steps):
        a = random_valid(rng, info["action_mask"]) if rng.random() < 0.1 else env.unwrapped.K
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            break
    return out


def test_multistep_determinism():
    """Two envs, same seed, 200+ steps of random valid actions: everything identical."""
    trajs = []
    for _ in range(2):
        env = CentralEnv()
        rng = np.random.default_rng(7)
        steps, chunks = 0, []
        seed = 11
        while steps < 200:
            ep = run_episode(env, seed, rng)
            seed = None  # later episodes continue the env's own generator
            steps += len(ep) - 1
            chunks.append(ep)
        trajs.append(chunks)
    assert same(trajs[0], trajs[1])
    other = run_episode(CentralEnv(), 12, np.random.default_rng(7))
    assert not same(trajs[0][0][0][0], other[0][0])


def test_episode_end_metrics_and_step_after_done():
    env = CentralEnv()
    env.reset(seed=0, options={"scenario": SCENARIO})
    with pytest.raises(RuntimeError, match="reset"):
        CentralEnv().step(0)
    for a in (2, 1, 0):  # the three lane-0 vehicles yield, rear first; lane 0 clears
        env.step(a)
    term = trunc = False
    while not (term or trunc):
        _, _, term, trunc, info = env.step(env.K)
    assert term and "metrics" in info
    m = info["metrics"]
    assert set(m) == set(core.METRICS)
    assert m is env.episode_metrics
    assert m["clear_time"] == pytest.approx(info["t"] * 0.2)
    assert m["emv_passing_time"] > 0 and m["n_instructed"] == 3 and m["n_vehicles"] == 5
    assert not m["collided"] and m["terminated"] and not m["truncated"]
    assert type(m) is dict and pickle.loads(pickle.dumps(m)) == m
    with pytest.raises(RuntimeError, match="ended"):
        env.step(env.K)


def test_truncation_matches_core_tmax():
    env = CentralEnv(complete_emv=False)
    env.reset(seed=0, options={"n": 6, "v_b": 5.0})
    t_max = int(env.state.t_max[0])
    n = 0
    while True:
        _, _, term, trunc, _ = env.step(env.K)
        n += 1
        if term or trunc:
            break
    # Doing nothing: either vehicles all depart lane 0 (terminated) or T_max truncates.
    assert n <= t_max
    assert trunc == (n == t_max and not term)


def test_options_cell_spacing_and_scenario():
    env = CentralEnv()
    env.reset(seed=1, options={"n": 7, "v_b": 3.0})
    assert int(env.state.real.sum()) == 7 and env.state.v_b[0] == 3.0
    env.reset(seed=1, options={"spacing": 12.5})
    assert int(env.state.real.sum()) == 12
    obs, _ = env.reset(seed=1, options={"scenario": SCENARIO})
    assert int(env.state.real.sum()) == 5
    # canonical order: lane 0 front to back, then lane 1 front to back
    assert obs[:5, 0].tolist() == [100.0, 60.0, 30.0, 90.0, 45.0]
    assert obs[:5, 1].tolist() == [0, 0, 0, 1, 1]
    env.reset(seed=1, options={})
    env.reset(seed=1, options=None)


@pytest.mark.parametrize(
    "options, match",
    [
        ({"nn": 3}, "unknown reset option"),
        ({"n": 3, "scenario": SCENARIO}, "cannot be combined"),
        ({"n": 0}, "n = 0"),
        ({"n": 3.5}, "integer"),
        ({"v_b": -1.0}, "v_b"),
        ({"v_b": "fast"}, "number"),
        ({"n": 12, "spacing": 10.0}, "not both"),
        ({"scenario": {**SCENARIO, "x": [30.0, float("nan"), 100.0, 45.0, 90.0]}}, "NaN"),
        ({"scenario": {**SCENARIO, "b_star": [3.0, -3.5, 4.0, 2.5, 3.2]}}, "b_star"),
        ({"scenario": {**SCENARIO, "v_b": -5.0}}, "v_b"),
        ({"scenario": {**SCENARIO, "x": [30.0, 32.0, 100.0, 45.0, 90.0]}}, "infeasible"),
        ({"scenario": {**SCENARIO, "speed": 1}}, "unknown scenario key"),
        ({"scenario": [SCENARIO]}, "one mapping"),
    ],
)
def test_bad_reset_options(options, match):
    with pytest.raises(ValueError, match=match):
        CentralEnv().reset(seed=0, options=options)


def test_infeasible_cell_names_n_and_lane():
    with pytest.raises(ValueError, match=r"infeasible.*lane"):
        CentralEnv(road_length=30.0).reset(seed=0, options={"n": 20})


@pytest.mark.parametrize(
    "bad",
    [True, 1.0, "1", None, 21, -1, np.float32(2), np.array([1]), np.array(1.0), np.bool_(True)],
)
def test_bad_actions(bad):
    env = CentralEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"0\.\.20"):
        env.step(bad)


def test_pickle_mid_episode_and_make():
    env = CentralEnv(render_mode="rgb_array")
    env.reset(seed=5)
    env.step(0)
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(1)
    b = clone.step(1)
    assert same(list(a), list(b))
    made = pickle.loads(pickle.dumps(gym.make("dqjl/Central-v0")))
    made.reset(seed=0)


def test_render_modes():
    env = CentralEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    human = CentralEnv(render_mode="human")
    human.reset(seed=0)
    human.step(0)
    assert human.render() is None
    human.close()
    with pytest.raises(ValueError, match="render_mode"):
        CentralEnv(render_mode="ansi")


def test_gymnasium_make_wrappers_transparent():
    env = gym.make("dqjl/Central-v0")
    raw = CentralEnv()
    o1, i1 = env.reset(seed=9)
    o2, i2 = raw.reset(seed=9)
    assert same((o1, i1), (o2, i2))
    for a in (0, 5, 20, 3):
        assert same(list(env.step(a)), list(raw.step(a)))


def test_batch_equals_single_envs():
    """B Gym envs seeded s_i play exactly rows i of one batched core run with the same keys."""
    B, steps = 6, 60
    seeds = list(range(100, 100 + B))
    envs = [CentralEnv(complete_emv=False) for _ in range(B)]
    firsts = [
        e.reset(seed=s, options={"n": 10, "v_b": 4.0}) for e, s in zip(envs, seeds, strict=True)
    ]
    keys = np.concatenate(
        [core.keys_from_generator(gym.utils.seeding.np_random(s)[0], 1) for s in seeds]
    )
    params = envs[0].params
    state = core.sample(params, keys, n=10, v_b=4.0)
    obs = core.observation.central(state)
    for i, (o, info) in enumerate(firsts):
        assert np.array_equal(o, obs[i])
        assert np.array_equal(info["action_mask"], core.observation.action_mask(state)[i])
    rng = np.random.default_rng(0)
    done = np.zeros(B, dtype=bool)
    for _ in range(steps):
        mask = core.observation.action_mask(state)
        actions = np.array([random_valid(rng, m) if rng.random() < 0.2 else 10 for m in mask])
        state, res = core.step(state, core.central_instructions(state, actions), params)
        obs = core.observation.central(state)
        for i, env in enumerate(envs):
            if done[i]:
                continue
            o, r, term, trunc, info = env.step(int(actions[i]))
            assert np.array_equal(o, obs[i])
            assert r == res.reward[i]
            assert term == res.terminated[i] and trunc == res.truncated[i]
            assert np.array_equal(info["action_mask"], core.observation.action_mask(state)[i])
            done[i] = term or trunc
    assert done.any() or steps == 60


def test_partial_connectivity_masks_and_siren_rule():
    """rho < 1: the mask never offers an unconnected vehicle; those yield by the siren rule."""
    from dqjl_marl.core.emv import siren_instructions

    env = gym.make("dqjl/Central-v0", rho=0.5, complete_emv=False)
    rng = np.random.default_rng(0)
    n_unconnected_yields = 0
    for seed in range(20):
        _, info = env.reset(seed=seed)
        base = env.unwrapped
        done = False
        while not done:
            pre = base.state
            unc = pre.unconnected[0]
            mask = info["action_mask"]
            assert not mask[:-1][unc].any() and mask[-1]
            expect = siren_instructions(pre, base.params)[0] & unc
            a = random_valid(rng, mask)
            _, _, term, trunc, info = env.step(a)
            post = base.state
            np.testing.assert_array_equal((post.z[0] & ~pre.z[0]) & unc, expect)
            n_unconnected_yields += int(expect.sum())
            assert not info["invalid_action"]
            done = term or trunc
    assert n_unconnected_yields > 0
    # An unconnected slot is a masked action: a no-op flagged invalid.
    scen = {**SCENARIO, "connected": [False, True, True, True, True]}
    _, info = env.reset(seed=0, options={"scenario": scen})
    slot = int(np.flatnonzero(~env.unwrapped.state.connected[0] & env.unwrapped.state.real[0])[0])
    assert not info["action_mask"][slot]
    _, _, _, _, info = env.step(slot)
    assert info["invalid_action"] and not env.unwrapped.state.z[0, slot]
