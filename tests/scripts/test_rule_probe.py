"""``scripts/rule_probe.py``: its ``safe_sequential`` variants (a research probe)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from dqjl_marl import core
from dqjl_marl.policies.safe_sequential import safe_instructions

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
from rule_probe import ss_variant  # noqa: E402


def test_the_default_variant_is_safe_sequential_and_batch1_stops_all_blockers():
    """Along episodes of safe_sequential with a few random instructions mixed in, the default
    variant instructs exactly what safe_sequential does, and ``batch1`` a superset of it (all
    pending blockers at once, and no wait for lane-1 stops that block nothing)."""
    params = core.load_preset("realistic")
    s = core.sample(params, core.keys_from_seeds(range(32)), n=14, v_b=5.0)
    rng = np.random.default_rng(0)
    seen = 0
    while not s.done.all():
        ref = safe_instructions(s, params)
        assert np.array_equal(ss_variant(s, params), ref)
        both = ss_variant(s, params, batch1=True)
        assert not (ref & ~both).any()
        seen += int((both & ~ref).any())
        s, _ = core.step(s, ref | (rng.random(s.x.shape) < 0.01), params)
    assert seen > 0  # several blockers were pending at once somewhere


def test_the_command_runs(tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPTS / "rule_probe.py"), "realistic",
                          "smoke_grid:4", "ss:", "ss:batch1,pipe=2", "siren0:50", "--where",
                          "--save", str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    saved = np.load(tmp_path / "1.npz")
    assert str(saved["spec"]) == "ss:batch1,pipe=2" and saved["return"].shape == (4,)
    assert (tmp_path / "siren.npz").is_file()
    lines = res.stdout.splitlines()
    assert len(lines) == 3 * 5 and "vs siren" in lines[0] and "rearmost lane-0 vehicle" in lines[1]
    bad = subprocess.run([sys.executable, str(SCRIPTS / "rule_probe.py"), "realistic",
                          "smoke_grid:4", "ss:fast"], capture_output=True, text=True)
    assert bad.returncode != 0 and "ss option 'fast' is invalid" in bad.stderr
    # the planner on another base rule (the flag anywhere among the specs)
    planner = "planner:candidates=none|safe|next,belief=reported,n_samples=2,verify_samples=8"
    run = [sys.executable, str(SCRIPTS / "rule_probe.py"), "realistic", "smoke_grid:2"]
    res = subprocess.run([*run, planner, "--planner-base", "ss:batch1,pipe=2,reach,early"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("planner:") and "collisions" in res.stdout
    bad = subprocess.run([*run, "--planner-base", "siren", planner], capture_output=True,
                         text=True)
    assert bad.returncode != 0 and "--planner-base 'siren' is invalid" in bad.stderr


def test_compare_pairs_saved_metrics_with_an_evaluation(tmp_path):
    """The default variant saved over all of smoke_grid is the shipped rule: paired against
    ``dqjl evaluate``'s safe_sequential folder of the same suite and preset it differs by 0."""
    from dqjl_marl.experiments import evaluate as ev

    ev.evaluate("safe_sequential", "smoke_grid", out=tmp_path / "ss", workers=1,
                progress=False, preset="realistic")
    run = [sys.executable, str(SCRIPTS / "rule_probe.py")]
    res = subprocess.run([*run, "realistic", "smoke_grid:12", "ss:", "--save", str(tmp_path)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    out = subprocess.run([*run, "--compare", str(tmp_path / "0.npz"), str(tmp_path / "ss")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "EMV +0.0 ± 0.0%" in out.stdout and "return +0.0 ± 0.0" in out.stdout
    short = subprocess.run([*run, "realistic", "smoke_grid:4", "ss:", "--save", str(tmp_path)],
                           capture_output=True, text=True)
    assert short.returncode == 0
    bad = subprocess.run([*run, "--compare", str(tmp_path / "0.npz"), str(tmp_path / "ss")],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "12 scenarios" in bad.stderr
