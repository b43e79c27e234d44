"""Scenario generation (docs/model.md §2): random draws, spacing, exact scenarios and every bad
input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from dqjl_marl import core
from dqjl_marl.core import ScenarioError

PRESET_NAMES = core.PRESETS


def ks_uniform(u: np.ndarray) -> float:
    """Kolmogorov-Smirnov distance of ``u`` from U(0, 1)."""
    u = np.sort(u)
    n = u.size
    i = np.arange(1, n + 1)
    return float(max((i / n - u).max(), (u - (i - 1) / n).max()))


def lane_rows(state: core.State, row: int, lane: int) -> np.ndarray:
    """Slots of ``lane`` in batch row ``row``, front to back (the canonical order)."""
    return np.nonzero(state.real[row] & (state.lane[row] == lane))[0]


# Random draws ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big(paper):
    """20,000 training-distribution draws."""
    return core.sample(paper, core.keys_from_seeds(np.arange(20_000)))


def test_lengths_and_decelerations(big, paper):
    real = big.real
    ln, b = big.length[real], big.b_star[real]
    assert ln.min() >= 4.0 and ln.max() <= 5.5
    assert abs(ln.mean() - 4.75) < 0.01
    assert abs(ln.std() - 1.5 / math.sqrt(12)) < 0.01
    assert b.min() >= 1.0 and b.max() <= 6.0
    # N(3.5, 1) truncated to [1, 6] = 3.5 +- 2.5 sigma: mean 3.5, std sqrt(1 - 5 phi(2.5) / Z).
    phi = math.exp(-2.5**2 / 2) / math.sqrt(2 * math.pi)
    z = math.erf(2.5 / math.sqrt(2))
    assert abs(b.mean() - 3.5) < 0.01
    assert abs(b.std() - math.sqrt(1 - 5 * phi / z)) < 0.01
    # redrawn, not clipped: no mass piles up at the bounds
    assert np.mean(b < 1.05) < 0.002 and np.mean(b > 5.95) < 0.002


def test_initial_kinematics_and_padding(big):
    real = big.real
    np.testing.assert_array_equal(big.v[real], np.broadcast_to(big.v_b[:, None], real.shape)[real])
    assert not big.z.any() and not big.departed.any() and not big.crashed.any()
    assert (big.instructed_at == -1).all() and (big.reaction == 0).all()
    pad = ~real
    for name in ("x", "v", "length", "b_star", "lost"):
        assert (getattr(big, name)[pad] == 0).all(), name
    assert (big.lane[pad] == 0).all()
    # real slots come first
    n = big.real.sum(axis=1)
    np.testing.assert_array_equal(real, np.arange(big.n_slots)[None] < n[:, None])
    assert (big.t == 0).all() and (big.emv_x == 0).all()
    np.testing.assert_array_equal(big.emv_v, np.minimum(big.v_b, 10.0))
    assert np.isnan(big.clear_time).all() and np.isnan(big.emv_pass_time).all()


def test_training_distribution(big):
    n = big.real.sum(axis=1)
    assert n.min() == 4 and n.max() == 20
    counts = np.bincount(n, minlength=21)[4:]
    expected = n.size / 17
    assert np.all(np.abs(counts - expected) < 5 * math.sqrt(expected))
    vb = big.v_b
    assert vb.min() >= 2.0 and vb.max() <= 9.0
    assert ks_uniform((vb - 2.0) / 7.0) < 1.63 / math.sqrt(vb.size)


def test_lane_counts(big):
    n = big.real.sum(axis=1)
    n0 = (big.real & (big.lane == 0)).sum(axis=1)
    assert np.all((n0 == n // 2) | (n0 == (n + 1) // 2))
    odd = n % 2 == 1
    frac_floor = np.mean(n0[odd] == n[odd] // 2)
    assert abs(frac_floor - 0.5) < 0.02
    assert (n0 >= 1).all()


@pytest.mark.parametrize("n", [1, 2, 3])
def test_lane_counts_small_n(paper, n):
    s = core.sample(paper, core.keys_from_seeds(np.arange(4000)), n=n, v_b=5.0)
    n0 = (s.real & (s.lane == 0)).sum(axis=1)
    assert (n0 >= 1).all()
    if n == 1:
        assert (n0 == 1).all()
    elif n == 2:
        assert (n0 == 1).all()
    else:
        assert set(np.unique(n0)) == {1, 2}
        assert abs(np.mean(n0 == 1) - 0.5) < 0.04


def check_layout(state: core.State, params: core.Params) -> None:
    """Per lane: fronts <= L, upstream-most rear >= g0, every gap >= g0, slots front to back."""
    g0, L = params.initial_gap, params.road_length
    rear = state.x - state.length
    K = state.n_slots
    for lane in (0, 1):
        inl = state.real & (state.lane == lane)
        assert (state.x[inl] <= L + 1e-9).all()
        assert (rear[inl] >= g0 - 1e-9).all()
        # canonical slot order: the lane's slots are contiguous, x strictly decreasing
        nxt = np.zeros_like(inl)
        nxt[:, :-1] = inl[:, :-1] & inl[:, 1:]
        gap = np.zeros(state.x.shape)
        gap[:, :-1] = rear[:, :-1] - state.x[:, 1:]  # leader (slot k) rear - follower (k+1) front
        assert (gap[nxt] >= g0 - 1e-9).all()
    lane0 = state.real & (state.lane == 0)
    n0 = lane0.sum(axis=1)
    np.testing.assert_array_equal(lane0, np.arange(K)[None] < n0[:, None])


def test_layout_invariants_all_draws(big, paper):
    check_layout(big, paper)


@given(
    preset=st.sampled_from(PRESET_NAMES),
    seed=st.integers(0, 2**40),
    n=st.integers(1, 15),
    v_b=st.floats(0.5, 12.0),
)
def test_layout_property(preset, seed, n, v_b):
    params = core.make_params(preset)
    s = core.sample(params, core.keys_from_seeds(np.arange(seed, seed + 8)), n=n, v_b=v_b)
    check_layout(s, params)
    assert (s.real.sum(axis=1) == n).all()
    assert (s.v[s.real] == v_b).all()


def test_single_vehicle_position_uniform(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(5000)), n=1, v_b=5.0)
    rear = s.x[:, 0] - s.length[:, 0]
    free = paper.road_length - s.length[:, 0] - paper.initial_gap
    u = (rear - paper.initial_gap) / free
    assert u.min() >= 0 and u.max() <= 1
    assert ks_uniform(u) < 1.63 / math.sqrt(u.size)


def test_two_vehicle_layout_uniform(paper):
    """With m = 2 in a lane the three free pieces are Dirichlet(1, 1, 1): each has mean F/3."""
    s = core.sample(paper, core.keys_from_seeds(np.arange(6000)), n=4, v_b=5.0)
    g0, L = paper.initial_gap, paper.road_length
    for lane in (0, 1):
        inl = s.real & (s.lane == lane)
        rows = inl.sum(axis=1) == 2
        idx = np.nonzero(inl[rows])[1].reshape(-1, 2)
        r = np.arange(rows.sum())[:, None]
        x, ln = s.x[rows][r, idx], s.length[rows][r, idx]
        free = L - ln.sum(axis=1) - 2 * g0
        back = (x[:, 1] - ln[:, 1] - g0) / free
        mid = (x[:, 0] - ln[:, 0] - x[:, 1] - g0) / free
        front = (L - x[:, 0]) / free
        np.testing.assert_allclose(back + mid + front, 1.0, atol=1e-9)
        for piece in (back, mid, front):
            assert abs(piece.mean() - 1 / 3) < 0.02
            # Beta(1, 2): P(piece < 1/2) = 3/4
            assert abs(np.mean(piece < 0.5) - 0.75) < 0.03


def test_length_order_along_lane_is_random(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(5000)), n=12, v_b=5.0)
    # the front vehicle of lane 0 and the back one have the same length distribution
    first, last = s.length[:, 0], s.length[np.arange(5000), s.real.sum(1) - 1]
    assert abs(first.mean() - last.mean()) < 0.05


def test_infeasible_is_a_clear_error():
    params = core.make_params("paper", road_length=20.0)
    with pytest.raises(ScenarioError) as exc:
        core.sample(params, core.keys_from_seeds([0]), n=10, v_b=5.0)
    msg = str(exc.value)
    assert "n = 10" in msg and "L = 20" in msg and "lane 0" in msg


def test_infeasible_lane_1_named():
    params = core.make_params("paper", road_length=40.0)
    # n = 11: lane 0 gets 5 or 6; find a key where lane 1 is the overfull lane (6 x >= 6 m > 40)
    for seed in range(50):
        try:
            core.sample(params, core.keys_from_seeds([seed]), n=11, v_b=5.0)
        except ScenarioError as exc:
            assert "lane" in str(exc) and "n = 11" in str(exc)
            if "lane 1" in str(exc):
                return
    pytest.fail("no draw put the overfull lane in lane 1")


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"n": 0}, "n = 0"),
        ({"n": 21}, "n = 21"),
        ({"n": 3.5}, "integer"),
        ({"n": float("nan")}, "finite"),
        ({"v_b": 0.0}, "v_b"),
        ({"v_b": -1.0}, "v_b"),
        ({"v_b": float("nan")}, "v_b"),
        ({"n": 5, "spacing": 10.0}, "not both"),
        ({"spacing": 0.0}, "spacing"),
        ({"spacing": -3.0}, "spacing"),
    ],
)
def test_sample_bad_arguments(paper, kw, match):
    with pytest.raises(ScenarioError, match=match):
        core.sample(paper, core.keys_from_seeds([0, 1]), **kw)


def test_sample_empty_keys(paper):
    with pytest.raises(ScenarioError, match="empty"):
        core.sample(paper, np.zeros(0, dtype=np.uint64))


def test_spacing(paper):
    assert core.n_from_spacing(paper, 12.5) == 12
    assert core.n_from_spacing(paper, 10.0) == 15
    assert core.n_from_spacing(paper, 7.5) == 20
    np.testing.assert_array_equal(
        core.n_from_spacing(paper, np.array([8.33, 9.38, 11.54, 15.0, 18.75])), [18, 16, 13, 10, 8]
    )
    s = core.sample(paper, core.keys_from_seeds(np.arange(3)), spacing=12.5, v_b=5.0)
    assert (s.real.sum(axis=1) == 12).all()
    s = core.sample(paper, core.keys_from_seeds(np.arange(2)), spacing=np.array([10.0, 15.0]),
                    v_b=5.0)
    np.testing.assert_array_equal(s.real.sum(axis=1), [15, 10])


def test_per_row_n_and_v_b(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(3)), n=np.array([1, 7, 20]),
                    v_b=np.array([2.0, 5.0, 9.0]))
    np.testing.assert_array_equal(s.real.sum(axis=1), [1, 7, 20])
    np.testing.assert_array_equal(s.v_b, [2.0, 5.0, 9.0])
    np.testing.assert_array_equal(s.t_max, [375, 150, 84])


def test_same_key_same_scenario(paper):
    a = core.sample(paper, core.keys_from_seeds([3, 4, 5]), n=9, v_b=4.0)
    b = core.sample(paper, core.keys_from_seeds([5]), n=9, v_b=4.0)
    np.testing.assert_array_equal(a.x[2], b.x[0])
    np.testing.assert_array_equal(a.b_star[2], b.b_star[0])
    assert not np.array_equal(a.x[0], a.x[1])


# Exact scenarios ---------------------------------------------------------------------------


def test_exact_canonical_order(paper, helpers):
    spec = helpers.scenario(
        x=[20.0, 60.0, 40.0, 90.0, 30.0],
        lane=[1, 0, 0, 1, 0],
        length=[4.0, 4.5, 5.0, 5.5, 4.2],
        b_star=[1.5, 2.5, 3.5, 4.5, 5.5],
        v_b=6.0,
    )
    s = core.exact(paper, spec)
    assert s.batch_size == 1
    np.testing.assert_array_equal(s.x[0, :5], [60.0, 40.0, 30.0, 90.0, 20.0])
    np.testing.assert_array_equal(s.lane[0, :5], [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(s.length[0, :5], [4.5, 5.0, 4.2, 5.5, 4.0])
    np.testing.assert_array_equal(s.b_star[0, :5], [2.5, 3.5, 5.5, 4.5, 1.5])
    assert s.real[0].sum() == 5 and (s.x[0, 5:] == 0).all()
    assert (s.v[0, :5] == 6.0).all() and s.v_b[0] == 6.0
    assert s.emv_lead_rear[0] == 60.0 - 4.5 - 0.0 or s.emv_lead_rear[0] == 30.0 - 4.2
    assert s.emv_lead_rear[0] == pytest.approx(30.0 - 4.2)


def test_exact_list_and_keys(paper, helpers):
    specs = [helpers.scenario([10.0], [0]), helpers.scenario([50.0, 20.0], [0, 1], v_b=3.0)]
    s = core.exact(paper, specs, keys=core.keys_from_seeds([7, 8]))
    assert s.batch_size == 2
    np.testing.assert_array_equal(s.real.sum(axis=1), [1, 2])
    np.testing.assert_array_equal(s.key, core.keys_from_seeds([7, 8]))
    default = core.exact(paper, specs)
    np.testing.assert_array_equal(default.key, core.keys_from_seeds([0, 1]))
    with pytest.raises(ScenarioError, match="keys"):
        core.exact(paper, specs, keys=core.keys_from_seeds([1]))
    with pytest.raises(ScenarioError, match="no scenarios"):
        core.exact(paper, [])


def test_to_exact_round_trip(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(5)), n=13, v_b=4.5)
    specs = [core.to_exact(s, i) for i in range(5)]
    e = core.exact(paper, specs, keys=s.key)
    for name in core.state.FIELDS:
        np.testing.assert_array_equal(getattr(e, name), getattr(s, name), err_msg=name)


@pytest.mark.parametrize("fmt", ["yaml", "json", "yaml_list", "json_wrapped"])
def test_load_scenarios_files(paper, helpers, tmp_path, fmt):
    one = helpers.scenario([30.0, 20.0], [0, 1], v_b=4.0)
    two = helpers.scenario([70.0], [0], v_b=6.0)
    if fmt == "yaml":
        path = tmp_path / "s.yaml"
        path.write_text(yaml.safe_dump(one))
        expect = [one]
    elif fmt == "json":
        path = tmp_path / "s.json"
        path.write_text(json.dumps([one, two]))
        expect = [one, two]
    elif fmt == "yaml_list":
        path = tmp_path / "s.yml"
        path.write_text(yaml.safe_dump([one, two]))
        expect = [one, two]
    else:
        path = tmp_path / "s.json"
        path.write_text(json.dumps({"scenarios": [two]}))
        expect = [two]
    got = core.load_scenarios(path)
    assert got == expect
    s = core.exact(paper, got)
    assert s.batch_size == len(expect)


def test_load_scenarios_bad_files(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        core.load_scenarios(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ScenarioError, match="cannot be parsed"):
        core.load_scenarios(bad)
    bad = tmp_path / "bad.yaml"
    bad.write_text("x: [1, 2\n")
    with pytest.raises(ScenarioError, match="cannot be parsed"):
        core.load_scenarios(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ScenarioError, match="must hold"):
        core.load_scenarios(empty)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("5\n")
    with pytest.raises(ScenarioError, match="must hold"):
        core.load_scenarios(scalar)


def _good() -> dict:
    return {"x": [30.0, 20.0], "lane": [0, 1], "length": [5.0, 4.0], "b_star": [3.0, 2.0],
            "v_b": 5.0}


BAD_EXACT = [
    ("missing", lambda s: s.pop("b_star"), "missing.*b_star"),
    ("unknown", lambda s: s.update(speed=3.0), "unknown.*speed"),
    ("length mismatch", lambda s: s.update(lane=[0]), "'lane' has 1 entries"),
    ("b_star mismatch", lambda s: s.update(b_star=[3.0, 2.0, 1.0]), "'b_star' has 3"),
    ("nan x", lambda s: s.update(x=[float("nan"), 20.0]), "'x' has a NaN"),
    ("inf length", lambda s: s.update(length=[5.0, float("inf")]), "'length' has a NaN"),
    ("nan v_b", lambda s: s.update(v_b=float("nan")), "'v_b'"),
    ("negative x", lambda s: s.update(x=[-1.0, 20.0]), "'x'"),
    ("negative length", lambda s: s.update(length=[-5.0, 4.0]), "'length'"),
    ("zero b_star", lambda s: s.update(b_star=[0.0, 2.0]), "'b_star'"),
    ("negative v_b", lambda s: s.update(v_b=-2.0), "'v_b'"),
    ("zero v_b", lambda s: s.update(v_b=0), "'v_b'"),
    ("lane 2", lambda s: s.update(lane=[0, 2]), "'lane'"),
    ("lane -1", lambda s: s.update(lane=[-1, 1]), "'lane'"),
    ("lane 0.5", lambda s: s.update(lane=[0.5, 1]), "'lane'"),
    ("past L", lambda s: s.update(x=[150.5, 20.0]), "segment"),
    ("rear before 0", lambda s: s.update(x=[30.0, 3.0]), "segment"),
    ("overlap", lambda s: s.update(x=[30.0, 27.0], lane=[0, 0]), "overlap"),
    ("gap below d", lambda s: s.update(x=[30.0, 24.9], lane=[1, 1]), "overlap"),
    ("x string", lambda s: s.update(x="30, 20"), "'x' must be a list"),
    ("x scalar", lambda s: s.update(x=30.0), "'x' must be a list"),
    ("x none", lambda s: s.update(x=None), "'x' must be a list"),
    ("x words", lambda s: s.update(x=["a", "b"]), "'x' must be a list"),
    ("v_b string", lambda s: s.update(v_b="5"), "'v_b'"),
    ("v_b bool", lambda s: s.update(v_b=True), "'v_b'"),
    ("v_b list", lambda s: s.update(v_b=[5.0]), "'v_b'"),
    ("empty", lambda s: s.update(x=[], lane=[], length=[], b_star=[]), "0 vehicles"),
    ("too many", lambda s: s.update(x=[7.0 * i + 6 for i in range(21)], lane=[0] * 21,
                                    length=[5.0] * 21, b_star=[3.0] * 21), "21 vehicles"),
]


@pytest.mark.parametrize("name, edit, match", BAD_EXACT, ids=[b[0] for b in BAD_EXACT])
def test_exact_bad_input(paper, name, edit, match):
    spec = _good()
    edit(spec)
    with pytest.raises(ScenarioError, match=match) as exc:
        core.exact(paper, [_good(), spec])
    assert "scenario 1" in str(exc.value)


def test_exact_not_a_mapping(paper):
    with pytest.raises(ScenarioError, match="mapping"):
        core.exact(paper, [[1, 2, 3]])


def test_exact_gap_exactly_d_is_feasible(paper):
    # follower front + d == leader rear: not a collision (the rule is a strict >)
    spec = {"x": [30.0, 24.8], "lane": [1, 1], "length": [5.0, 5.0], "b_star": [3.0, 3.0],
            "v_b": 5.0}
    spec["x"][1] = 30.0 - 5.0 - paper.safety_gap
    s = core.exact(paper, spec)
    assert s.real.sum() == 2
    # a vehicle may touch both ends of the segment
    core.exact(paper, {"x": [150.0, 5.0], "lane": [0, 0], "length": [5.0, 5.0],
                       "b_star": [3.0, 3.0], "v_b": 5.0})


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)
