"""Partial connectivity (penetration rate ``rho``): only connected vehicles can be instructed,
unconnected ones yield by the siren rule (docs/model.md §12, "Partial connectivity")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.config import ConfigError
from dqjl_marl.core.emv import siren_instructions
from dqjl_marl.core.state import FIELDS
from dqjl_marl.policies import make_policy, rollout

OTHER_FIELDS = tuple(f for f in FIELDS if f != "connected")


def _assert_same(a: core.State, b: core.State, fields=FIELDS, msg: str = "") -> None:
    for name in fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{msg}{name}")


def _trajectory(params, state, plan):
    """Every state of a run where ``plan(t, state)`` gives the instructions of step ``t``."""
    out = [state]
    t = 0
    while not state.done.all():
        state, _ = core.step(state, plan(t, state), params)
        out.append(state)
        t += 1
    return out


def _random_plan(seed: int, prob: float):
    rng = np.random.default_rng(seed)
    return lambda t, s: rng.random(s.x.shape) < prob


# rho = 1 changes nothing ----------------------------------------------------------------------
def test_rho_one_connects_every_real_vehicle_and_draws_nothing():
    params = core.make_params("paper")
    assert params.rho == 1.0
    s = core.sample(params, core.keys_from_seeds(range(64)))
    np.testing.assert_array_equal(s.connected, s.real)
    assert not s.unconnected.any()


@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_connectivity_draw_leaves_every_other_field_bit_identical(preset):
    """The connectivity stream is separate: the scenario and, when every vehicle happens to be
    connected, the whole trajectory are those of rho = 1."""
    keys = core.keys_from_seeds(range(40))
    full = core.make_params(preset)
    part = core.make_params(preset, rho=0.4)
    s1, s2 = core.sample(full, keys), core.sample(part, keys)
    _assert_same(s1, s2, OTHER_FIELDS, "initial ")
    assert s2.unconnected.any()
    # Same trajectory as rho = 1 once every vehicle is connected again.
    s3 = s2.replace(connected=s2.real.copy())
    t1 = _trajectory(full, s1, _random_plan(3, 0.05))
    t3 = _trajectory(part, s3, _random_plan(3, 0.05))
    assert len(t1) == len(t3)
    for t, (a, b) in enumerate(zip(t1, t3, strict=True)):
        _assert_same(a, b, FIELDS, f"step {t} ")


# The draw ------------------------------------------------------------------------------------
@pytest.mark.parametrize("rho", [0.0, 0.25, 0.7])
def test_connected_is_bernoulli_rho(rho):
    params = core.make_params("paper", rho=rho)
    s = core.sample(params, core.keys_from_seeds(range(3000)))
    assert not (s.connected & ~s.real).any()  # padding is never connected
    n = int(s.real.sum())
    rate = s.connected.sum() / n
    assert abs(rate - rho) <= 4.0 * math.sqrt(rho * (1 - rho) / n) + 1e-12, rate
    if 0 < rho < 1:  # independent of the slot: front and back of each lane alike
        per_slot = s.connected[:, :4].sum(axis=0) / s.real[:, :4].sum(axis=0)
        assert np.all(np.abs(per_slot - rho) < 0.05), per_slot


def test_rho_out_of_range_is_a_clear_error():
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match=r"'rho' = .* invalid; valid: a number in \[0, 1\]"):
            core.make_params("paper", rho=bad)
    with pytest.raises(ConfigError, match=r"'rho'.*NaN"):
        core.make_params("paper", rho=math.nan)
    with pytest.raises(ConfigError, match="rho"):
        core.make_params("paper", rho="half")
    for preset in core.PRESETS:
        assert core.load_preset(preset).rho == 1.0


# Exact scenarios -----------------------------------------------------------------------------
SCEN = {
    "x": [30.0, 60.0, 45.0, 90.0],  # canonical order: 60 (lane 0), 30, then 90 (lane 1), 45
    "lane": [0, 0, 1, 1],
    "length": [4.5, 5.0, 5.5, 4.2],
    "b_star": [3.0, 3.5, 2.5, 3.2],
    "v_b": 5.0,
}


def test_exact_connected_list_is_respected_in_slot_order():
    params = core.make_params("paper", rho=1.0)
    s = core.exact(params, {**SCEN, "connected": [True, False, False, True]})
    np.testing.assert_array_equal(s.x[0, :4], [60.0, 30.0, 90.0, 45.0])
    np.testing.assert_array_equal(s.connected[0, :4], [False, True, True, False])
    assert not s.connected[0, 4:].any()
    back = core.to_exact(s, 0)
    assert back["connected"] == [False, True, True, False]
    _assert_same(core.exact(params, back, keys=s.key), s)
    # Without the list: every vehicle with rho = 1, a draw from the key otherwise.
    assert core.exact(params, SCEN).connected[0, :4].all()
    part = core.make_params("paper", rho=0.5)
    keys = core.keys_from_seeds(range(8))
    drawn = core.exact(part, [SCEN] * 8, keys=keys)
    again = core.exact(part, [SCEN] * 8, keys=keys)
    np.testing.assert_array_equal(drawn.connected, again.connected)
    assert 0 < drawn.connected.sum() < drawn.real.sum()


@pytest.mark.parametrize("bad", [[True, False], [1, 0, 0, 1], "yes", [True, None, True, True]])
def test_exact_connected_list_is_validated(bad):
    with pytest.raises(core.ScenarioError, match=r"'connected' .* invalid; valid: a list of 4"):
        core.exact(core.make_params("paper"), {**SCEN, "connected": bad})


# Dynamics: nobody instructs an unconnected vehicle; it follows the siren rule ---------------
def _check_episode_steps(params, state, policy_fn):
    """Step ``state`` with ``policy_fn(state)`` and check at every step that the unconnected
    vehicles start yielding exactly when the siren rule (on the pre-step state) says so, and
    the connected ones only when instructed. Returns the number of unconnected yields seen."""
    seen = 0
    while not state.done.all():
        instr = np.asarray(policy_fn(state), dtype=bool)
        live = ~state.done[:, None]
        expect = siren_instructions(state, params) & state.unconnected & live
        new, res = core.step(state, instr, params)
        np.testing.assert_array_equal(res.instructed & state.unconnected, expect)
        assert not (res.instructed & state.connected & ~instr).any()
        np.testing.assert_array_equal(new.z & ~state.z, res.instructed)
        seen += int(expect.sum())
        state = new
    return state, seen


@pytest.mark.parametrize("policy", ["all_now", "random", "everyone_every_step"])
def test_unconnected_vehicles_only_yield_by_the_siren_rule(policy):
    params = core.make_params("paper", rho=0.5)
    state = core.sample(params, core.keys_from_seeds(range(100, 160)))
    if policy == "everyone_every_step":
        fn = lambda s: np.ones(s.x.shape, dtype=bool)  # noqa: E731
    else:
        pol = make_policy(policy)
        pol.reset(state, params, seed=1)
        fn = lambda s: pol(s, params)  # noqa: E731
    final, seen = _check_episode_steps(params, state, fn)
    assert seen > 0
    # instructed_at of an unconnected vehicle is its first siren step (or -1).
    unc = final.unconnected & (final.instructed_at >= 0)
    assert unc.any()


def test_random_policy_and_masks_never_pick_unconnected_vehicles():
    params = core.make_params("paper", rho=0.3)
    state = core.sample(params, core.keys_from_seeds(range(50)))
    mask = core.observation.action_mask(state)
    assert not (mask[:, :-1] & state.unconnected).any() and mask[:, -1].all()
    ymask = core.observation.yield_mask(state)
    assert not (ymask[..., 1] & state.unconnected).any()
    np.testing.assert_array_equal(mask[:, :-1], ymask[..., 1])


def test_siren_policy_is_unchanged_by_connectivity_and_all_now_at_rho0_is_siren():
    """The siren policy instructs a connected vehicle exactly when the dynamics make an
    unconnected one yield, so it gives the same episodes at any rho; with rho = 0 no
    instruction reaches anybody and every policy is the siren benchmark."""
    keys = core.keys_from_seeds(range(30))
    base = core.make_params("paper")
    _, m1, _ = rollout(base, make_policy("siren"), core.sample(base, keys), seed=0)
    for rho in (0.0, 0.5):
        p = core.make_params("paper", rho=rho)
        _, m2, _ = rollout(p, make_policy("siren"), core.sample(p, keys), seed=0)
        for k in core.METRICS:
            np.testing.assert_array_equal(m1[k], m2[k], err_msg=f"rho {rho} {k}")
    p0 = core.make_params("paper", rho=0.0)
    _, m3, _ = rollout(p0, make_policy("all_now"), core.sample(p0, keys), seed=0)
    for k in core.METRICS:
        np.testing.assert_array_equal(m1[k], m3[k], err_msg=k)


def test_batch_equals_singles_with_partial_connectivity():
    params = core.make_params("realistic", rho=0.5)
    keys = core.keys_from_seeds(range(7, 12))
    batch = core.sample(params, keys)
    assert batch.unconnected.any()
    plans = [np.random.default_rng(i).random((400, params.K)) < 0.04 for i in range(5)]
    tb = _trajectory(params, batch, lambda t, s: np.stack([p[t] for p in plans]))
    for i in range(5):
        single = core.sample(params, keys[i : i + 1])
        ts = _trajectory(params, single, lambda t, s, i=i: plans[i][t][None])
        for t, st_b in enumerate(tb):
            _assert_same(ts[min(t, len(ts) - 1)], core.take(st_b, [i]), msg=f"row {i} t {t} ")


def test_step_accepts_instructions_to_unconnected_as_noops():
    params = core.make_params("paper")
    s = core.exact(params, {**SCEN, "connected": [False, False, False, False]})
    new, res = core.step(s, np.ones(s.x.shape, dtype=bool), params)
    # The EMV at x = 0 is far from every rear (> 25 m): nobody yields yet.
    assert not res.instructed.any() and not new.z.any()


# Evaluation at a rho -------------------------------------------------------------------------
def test_evaluate_with_overrides(tmp_path):
    from dqjl_marl.experiments import evaluate as ev

    out = tmp_path / "e"
    res = ev.evaluate("all_now", "smoke_grid", out=out, workers=1, shard_size=6,
                      progress=False, overrides={"rho": 0.5})
    meta = json.loads((out / "meta.json").read_text())
    assert meta["overrides"] == {"rho": 0.5} == res.summary["meta"]["overrides"]
    assert "rho=0.5" in (out / "summary.md").read_text().splitlines()[0]
    full = ev.evaluate("all_now", "smoke_grid", out=tmp_path / "f", workers=1, shard_size=6,
                       progress=False)
    assert full.summary["meta"]["overrides"] is None
    # The scenarios are the same; at rho = 0.5 fewer vehicles are told to yield at t = 0.
    a = {r["index"]: r for r in res.rows}
    b = {r["index"]: r for r in full.rows}
    assert sorted(a) == sorted(b) == list(range(12))
    assert all(a[i]["n_vehicles"] == b[i]["n_vehicles"] for i in a)
    assert any(a[i]["emv_passing_time"] != b[i]["emv_passing_time"] for i in a)
    # Resuming with other overrides is refused; the same ones compute nothing.
    for other in ({"rho": 0.2}, None):
        with pytest.raises(ConfigError, match="other settings"):
            ev.evaluate("all_now", "smoke_grid", out=out, workers=1, shard_size=6,
                        progress=False, overrides=other)
    again = ev.evaluate("all_now", "smoke_grid", out=out, workers=1, shard_size=6,
                        progress=False, overrides={"rho": 0.5})
    assert again.computed_shards == 0
    with pytest.raises(ConfigError, match="rho"):
        ev.evaluate("all_now", "smoke_grid", out=tmp_path / "g", workers=1, progress=False,
                    overrides={"rho": 2.0})


def test_cli_evaluate_set_rho(tmp_path):
    from typer.testing import CliRunner

    from dqjl_marl.cli import app

    out = tmp_path / "c"
    r = CliRunner().invoke(app, ["evaluate", "-p", "siren", "-s", "smoke_grid", "-o", str(out),
                                 "-w", "1", "--set", "rho=0.25", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "meta.json").read_text())["overrides"] == {"rho": 0.25}
    r = CliRunner().invoke(app, ["evaluate", "-p", "siren", "-s", "smoke_grid", "-o", str(out),
                                 "-w", "1", "--set", "rho", "--no-progress"])
    assert r.exit_code != 0 and "key=value" in r.output
