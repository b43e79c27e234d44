"""Road strip (rgb_array), human viewer, time-space diagrams and atomic PNG writing."""

from __future__ import annotations

import subprocess
import sys
import time

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from dqjl_marl import core
from dqjl_marl.envs import render
from dqjl_marl.policies import make_policy, rollout

VEHICLE_KEYS = (*render.VEHICLE_STATES, "emv")


def colours_in(img: np.ndarray) -> set[str]:
    """Names of the COLORS entries that appear in ``img``."""
    flat = np.unique(img.reshape(-1, 3), axis=0)
    present = {tuple(int(c) for c in px) for px in flat}
    return {name for name, rgb in render.COLORS.items() if rgb in present}


def pixel_count(img: np.ndarray, name: str) -> int:
    return int(np.all(img == np.array(render.COLORS[name], np.uint8), axis=-1).sum())


@pytest.fixture(scope="module")
def paper() -> core.Params:
    return core.make_params("paper")


@pytest.fixture(scope="module")
def scenario(paper):
    spec = {
        "x": [40.0, 60.0, 100.0, 30.0, 80.0],
        "lane": [0, 0, 0, 1, 1],
        "length": [5.0, 5.0, 5.0, 4.5, 4.5],
        "b_star": [3.5, 3.5, 3.5, 3.5, 3.5],
        "v_b": 5.0,
    }
    return core.exact(paper, spec)


def test_colour_legend_is_distinct():
    assert len(set(render.COLORS.values())) == len(render.COLORS)
    assert set(render.VEHICLE_STATES) <= set(render.COLORS)
    for rgb in render.COLORS.values():
        assert len(rgb) == 3 and all(0 <= c <= 255 for c in rgb)


@pytest.mark.parametrize(("width", "height"), [(800, 160), (400, 80), (1200, 240), (16, 16)])
def test_shape_and_dtype(paper, scenario, width, height):
    img = render.road_strip(scenario, paper, width=width, height=height)
    assert img.shape == (height, width, 3)
    assert img.dtype == np.uint8
    assert img.flags.writeable  # a fresh copy, not the cached background


def test_initial_picture(paper, scenario):
    img = render.road_strip(scenario, paper)
    present = colours_in(img)
    assert {"background", "road", "road_outside", "marking", "segment_bound", "emv"} <= present
    assert "driving" in present
    assert not {"reacting", "braking", "stopped", "crashed"} & present
    assert "time_bar" not in present  # t = 0


