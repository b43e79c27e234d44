"""SUMO harness acceptance tests (docs/model.md §11) with SUMO from the pip packages, a few
episodes each."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumo")

from dqjl_marl import core
from dqjl_marl.policies import make_policy, rollout
from dqjl_marl.sumo import harness, network, systems

PARAMS = core.make_params("paper")


def _exact(x, lane, v_b=5.0, length=None, b_star=None):
    n = len(x)
    return core.exact(PARAMS, {
        "x": list(x), "lane": list(lane), "length": length or [4.5] * n,
        "b_star": b_star or [3.5] * n, "v_b": v_b,
    }, keys=core.keys_from_seeds([7]))


def test_network_builds_with_lane_mapping(tmp_path):
    import sumolib

    spec = network.NetSpec(PARAMS.road_length)
    net_path = network.build_network(spec, cache=tmp_path)
    assert net_path.is_file()
    assert network.build_network(spec, cache=tmp_path) == net_path  # cached
    net = sumolib.net.readNet(str(net_path))
    study = net.getEdge(network.STUDY)
    assert [ln.getLength() for ln in study.getLanes()] == [PARAMS.road_length] * 2
    assert net.getEdge(network.APPROACH).getLength() == spec.approach_length
    assert network.SUMO_LANE == (1, 0)  # model lane 0 (EMV lane) is the leftmost SUMO lane
    other = network.build_network(network.NetSpec(100.0), cache=tmp_path)
    assert other != net_path  # rebuilt when the parameters change
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".build-")]


def test_free_vehicles_are_where_the_core_says():
    """Lane leaders that are not yielding drive at v_b: after 3 s they are within 1 cm of the
    core's positions (the followers may differ: SUMO's Krauss model keeps a safe headway)."""
    state = _exact([120.0, 60.0, 90.0], [0, 0, 1], v_b=4.0)
    res = harness.run_episode(state, PARAMS, systems.make_system("none"), record=True)
    _fs, _m, traj = rollout(PARAMS, make_policy("none"), state, record=True)
    steps = round(3.0 / PARAMS.dt)
    sumo_x = res.trajectory["x"][steps - 1]  # state after `steps` steps
    core_x = traj.arrays()["x"][steps][0]
    leaders = [0, 2]  # slot order: lane 0 front to back (x=120, 60), then lane 1 (x=90)
    np.testing.assert_allclose(sumo_x[leaders], core_x[leaders], atol=0.01)
    np.testing.assert_allclose(sumo_x[leaders], state.x[0, leaders] + 4.0 * 3.0, atol=0.01)


@pytest.mark.parametrize("name", systems.SYSTEMS)
def test_each_system_completes_an_episode(name):
    state = core.sample(PARAMS, core.keys_from_seeds([3]), n=10, v_b=5.0)
    res = harness.run_episode(state, PARAMS, systems.make_system(name, "all_now"))
    m = res.metrics
    assert m["terminated"] and math.isfinite(m["emv_passing_time"])
    assert m["emv_passing_time"] >= PARAMS.road_length / PARAMS.emv_max_speed
    assert set(core.METRICS) & set(m) >= {"clear_time", "emv_passing_time", "collided",
                                         "n_instructed", "vehicle_delay"}
    assert res.info["sumo_version"] and res.info["sumo_seed"] >= 0
    if name == "none":
        assert m["n_instructed"] == 0
    if name in systems.RL_SYSTEMS:  # all_now: everybody at t = 0, EMV lane parked off the road
        assert m["n_instructed"] == 10 and (res.instructed_at[:10] == 0).all()
        n_lane0 = int(((state.lane[0] == 0) & state.real[0]).sum())
        assert m["n_parked"] == n_lane0 and not m["collided"]


def test_emv_alone_passes_as_in_the_core():
    """One curb-lane vehicle far ahead: the EMV accelerates from v_b to 10 m/s like the core's."""
    state = _exact([148.0], [1], v_b=5.0)
    res = harness.run_episode(state, PARAMS, systems.make_system("none"))
    _f, m, _ = rollout(PARAMS, make_policy("none"), state)
    core_t = float(m["emv_passing_time"][0])
    assert abs(res.metrics["emv_passing_time"] - core_t) < 0.3
    assert PARAMS.road_length / 10.0 < res.metrics["emv_passing_time"] < core_t + 0.3
    assert res.metrics["clear_time"] == pytest.approx(PARAMS.dt)


