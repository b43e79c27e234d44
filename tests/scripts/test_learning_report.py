"""``scripts/learning_report.py bound``: the free-road bound against siren's evaluation folder."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from dqjl_marl.experiments import evaluate as ev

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
    assert "of the possible saving" in lines[-2]
    # paper blocks no EMV: the charge changes nothing, so no charge ties the two
    assert "at none's time" in lines[-1] and "ties siren at no D in [0, 1000] s" in lines[-1]
    # another preset is not the same scenarios: refused, naming the folder
    bad = _run(tmp_path / "siren", tmp_path / "none_real")
    assert bad.returncode != 0 and "none_real" in bad.stderr
