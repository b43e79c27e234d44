"""Scenario suites: reproducible, seeded, strict files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from dqjl_marl import core
from dqjl_marl.config import ConfigError
from dqjl_marl.experiments.suites import batch_state, load_suite, suite_path


def test_paper_grid():
    suite = load_suite("paper_grid")
    cells = suite.cells()
    assert len(cells) == 56 and len(suite) == 56 * 30
    ns = sorted({c["n"] for c in cells}, reverse=True)
    assert ns == [20, 18, 16, 15, 13, 12, 10, 8]
    assert sorted({c["v_b"] for c in cells}) == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    items = suite.items()
    assert len(items) == 1680
    assert [it["index"] for it in items] == list(range(1680))
    assert all(it["seed"] == 100000 + it["index"] for it in items)
    assert all(it["cell"] == it["index"] // 30 for it in items)
    for it in items[::97]:
        c = cells[it["cell"]]
        assert (it["n"], it["spacing"], it["v_b"]) == (c["n"], c["spacing"], c["v_b"])
    assert suite.params() == core.make_params("paper")


def test_build_reproducible_and_matches_items():
    suite = load_suite("smoke_grid")
    assert len(suite) == 12
    a, b = suite.build(), batch_state(suite)
    for f in core.state.FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    items = suite.items()
    np.testing.assert_array_equal(a.real.sum(axis=1), [it["n"] for it in items])
    np.testing.assert_array_equal(a.v_b, [it["v_b"] for it in items])
    np.testing.assert_array_equal(a.key, core.keys_from_seeds([it["seed"] for it in items]))
    # any subset rebuilds on its own, identical to the full build
    sub = suite.build([7, 2])
    np.testing.assert_array_equal(sub.x, a.x[[7, 2]])
    with pytest.raises(ConfigError, match="12 scenarios"):
        suite.build([12])
    with pytest.raises(ConfigError, match="12 scenarios"):
        suite.build([-1])


def test_distribution_suites():
    for name, n in (("train_dist", 2000), ("heldout", 500)):
        suite = load_suite(name)
        assert not suite.is_grid and len(suite) == n
        assert suite.cells() == [{"n": None, "spacing": None, "v_b": None}]
    s = load_suite("heldout").build(np.arange(50))
    p = core.make_params("paper")
    assert (s.real.sum(1) >= p.n_min).all() and (s.real.sum(1) <= p.n_max).all()
    again = load_suite("heldout").build(np.arange(50))
    np.testing.assert_array_equal(s.x, again.x)


def _write(tmp_path, **edit):
    data = yaml.safe_load(suite_path("smoke_grid").read_text())
    for k, v in edit.items():
        if v is ...:
            data.pop(k)
        else:
            data[k] = v
    path = tmp_path / "suite.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_suite_from_path_with_n_grid(tmp_path):
    path = _write(tmp_path, spacing=None, n=[4, 6], v_b=[5.0])
    suite = load_suite(path)
    assert [c["n"] for c in suite.cells()] == [4, 6]
    assert suite.cells()[0]["spacing"] == pytest.approx(150 / 4)
    assert (suite.build().real.sum(1) == [4, 4, 4, 6, 6, 6]).all()


@pytest.mark.parametrize(
    "edit, match",
    [
        ({"bogus": 1}, "unknown config key.*bogus"),
        ({"seed": ...}, "missing config key.*seed"),
        ({"seed": "x"}, "'seed'"),
        ({"scenarios_per_cell": 0}, "scenarios_per_cell"),
        ({"n": [4]}, "spacing or n"),
        ({"v_b": None}, "a grid needs"),
        ({"spacing": [10.0, -1.0]}, "spacing"),
        ({"v_b": []}, "v_b"),
        ({"preset": "nope"}, "unknown scenario preset"),
        ({"spacing": [3.0]}, "n = 50"),
        ({"spacing": None, "n": [0], "v_b": [5.0]}, r"n = \(0,\) must be"),
        ({"spacing": None, "n": [4, 21], "v_b": [5.0]}, "n = 21"),
    ],
)
def test_bad_suite_file(tmp_path, edit, match):
    path = _write(tmp_path, **edit)
    with pytest.raises(ConfigError, match=match):
        load_suite(path)


def test_unknown_suite_name():
    with pytest.raises(ConfigError, match=r"unknown suite 'nope'.*paper_grid"):
        load_suite("nope")