def test_siren_instructs_at_the_right_distance():
    state = core.sample(PARAMS, core.keys_from_seeds([11]), n=12, v_b=5.0)
    res = harness.run_episode(state, PARAMS, systems.make_system("siren"), record=True)
    tr = res.trajectory
    x_at = lambda t: state.x[0] if t == 0 else tr["x"][t - 1]  # noqa: E731
    emv_at = lambda t: 0.0 if t == 0 else tr["emv_x"][t - 1]  # noqa: E731
    length, rs = state.length[0], PARAMS.siren_range
    told = np.nonzero(res.instructed_at >= 0)[0]
    assert told.size >= 3
    for k in told:
        t = int(res.instructed_at[k])
        gap = x_at(t)[k] - length[k] - emv_at(t)
        assert gap <= rs + 1e-9 and x_at(t)[k] > emv_at(t)
        if t > 0:
            assert x_at(t - 1)[k] - length[k] - emv_at(t - 1) > rs - 1e-9


def test_reaction_draws_match_the_core():
    """Same episode key: SUMO's yields start braking after the core's reaction draws."""
    state = core.sample(PARAMS, core.keys_from_seeds([5]), n=8, v_b=6.0)
    res = harness.run_episode(state, PARAMS, systems.make_system("rl_replay", "all_now"),
                              record=True)
    draws = core.rng.geometric(state.key[0], core.rng.REACTION, 0, np.arange(8),
                               PARAMS.reaction_p)
    v = res.trajectory["v"]  # v[t - 1]: speed after t steps
    lane = state.lane[0, :8]
    leaders = [int(np.nonzero(lane == y)[0][0]) for y in (0, 1)]  # nobody ahead of them
    for k in leaders:
        r = int(draws[k])  # instructed at step 0: coasts in steps 0..r-1, brakes from step r
        assert v[r - 1, k] == pytest.approx(6.0, abs=1e-6)
        assert v[r, k] < 6.0 - 1.0 * PARAMS.dt


def test_missing_binary_gives_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(network, "sumo_home", lambda: tmp_path)
    with pytest.raises(network.SumoNotAvailable, match="not found"):
        network.sumo_binary("sumo")
    monkeypatch.setenv("DQJL_SUMO_CACHE", str(tmp_path / "cache"))
    state = _exact([100.0], [0])
    with pytest.raises(network.SumoNotAvailable, match="netconvert"):
        harness.run_episode(state, PARAMS, systems.make_system("none"), sess=harness.Session())


def test_traci_backend_runs_an_episode():
    state = _exact([100.0, 40.0], [0, 1])
    with harness.Session("traci") as sess:
        res_t = harness.run_episode(state, PARAMS, systems.make_system("siren"),
                                    harness.SumoConfig(backend="traci"), sess=sess)
        res_t2 = harness.run_episode(state, PARAMS, systems.make_system("siren"),
                                     harness.SumoConfig(backend="traci"), sess=sess)  # load()
    res_l = harness.run_episode(state, PARAMS, systems.make_system("siren"))
    assert res_t.metrics["emv_passing_time"] == pytest.approx(res_l.metrics["emv_passing_time"])
    assert res_t2.metrics == res_t.metrics


def test_bad_inputs_are_clear_errors():
    with pytest.raises(ValueError, match="unknown SUMO system"):
        systems.make_system("sirens")
    with pytest.raises(ValueError, match="neither a registered policy"):
        systems.make_system("rl_replay", "no_such_policy")
    with pytest.raises(ValueError, match="backend"):
        harness.SumoConfig(backend="sumo-gui")
    with pytest.raises(ValueError, match="batch of 1"):
        harness.run_episode(core.sample(PARAMS, core.keys_from_seeds([1, 2]), n=4, v_b=5.0),
                            PARAMS, systems.make_system("none"))


