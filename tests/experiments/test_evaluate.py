"""Suites, the evaluation runner (resume, outputs, errors) and compare (issue 4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dqjl_marl.cli import app
from dqjl_marl.config import ConfigError
from dqjl_marl.core import METRICS
from dqjl_marl.experiments import evaluate as ev
from dqjl_marl.experiments.compare import compare
from dqjl_marl.experiments.suites import load_suite


def test_paper_grid_matches_the_issue():
    s = load_suite("paper_grid")
    cells = s.cells()
    assert sorted({c["n"] for c in cells}) == [8, 10, 12, 13, 15, 16, 18, 20]
    assert sorted({c["v_b"] for c in cells}) == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    assert s.scenarios_per_cell >= 30 and len(s) == 56 * s.scenarios_per_cell
    assert len(load_suite("train_dist")) == 2000


@pytest.mark.parametrize("name", ["paper_grid", "train_dist", "smoke_grid"])
def test_suites_are_reproducible(name):
    a, b = load_suite(name), load_suite(name)
    idx = sorted({0, 3, 7, len(a) - 2, len(a) - 1})
    sa, sb = a.build(idx), b.build(idx)
    for f in ("x", "lane", "length", "b_star", "v_b", "key"):
        np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f))
    # A subset (a shard) is the same as the rows of the full build.
    full = a.build()
    np.testing.assert_array_equal(full.x[idx], sa.x)
    assert a.items() == b.items()


def test_bad_suite_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ndescription: x\npreset: paper\nseed: 1\nscenarios_per_cell: 0\n"
                   "spacing: null\nn: null\nv_b: null\n")
    with pytest.raises(ConfigError, match="scenarios_per_cell"):
        load_suite(bad)
    extra = tmp_path / "extra.yaml"
    extra.write_text(bad.read_text().replace("scenarios_per_cell: 0", "scenarios_per_cell: 2")
                     + "colour: red\n")
    with pytest.raises(ConfigError, match="colour"):
        load_suite(extra)


def test_evaluate_outputs(tmp_path):
    res = ev.evaluate("safe_sequential", "smoke_grid", out=tmp_path / "e", workers=1,
                      shard_size=5, progress=False)
    rows = ev.read_episodes(tmp_path / "e" / "episodes.csv")
    assert [r["index"] for r in rows] == list(range(12))
    assert set(METRICS) <= set(rows[0])
    assert {"cell", "seed", "cell_n", "cell_spacing", "cell_v_b", "policy"} <= set(rows[0])
    summ = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert summ["overall"]["collided"]["mean"] == 0.0
    assert len(summ["cells"]) == 4
    assert "emv_reduction_vs_siren" in summ["overall"]
    assert (tmp_path / "e" / "summary.md").read_text().count("\n| ") >= 6
    assert res.summary["overall"]["n"] == 12


def test_evaluate_resume_skips_finished_shards(tmp_path):
    out = tmp_path / "r"
    calls: list[list[int]] = []

    def counting(*args):
        calls.append(list(args[4]))
        if len(calls) == 2:
            raise KeyboardInterrupt  # interrupted during the second shard
        return ev.run_shard(*args)

    with pytest.raises(KeyboardInterrupt):
        ev.evaluate("siren", "smoke_grid", out=out, workers=1, shard_size=4, progress=False,
                    shard_runner=counting)
    first = ev.read_episodes(out / "episodes.csv")
    assert [r["index"] for r in first] == [0, 1, 2, 3]
    # A torn line at the end (crash inside a write) is dropped on resume.
    with open(out / "episodes.csv", "a") as fh:
        fh.write("4,1,400004,15")
    calls.clear()
    res = ev.evaluate("siren", "smoke_grid", out=out, workers=1, shard_size=4, progress=False,
                      shard_runner=lambda *a: calls.append(list(a[4])) or ev.run_shard(*a))
    assert calls == [[4, 5, 6, 7], [8, 9, 10, 11]]
    rows = ev.read_episodes(out / "episodes.csv")
    assert [r["index"] for r in rows] == list(range(12))
    assert repr(rows[:4]) == repr(first)  # (NaN != NaN)
    assert res.computed_shards == 2
    # Nothing left: a third call computes nothing.
    calls.clear()
    ev.evaluate("siren", "smoke_grid", out=out, workers=1, shard_size=4, progress=False,
                shard_runner=lambda *a: calls.append(1) or ev.run_shard(*a))
    assert calls == []
    # Other settings in the same folder are refused.
    with pytest.raises(ConfigError, match="other settings"):
        ev.evaluate("none", "smoke_grid", out=out, workers=1, shard_size=4, progress=False)


def test_evaluate_in_worker_processes_matches_in_process(tmp_path):
    a = ev.evaluate("siren", "smoke_grid", out=tmp_path / "a", workers=2, shard_size=6,
                    progress=False)
    b = ev.evaluate("siren", "smoke_grid", out=tmp_path / "b", workers=1, shard_size=6,
                    progress=False)
    assert repr(a.rows) == repr(b.rows)  # (NaN != NaN)


def test_unknown_policy_and_options():
    with pytest.raises(ConfigError, match="unknown policy 'nope'"):
        ev.build_policy("nope")
    with pytest.raises(ConfigError, match="bad options"):
        ev.build_policy("siren:colour=3")
    assert ev.build_policy("planner:n_samples=2,horizon=3").n_samples == 2


def test_cli_errors_exit_2(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["evaluate", "--policy", "nope", "--suite", "smoke_grid",
                            "--out", str(tmp_path / "x"), "--no-progress"])
    assert r.exit_code == 2
    assert "unknown policy" in r.output
    r = runner.invoke(app, ["evaluate", "--policy", "none", "--suite", "nosuchsuite",
                            "--out", str(tmp_path / "y"), "--no-progress"])
    assert r.exit_code == 2
    assert "unknown suite" in r.output


def test_cli_evaluate_and_compare(tmp_path):
    runner = CliRunner()
    for p in ("none", "siren", "safe_sequential"):
        r = runner.invoke(app, ["evaluate", "-p", p, "-s", "smoke_grid", "-o",
                                str(tmp_path / p), "-w", "1", "--no-progress"])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["compare", "-r", str(tmp_path / "none"), "-r",
                            str(tmp_path / "siren"), "-r", str(tmp_path / "safe_sequential"),
                            "-o", str(tmp_path / "cmp")])
    assert r.exit_code == 0, r.output
    for f in ("compare.md", "compare.csv", "cells.csv", "heatmap_emv_passing_time.png",
              "heatmap_reduction.png", "passing_time_distribution.png", "time_space.png"):
        assert (tmp_path / "cmp" / f).is_file(), f
    assert "safe_sequential" in (tmp_path / "cmp" / "compare.md").read_text()


def test_compare_refuses_mismatched_suites(tmp_path):
    ev.evaluate("none", "smoke_grid", out=tmp_path / "a", workers=1, progress=False)
    ev.evaluate("none", "smoke_grid", out=tmp_path / "b", workers=1, progress=False,
                indices=[0, 1], preset="realistic")
    with pytest.raises(ConfigError, match="different suites"):
        compare([tmp_path / "a", tmp_path / "b"], tmp_path / "c", figures=False)
    runner = CliRunner()
    r = runner.invoke(app, ["compare", "-r", str(tmp_path / "a"), "-r", str(tmp_path / "b"),
                            "-o", str(tmp_path / "c")])
    assert r.exit_code == 2


def test_table_row_reports_the_share_of_episodes_in_which_the_emv_passes():
    # The passing time's mean covers only the episodes in which the EMV gets through; the
    # table says how many that is (siren on `realistic` passes in under half of them).
    from dqjl_marl.experiments.evaluate import TABLE_HEADER, TABLE_SEPARATOR, _stats, table_row

    rows = [{"index": i, "emv_passing_time": t, "clear_time": 1.0, "collided": 0.0,
             "vehicle_delay": 0.0, "return": -1.0, "n_instructed": 0}
            for i, t in enumerate([20.0, float("nan"), 22.0, float("nan")])]
    row = table_row("x", _stats(rows, None))
    assert row.split("|")[3].strip() == "21.00 ± 12.71"
    assert row.split("|")[4].strip() == "50.0"
    assert len(TABLE_HEADER.split("|")) == len(row.split("|")) == len(TABLE_SEPARATOR.split("|"))
