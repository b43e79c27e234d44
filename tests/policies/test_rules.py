"""Rule-based reference policies (docs/model.md §8) and the policy registry."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dqjl_marl import core, policies
from dqjl_marl.core import observation
from dqjl_marl.policies import make_policy, rollout, to_central_action


def n_examples(k: int) -> int:
    """``k`` examples under the default profile, scaled with ``HYPOTHESIS_PROFILE``."""
    return max(1, round(k * settings.default.max_examples / 25))


def siren_condition(s: core.State, rs: float) -> np.ndarray:
    """Ahead of the EMV (front beyond its front), rear within rs of its front, either lane."""
    emv = s.emv_x[:, None]
    return s.active & (s.x > emv) & (s.x - s.length - emv <= rs)


@settings(max_examples=n_examples(10))
@given(preset=st.sampled_from(["paper", "realistic"]), seed=st.integers(0, 2**31),
       rs=st.one_of(st.none(), st.floats(0.0, 60.0)))
def test_siren_instructs_exactly_at_first_step_in_range(preset, seed, rs):
    params = core.make_params(preset)
    pol = make_policy("siren", siren_range=rs)
    rs_used = params.siren_range if rs is None else rs
    s = core.sample(params, core.keys_from_seeds(np.arange(seed, seed + 6)))
    pol.reset(s, params)
    ever_in_range = np.zeros(s.x.shape, bool)
    while not s.done.all():
        out = pol(s, params)
        cond = siren_condition(s, rs_used)
        # all of them, and only them, at the first such step (z = 0 until then)
        np.testing.assert_array_equal(out, cond & ~s.z)
        live = ~s.done[:, None]
        ever_in_range |= cond & live
        s, res = core.step(s, out, params)
        np.testing.assert_array_equal(res.instructed, out & live)
    # a vehicle is instructed iff it was ever in range during its episode
    np.testing.assert_array_equal(s.instructed_at >= 0, ever_in_range)


def test_siren_timeline(paper, helpers):
    """Hand check: vehicles enter the siren range one by one as the EMV approaches."""
    spec = helpers.scenario([20.0, 40.0, 80.0, 33.0], [0, 0, 0, 1], v_b=5.0)
    s = core.exact(paper, spec)
    # slot order: lane 0 front to back (80, 40, 20), then lane 1 (33)
    pol = make_policy("siren")
    out = pol(s, paper)
    # rears 75, 35, 15, 28 vs EMV front 0: within 25 m only x = 20 (rear 15)
    assert out[0, :4].tolist() == [False, False, True, False]
    final, _, traj = rollout(paper, pol, s, record=True)
    arr = traj.arrays()
    for k in range(4):
        t_k = final.instructed_at[0, k]
        if t_k < 0:
            continue
        rear = arr["x"][:, 0, k] - final.length[0, k]
        gap = rear - arr["emv_x"][:, 0]
        ahead = arr["x"][:, 0, k] > arr["emv_x"][:, 0]
        in_range = ahead & (gap <= 25.0)
        assert in_range[t_k] and not in_range[:t_k].any()


def test_siren_bad_range():
    with pytest.raises(ValueError, match="siren_range"):
        make_policy("siren", siren_range=-1.0)
    with pytest.raises(ValueError, match="siren_range"):
        make_policy("siren", siren_range=float("nan"))


def test_none_never(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(20)))
    final, m, _ = rollout(paper, make_policy("none"), s)
    assert (m["n_instructed"] == 0).all() and (final.instructed_at == -1).all()


def test_all_now(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(20)))
    pol = make_policy("all_now")
    np.testing.assert_array_equal(pol(s, paper), s.real)
    s1, _ = core.step(s, pol(s, paper), paper)
    assert not pol(s1, paper).any()
    final, m, _ = rollout(paper, pol, s)
    np.testing.assert_array_equal(final.instructed_at[s.real], 0)
    np.testing.assert_array_equal(m["n_instructed"], s.real.sum(axis=1))


@settings(max_examples=n_examples(10))
@given(seed=st.integers(0, 2**31))
def test_random_valid_central_actions(seed):
    params = core.make_params("paper")
    s = core.sample(params, core.keys_from_seeds(np.arange(seed, seed + 8)))
    pol = make_policy("random", seed=seed)
    pol.reset(s, params)
    while not s.done.all():
        out = pol(s, params)
        assert (out.sum(axis=1) <= 1).all()
        a = to_central_action(s, out)
        mask = observation.action_mask(s)
        assert mask[np.arange(s.batch_size), a].all()
        np.testing.assert_array_equal(core.central_instructions(s, a), out)
        s, _ = core.step(s, out, params)


def test_random_reproducible_and_uniform(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(10)))
    a = rollout(paper, make_policy("random"), s, seed=3)[0]
    b = rollout(paper, make_policy("random", seed=99), s, seed=3)[0]
    c = rollout(paper, make_policy("random"), s, seed=4)[0]
    np.testing.assert_array_equal(a.instructed_at, b.instructed_at)
    assert not np.array_equal(a.instructed_at, c.instructed_at)
    p1, p2 = make_policy("random", seed=5), make_policy("random", seed=5)
    np.testing.assert_array_equal(p1(s, paper), p2(s, paper))
    # uniform over the valid actions: with n = 4 real vehicles, 5 actions each ~ 1/5
    s4 = core.sample(paper, core.keys_from_seeds(np.arange(20_000)), n=4, v_b=5.0)
    act = to_central_action(s4, make_policy("random", seed=0)(s4, paper))
    counts = np.bincount(np.where(act == paper.K, 4, act), minlength=5)
    assert set(np.nonzero(counts)[0]) == {0, 1, 2, 3, 4}
    assert np.all(np.abs(counts / act.size - 0.2) < 0.015)


def test_to_central_action(paper, helpers):
    s = core.exact(paper, helpers.scenario([100.0, 60.0, 30.0, 80.0], [0, 0, 0, 1]))
    instr = np.zeros(s.x.shape, bool)
    assert to_central_action(s, instr)[0] == paper.K
    instr[0, [1, 3]] = True
    assert to_central_action(s, instr)[0] == 3  # most downstream instructed: x = 80
    instr[0, 10] = True  # padding is ignored
    assert to_central_action(s, instr)[0] == 3
    z = np.zeros_like(s.z)
    z[0, 3] = True
    s2 = s.replace(z=z)  # already yielding: not selectable
    assert to_central_action(s2, instr)[0] == 1


def test_registry():
    assert {"none", "all_now", "siren", "random"} <= set(policies.REGISTRY)
    with pytest.raises(ValueError, match=r"unknown policy 'bogus'.*all_now.*none"):
        make_policy("bogus")
    assert isinstance(make_policy("siren"), policies.Siren)

    class Mine(policies.Policy):
        name = "mine"

        def __call__(self, state, params):
            return np.zeros(state.x.shape, bool)

    policies.register("mine_test", Mine)
    try:
        assert isinstance(make_policy("mine_test"), Mine)
    finally:
        del policies.REGISTRY["mine_test"]
    with pytest.raises(NotImplementedError):
        policies.Policy()(None, None)