def test_vehicles_drawn_where_they_are(paper, scenario):
    geo = render.strip_geometry(paper)
    img = render.road_strip(scenario, paper)
    s = scenario
    for k in np.nonzero(s.real[0])[0]:
        mid = s.x[0, k] - s.length[0, k] / 2
        col = int(geo.column(mid))
        r0, r1 = geo.lane_rows[int(s.lane[0, k])]
        other = geo.lane_rows[1 - int(s.lane[0, k])]
        assert tuple(img[(r0 + r1) // 2, col]) == render.COLORS["driving"]
        assert tuple(img[(other[0] + other[1]) // 2, col]) != render.COLORS["driving"]
    # The EMV: lane 0, from -emv_length to 0.
    r0, r1 = geo.lane_rows[0]
    col = int(geo.column(-paper.emv_length / 2))
    assert tuple(img[(r0 + r1) // 2, col]) == render.COLORS["emv"]
    # Lane 0 above lane 1.
    assert geo.lane_rows[0][1] <= geo.lane_rows[1][0]


def test_every_state_colour_for_a_crafted_state(paper, scenario):
    s = scenario
    K = s.n_slots
    z = np.zeros((1, K), bool)
    z[0, 1:5] = True
    reaction = np.zeros((1, K), np.int32)
    reaction[0, 1] = 3  # reacting
    v = s.v.copy()
    v[0, 3] = 0.0  # stopped (held in lane 1)
    v[0, 4] = 0.0
    crashed = np.zeros((1, K), bool)
    crashed[0, 4] = True  # crashed wins over stopped
    crafted = s.replace(z=z, reaction=reaction, v=v, crashed=crashed)
    codes = render.vehicle_status(crafted)
    assert codes[:5].tolist() == [0, 1, 2, 3, 4]
    assert (codes[5:] == -1).all()  # padding
    img = render.road_strip(crafted, paper)
    assert set(VEHICLE_KEYS) <= colours_in(img)


def test_state_colours_appear_during_an_episode(paper):
    state = core.sample(paper, core.keys_from_seeds([0]), n=12, v_b=5.0)
    policy = make_policy("siren")
    policy.reset(state, paper)
    seen: set[str] = set()
    while not state.done.all():
        state, _ = core.step(state, policy(state, paper), paper)
        img = render.road_strip(state, paper)
        present = colours_in(img)
        # Each vehicle colour present belongs to a vehicle in that state.
        codes = render.vehicle_status(state)
        expected = {render.VEHICLE_STATES[c] for c in codes[codes >= 0]}
        assert present & set(render.VEHICLE_STATES) <= expected
        seen |= present
    assert {"driving", "reacting", "braking", "stopped", "emv", "time_bar"} <= seen
    if state.collided[0]:
        assert "crashed" in seen


def test_padding_and_departed_not_drawn(paper, scenario):
    s = scenario
    departed = s.departed.copy()
    departed[0, 2] = True
    gone = render.road_strip(s.replace(departed=departed), paper)
    real = s.real.copy()
    real[0, 2] = False
    without = render.road_strip(s.replace(real=real), paper)
    np.testing.assert_array_equal(gone, without)
    assert pixel_count(gone, "driving") < pixel_count(render.road_strip(s, paper), "driving")
    # Nothing real: no vehicle colour at all, only the EMV.
    empty = render.road_strip(s.replace(real=np.zeros_like(s.real)), paper)
    present = colours_in(empty)
    assert not set(render.VEHICLE_STATES) & present
    assert "emv" in present


def test_padding_garbage_is_ignored(paper, scenario):
    """Padding slots never show, whatever their arrays hold."""
    x = scenario.x.copy()
    x[0, 10] = 70.0
    length = scenario.length.copy()
    length[0, 10] = 5.0
    img = render.road_strip(scenario.replace(x=x, length=length), paper)
    np.testing.assert_array_equal(img, render.road_strip(scenario, paper))


@pytest.mark.parametrize("preset", core.PRESETS)
def test_every_preset(preset):
    params = core.make_params(preset)
    state = core.sample(params, core.keys_from_seeds([1, 2]), n=params.n_max, v_b=5.0)
    for row in (0, 1):
        img = render.road_strip(state, params, row=row)
        assert img.shape == (160, 800, 3)
        geo = render.strip_geometry(params)
        for k in np.nonzero(state.real[row])[0]:
            mid = state.x[row, k] - state.length[row, k] / 2
            r0, r1 = geo.lane_rows[int(state.lane[row, k])]
            assert tuple(img[(r0 + r1) // 2, int(geo.column(mid))]) == render.COLORS["driving"]
        # The segment bounds [0, L] lie inside the picture.
        assert 0 < geo.column(0.0) < geo.column(params.road_length) < 800


def test_bad_arguments(paper, scenario):
    with pytest.raises(ValueError, match="row"):
        render.road_strip(scenario, paper, row=1)
    with pytest.raises(ValueError, match="width"):
        render.road_strip(scenario, paper, width=4)


def test_fast(paper):
    state = core.sample(paper, core.keys_from_seeds([0]), n=20, v_b=5.0)
    render.road_strip(state, paper)
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        render.road_strip(state, paper)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 5e-3  # about 0.1 ms on a quiet machine


def test_human_viewer_headless(paper, scenario):
    viewer = render.HumanViewer()
    frame = render.road_strip(scenario, paper)
    viewer.show(frame)
    viewer.show(render.road_strip(scenario, paper, width=400, height=80))
    viewer.close()
    viewer.close()
    viewer.show(frame)  # reopens
    viewer.close()


def test_import_is_light():
    code = "import sys; import dqjl_marl.envs.render; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# Time-space diagrams ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recorded(paper):
    state = core.sample(paper, core.keys_from_seeds([0, 1, 2]), n=12, v_b=5.0)
    runs = {}
    for name in ("siren", "all_now", "none"):
        _, metrics, traj = rollout(paper, make_policy(name), state, seed=0, record=True)
        runs[name] = (traj, metrics)
    return runs


def test_time_space_diagram(paper, recorded, tmp_path):
    traj, metrics = recorded["siren"]
    arrays = traj.arrays()
    fig = render.time_space_diagram(arrays, paper, row=0, title="siren", metrics=metrics)
    ax0, ax1 = fig.axes
    assert "lane 0" in ax0.get_title() and "siren" in ax0.get_title()
    assert "lane 1" in ax1.get_title()
    # The EMV's trajectory is drawn in lane 0 up to the episode end.
    end = int(np.nonzero(arrays["done"][:, 0])[0][0])
    emv_lines = [ln for ln in ax0.get_lines() if ln.get_linewidth() > 2]
    assert len(emv_lines) == 1
    np.testing.assert_allclose(emv_lines[0].get_ydata(), arrays["emv_x"][: end + 1, 0])
    # Instruction markers: one per instruction given.
    n_marks = sum(
        len(ln.get_xdata()) for ax in (ax0, ax1) for ln in ax.get_lines() if ln.get_marker() == "v"
    )
    assert n_marks == int(arrays["instructed"][:, 0].sum()) > 0
    path = render.save_figure(fig, tmp_path / "ts.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) < 300_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ts.png"]  # no temporary left


def test_pulled_over_vehicle_continues_in_lane_1(paper, recorded):
    traj, _ = recorded["all_now"]
    arrays = traj.arrays()
    lane, act = arrays["lane"][:, 0], arrays["active"][:, 0]
    moved = np.nonzero(((lane == 0) & act).any(axis=0) & ((lane == 1) & act).any(axis=0))[0]
    assert moved.size  # all_now pulls lane-0 vehicles over
    fig = render.time_space_diagram(arrays, paper, row=0)
    k = int(moved[0])
    in1 = (lane[:, k] == 1) & act[:, k]
    x_k = arrays["x"][in1, 0, k]
    ax1 = fig.axes[1]
    found = any(
        np.isin(x_k, np.asarray(ln.get_ydata(), float)).all() and ln.get_marker() != "v"
        for ln in ax1.get_lines()
    )
    assert found


def test_accepts_trajectory_and_other_rows(paper, recorded):
    traj, metrics = recorded["none"]
    fig = render.time_space_diagram(traj, paper, row=2, metrics=metrics)
    assert len(fig.axes) == 2


def test_into_given_axes(paper, recorded):
    from matplotlib.figure import Figure

    fig = Figure()
    axes = fig.subplots(2, 1)
    got = render.time_space_diagram(recorded["siren"][0].arrays(), paper, ax_lanes=axes)
    assert got is fig


def test_time_space_grid(paper, recorded, tmp_path):
    names = ("siren", "all_now", "none")
    runs = [(name, recorded[name][0].arrays()) for name in names]
    metrics = [recorded[name][1] for name in names]
    path = tmp_path / "sub" / "grid.png"
    fig = render.time_space_grid(runs, paper, row=1, path=path, metrics=metrics)
    assert len(fig.axes) == 6
    assert path.read_bytes()[:4] == b"\x89PNG"
    assert [ax.get_title().split("\n")[0] for ax in fig.axes[:3]] == list(names)
    for j, (_, arrays) in enumerate(runs):  # each column spans its own episode
        end = arrays["time"][np.nonzero(arrays["done"][:, 1])[0][0]]
        assert fig.axes[j].get_xlim()[1] >= end


def test_diagram_bad_input(paper, recorded):
    arrays = recorded["siren"][0].arrays()
    with pytest.raises(ValueError, match="row"):
        render.time_space_diagram(arrays, paper, row=3)
    with pytest.raises(ValueError, match="missing"):
        render.time_space_diagram({"x": arrays["x"]}, paper)
    with pytest.raises(ValueError, match="empty"):
        render.time_space_grid([], paper)
    with pytest.raises(ValueError, match="metrics"):
        render.time_space_grid([("a", arrays)], paper, metrics=[None, None])


def test_save_figure_failure_keeps_old_file(paper, recorded, tmp_path, monkeypatch):
    path = tmp_path / "ts.png"
    path.write_bytes(b"old")
    fig = render.time_space_diagram(recorded["siren"][0].arrays(), paper)

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fig, "savefig", boom)
    with pytest.raises(RuntimeError):
        render.save_figure(fig, path)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ts.png"]