def test_study_survives_killed_hung_and_failing_episodes_and_resumes(tmp_path):
    from dqjl_marl.experiments.sensitivity import StudySpec, read_rows, run_study

    spec = StudySpec(suite="smoke_grid", systems=("none", "siren"), policy=None,
                     indices=(0, 1, 2, 3))
    faults = {"0:none": "kill", "1:siren": "raise", "2:none": "hang"}
    out = tmp_path / "study"
    path = run_study(spec, out, workers=2, timeout_s=3.0, faults=faults, progress=False)
    rows = read_rows(path)
    assert len(rows) == 8
    status = {(int(r["index"]), r["system"]): r for r in rows}
    for key, why in (((0, "none"), "died"), ((1, "siren"), "injected"), ((2, "none"), "timeout")):
        assert status[key]["status"] == "failed" and status[key]["attempts"] == "2"
        assert why in status[key]["error"]
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 5 and all(math.isfinite(float(r["emv_passing_time"])) for r in ok)
    for name in ("summary.json", "summary.md", "sensitivity.png", "heatmap.png", "cells.csv",
                 "mdp_vs_sumo.csv"):
        assert (out / name).is_file()
    # Resume: a partial last line is repaired, nothing already done runs again.
    with path.open("a") as fh:
        fh.write("3,1,400003,partial")
    run_study(spec, out, workers=1, progress=False, summarize_after=False)
    with path.open(newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 8


def test_a_bad_policy_stops_the_study_before_it_writes(tmp_path):
    from dqjl_marl.config import ConfigError
    from dqjl_marl.experiments.sensitivity import StudySpec, run_study

    spec = StudySpec(suite="smoke_grid", systems=("siren", "rl_closed_loop"),
                     policy=str(tmp_path / "no_such_run"), indices=(0,))
    with pytest.raises(ConfigError, match=r"unknown policy .*no_such_run.*trained run"):
        run_study(spec, tmp_path / "study", workers=1, progress=False)
    assert not (tmp_path / "study").exists()


def test_sumo_is_imported_lazily():
    import subprocess
    import sys

    code = ("import sys, dqjl_marl.sumo.systems, dqjl_marl.experiments.sensitivity; "
            "print(sorted(m for m in ('traci', 'libsumo', 'sumolib', 'sumo', 'torch') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_workers_dying_at_start_stop_the_study(tmp_path):
    from dqjl_marl.experiments.sensitivity import StudySpec, run_study

    spec = StudySpec(suite="smoke_grid", systems=("none",), policy=None, indices=(0,))
    with pytest.raises(RuntimeError, match="died while starting"):
        run_study(spec, tmp_path / "s", workers=1, faults={"startup": "kill"}, progress=False)


def test_live_state_reports_the_remaining_reaction_as_the_core_counts_it():
    """The live state a closed-loop controller sees carries the core's reaction counter
    (``brake_from - t`` while a yield reacts, 0 once it brakes): the planner's
    ``belief=reported`` reads it. Before, every yield looked as if it had reacted already."""
    state = core.sample(PARAMS, core.keys_from_seeds([5]), n=8, v_b=6.0)
    draws = core.rng.geometric(state.key[0], core.rng.REACTION, 0, np.arange(8),
                               PARAMS.reaction_p)
    seen = []

    class Recorder(harness.Controller):
        needs_state = True

        def instruct(self, t, live, params):
            seen.append(live.reaction[0, :8].copy())
            return np.full(params.max_vehicles, t == 0)

    harness.run_episode(state, PARAMS, Recorder())
    assert (seen[0] == 0).all()  # step 0: nobody instructed yet
    for t in range(1, 6):  # instructed at step 0: the core's counter at the start of step t
        np.testing.assert_array_equal(seen[t], np.maximum(draws - t, 0))
