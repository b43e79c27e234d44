"""``scripts/learning_report.py bound``: the free-road and one-vehicle bounds against siren's
evaluation folder."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from dqjl_marl import core
from dqjl_marl.experiments import evaluate as ev
from dqjl_marl.experiments.compare import load_evaluation
from dqjl_marl.suites import load_suite

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "learning_report.py"


def _run(*args: Path | str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "bound", *map(str, args)],
                          capture_output=True, text=True)


def test_bound_reports_siren_and_the_share_of_another_policy(tmp_path):
    for p in ("siren", "safe_sequential", "none"):
        ev.evaluate(p, "smoke_grid", out=tmp_path / p, workers=1, progress=False)
    ev.evaluate("none", "smoke_grid", out=tmp_path / "none_real", workers=1, progress=False,
                preset="realistic")
    res = _run(tmp_path / "siren", tmp_path / "safe_sequential", "--none", tmp_path / "none")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert "the EMV alone on the segment is" in lines[0] and "12 scenarios" in lines[0]
    assert any(line.strip().startswith("v_b = ") for line in lines)
    assert "of the possible saving" in lines[-3] and "the one-vehicle bound" in lines[-3]
    assert lines[-2].strip().startswith("per v_b [m/s] vs siren: 3: ")
    # the one-vehicle bound: tighter than the free road, and the reduction of the core function
    # on the suite's scenarios against siren's passing times
    free_red = float(re.search(r"is ([-\d.]+) ±", lines[0]).group(1))
    assert lines[1].strip().startswith("the one-vehicle bound")
    one_red = float(re.search(r"samples\): ([-\d.]+) ±", lines[1]).group(1))
    suite = load_suite("smoke_grid")
    params = core.load_preset("paper")
    one, _ = core.one_vehicle_passing_time(suite.build(params=params), params)
    rows = load_evaluation(tmp_path / "siren")["rows"]
    siren = np.array([float(rows[i]["emv_passing_time"]) for i in sorted(rows)])
    assert one_red == round(core.paired_reduction(siren, one)[0], 1)
    assert one_red < free_red
    assert any("reference cell (5 m/s, 12.5 m/veh)" in line for line in lines)
    quick = _run(tmp_path / "siren", tmp_path / "safe_sequential", "--samples", "0")
    assert quick.returncode == 0 and "one-vehicle" not in quick.stdout
    neg = _run(tmp_path / "siren", "--samples", "-3")
    assert neg.returncode != 0 and "--samples = -3 is invalid; valid: >= 0" in neg.stderr
    # paper blocks no EMV: the charge changes nothing, so no charge ties the two
    assert "at none's time" in lines[-1] and "ties siren at no D in [0, 1000] s" in lines[-1]
    # another preset is not the same scenarios: refused, naming the folder
    bad = _run(tmp_path / "siren", tmp_path / "none_real")
    assert bad.returncode != 0 and "none_real" in bad.stderr
