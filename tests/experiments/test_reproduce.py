"""``dqjl reproduce``: the tiny profile end to end, every figure and table of the report, resume
after a simulated kill without redoing finished stages, strict profiles."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from dqjl_marl.cli import app
from dqjl_marl.config import ConfigError
from dqjl_marl.experiments import reproduce as rp

EXPECTED_FIGURES = {
    "learning_curves", "reduction_heatmap", "collision_heatmap", "time_space",
    "sensitivity_learned", "sumo_heatmap_learned", "mdp_vs_sumo_learned",
    "sensitivity_all_now", "passing_time_distribution", "learner_curves",
    "best_curves", "episode_paper", "episode_realistic",  # the learned controllers
}
EXPECTED_TABLES = {
    "stage_timings", "training_table", "all_policies", "reference_cell_mdp",
    "reference_cell_sumo", "sumo_totals_learned", "mdp_vs_sumo_learned", "departures",
    "learners_table", "learned_paper", "learned_realistic", "best_runs",
}
MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".gif": b"GIF89a"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("repro") / "tiny"
    res = CliRunner().invoke(app, ["reproduce", "--profile", "tiny", "--out", str(out),
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output + repr(res.exception)
    return out


def test_tiny_profile_end_to_end(tiny_run: Path):
    out = tiny_run
    for stage in rp.STAGES:
        assert (out / "stages" / f"{stage}.json").is_file(), stage
    md = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    man = json.loads((out / "report.json").read_text())
    assert EXPECTED_FIGURES <= set(man["figures"]), set(man["figures"])
    assert EXPECTED_TABLES <= set(man["tables"]), set(man["tables"])
    for name, fig in man["figures"].items():
        path = out / fig["path"]
        assert path.is_file() and path.stat().st_size > 1000, name
        assert path.read_bytes().startswith(MAGIC[path.suffix]), name
        assert fig["path"] in md, name
    gifs = [f for f in man["figures"].values() if f["path"].endswith(".gif")]
    assert len(gifs) == 2 and all(f["bytes"] < 1_500_000 for f in gifs)
    assert html.count("data:image/png;base64,") == len(man["figures"]) - 2
    assert html.count("data:image/gif;base64,") == 2
    for name, tab in man["tables"].items():
        assert tab["rows"] >= 1, name
    for heading in ("Where we differ from the paper, and why", "14.89",
                    "MDP against SUMO", "Time-space diagrams", "All policies in the MDP",
                    "dqjl reproduce --profile tiny"):
        assert heading in md, heading
    # The table of all policies has the planner and every trained variant.
    table = md.split("## All policies in the MDP")[1].split("## ")[0]
    assert "planner" in table and "safe_sequential" in table
    for v in ("dqn", "ddqn", "dueling", "d3qn"):
        assert f"__{v}__s0" in table, v
    assert "marl_iql__s0" in table  # the decentralized learner of the tiny profile
    # The learned controllers lead the report, one table per training model; the runs of the
    # same recipe and seed on both models have their own folders, each evaluated on its model.
    assert md.index("## Learned controllers") < md.index("## Training:")
    for model in ("paper", "realistic"):
        run = f"best_central__{model}__s0"
        learned = md.split(f"**Model `{model}`**")[1].split("**Model")[0]
        for row in (run, "siren", "none", "safe_sequential"):
            assert f"| {row}" in learned or f"| **{row}**" in learned, (model, row)
        meta = json.loads((out / "eval" / "learned" / model / run / "meta.json").read_text())
        assert meta["preset"] == model
    # The SUMO study `learned` drives the best realistic-trained run.
    sumo = json.loads((out / "stages" / "sumo.json").read_text())["outputs"]
    assert Path(sumo["learned"]["policy"]).name == "best_central__realistic__s0"


def test_dqjl_report_rebuilds_from_files(tiny_run: Path, tmp_path):
    """`dqjl report` on a finished reproduce folder gives the same report from its files (the
    reproduce stage calls the same function), and works on the variants folder inside it."""
    before = json.loads((tiny_run / "report.json").read_text())
    (tiny_run / "report.md").unlink()
    (tiny_run / "report.html").unlink()
    gif = tiny_run / before["figures"]["episode_paper"]["path"]
    gif.unlink()  # drawn again from the recorded strips
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(tiny_run)])
    assert res.exit_code == 0, res.output + repr(res.exception)
    man = json.loads((tiny_run / "report.json").read_text())
    assert set(man["figures"]) == set(before["figures"])
    assert man["tables"] == before["tables"]
    md = (tiny_run / "report.md").read_text()
    assert "dqjl reproduce --profile tiny" in md and "Versions: python" in md
    assert gif.is_file() and gif.read_bytes().startswith(b"GIF89a")
    html = (tiny_run / "report.html").read_text()
    assert html.count("data:image/png;base64,") + html.count("data:image/gif;base64,") == len(
        man["figures"])

    variants = tiny_run / "train" / "central"
    res = runner.invoke(app, ["report", str(variants)])
    assert res.exit_code == 0, res.output + repr(res.exception)
    vmd = (variants / "report.md").read_text()
    assert "## Learning curves" in vmd and "comparison.png" in vmd
    runs_table = vmd.split("## Runs")[1]
    for v in ("dqn", "ddqn", "dueling", "d3qn"):
        assert f"| {v} | 0 |" in runs_table, v
    vman = json.loads((variants / "report.json").read_text())
    assert set(vman["figures"]) == {"learning_curves"}
    assert vman["tables"]["runs_table"]["rows"] == 4

    res = runner.invoke(app, ["report", str(tmp_path)])
    assert res.exit_code == 2 and "neither" in res.output


def test_resume_after_kill_redoes_no_finished_stage(tiny_run: Path, monkeypatch, tmp_path):
    out = tmp_path / "tiny"
    # A fresh run folder that already trained (the fixture's training, copied with its marker).
    import shutil

    shutil.copytree(tiny_run / "train", out / "train")
    (out / "stages").mkdir()
    marker = json.loads((tiny_run / "stages" / "train.json").read_text())
    marker["outputs"] = {k: [p.replace(str(tiny_run), str(out)) for p in v]
                         for k, v in marker["outputs"].items()}
    (out / "stages" / "train.json").write_text(json.dumps(marker))
    train_mtime = (out / "stages" / "train.json").stat().st_mtime_ns

    import dqjl_marl.experiments.evaluate as ev
    import dqjl_marl.experiments.variants as tc

    def no_training(*a, **k):
        raise AssertionError("the finished train stage was redone")

    monkeypatch.setattr(tc, "run_comparison", no_training)
    real = ev.evaluate
    calls: list[str] = []

    def killed_on_third(spec, *a, **k):
        calls.append(spec)
        if len(calls) == 3:
            raise KeyboardInterrupt("simulated kill")
        return real(spec, *a, **k)

    monkeypatch.setattr(ev, "evaluate", killed_on_third)
    with pytest.raises(KeyboardInterrupt):
        rp.run_reproduce("tiny", out, workers=1, log=lambda m: None)
    assert rp.read_marker(out, "evaluate") is None
    done = {p.name: (p / "episodes.csv").stat().st_mtime_ns
            for p in (out / "eval").iterdir() if (p / "episodes.csv").is_file()}
    assert set(done) == {"siren", "none"}

    # Resume: the evaluations done before the kill are kept, the rest finishes.
    recomputed: list[int] = []

    def counting(spec, *a, **k):
        res = real(spec, *a, **k)
        if spec in ("siren", "none") and Path(k["out"]).parent == out / "eval":
            recomputed.append(res.computed_shards)  # (not the learned controllers' rules)
        return res

    monkeypatch.setattr(ev, "evaluate", counting)
    markers = rp.run_reproduce("tiny", out, workers=1, log=lambda m: None)
    assert set(markers) == set(rp.STAGES)
    assert recomputed == [0, 0]
    assert (out / "stages" / "train.json").stat().st_mtime_ns == train_mtime
    for name, mtime in done.items():
        assert (out / "eval" / name / "episodes.csv").stat().st_mtime_ns == mtime
    assert (out / "report.md").is_file()

    # A third run skips every stage but the report.
    import dqjl_marl.experiments.sensitivity as sens

    monkeypatch.setattr(ev, "evaluate", no_training)
    monkeypatch.setattr(sens, "run_study", no_training)
    docs = tmp_path / "docs_report"
    again = rp.run_reproduce("tiny", out, workers=1, docs_copy=docs, log=lambda m: None)
    for stage in ("train", "evaluate", "sumo"):
        assert again[stage]["finished"] == markers[stage]["finished"]
    # The docs copy: the same report with small PNGs next to it.
    text = (docs / "report.md").read_text()
    pngs = sorted((docs / "img").glob("*.png")) + sorted((docs / "img").glob("*.gif"))
    assert len(pngs) == len(again["report"]["outputs"]["figures"])
    for png in pngs:
        assert f"img/{png.name}" in text
        assert 0 < png.stat().st_size < (1_500_000 if png.suffix == ".gif" else 200_000), png.name


def test_profiles_load_strictly(tmp_path):
    for name in ("tiny", "quick", "paper"):
        prof = rp.load_profile(name)
        assert prof.name == name and prof.expected_minutes > 0
        assert set(prof.centralized.variants) == {"dqn", "ddqn", "dueling", "d3qn"}
    assert rp.load_profile("quick").expected_minutes <= 12
    data = yaml.safe_load(rp.profile_path("tiny").read_text())
    data["evaluate"]["typo"] = 1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) evaluate.typo"):
        rp.load_profile(bad)
    data["evaluate"].pop("typo")
    data["evaluate"]["policies"] = ["none"]
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="contains siren"):
        rp.load_profile(bad)
    with pytest.raises(ConfigError, match="unknown profile 'nope'"):
        rp.load_profile("nope")
    with pytest.raises(ConfigError, match="stages"):
        rp.run_reproduce("tiny", tmp_path / "x", stages=["bake"], log=lambda m: None)


def test_best_entries_optional_and_distinct(tmp_path):
    """A profile's `best:` runs: an optional recipe that is not shipped is left out, a missing
    required one is an error, and two entries may not share a run folder."""
    data = yaml.safe_load(rp.profile_path("tiny").read_text())
    entry = dict(data["best"][0])
    data["best"].append({**entry, "recipe": "best_nonexistent", "optional": True})
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    prof = rp.load_profile(path)
    assert [(b.recipe, b.scenario) for b in prof.best] == [("best_central", "paper"),
                                                          ("best_central", "realistic")]
    assert prof.best[1].run_name(0) == "best_central__realistic__s0"
    data["best"][-1]["optional"] = False
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="best_nonexistent"):
        rp.load_profile(path)
    data["best"] = [entry, {**entry, "overrides": {}}]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="one run folder each"):
        rp.load_profile(path)


def _old_records(obj, reduction: str):
    """``obj`` as written before the records were unified: ``ci95`` for ``ci``; reductions
    named ``reduction``, with ``reduction_pct`` for ``mean`` when ``reduction`` is the SUMO
    summaries' ``reduction_vs_siren``; SUMO totals and MDP comparisons as ``[mean, ci, n]``."""
    from dqjl_marl.runs import REDUCTION_KEY

    def conv(o, in_red=False):
        if isinstance(o, dict):
            if set(o) >= {"mean", "ci", "n"} and not in_red:
                return {("ci95" if k == "ci" else k): v for k, v in o.items()}
            if set(o) >= {"mean", "ci", "n"}:
                return {{"ci": "ci95", "mean": "reduction_pct"}.get(k, k): v
                        for k, v in o.items()}
            return {(reduction if k == REDUCTION_KEY else k):
                    conv(v, in_red or (k == REDUCTION_KEY and reduction == "reduction_vs_siren"))
                    for k, v in o.items()}
        if isinstance(o, list):
            return [conv(v, in_red) for v in o]
        return o

    out = conv(obj)
    for t in out.get("totals", {}).values():
        for k in ("emv_passing_time", "clear_time", "n_instructed"):
            t[k] = [t[k]["mean"], t[k]["ci95"], t[k]["n"]]
    for r in out.get("mdp_vs_sumo", []):
        for k in [k for k in r if isinstance(r[k], dict)]:
            r[k] = [r[k]["mean"], r[k]["ci95"], r[k]["n"]]
    return out


def test_dqjl_report_reads_result_files_of_the_old_formats(tiny_run: Path, tmp_path):
    """A reproduce folder whose runs' eval.json and SUMO summaries were written before the
    records were unified (``ci95``, ``emv_time_reduction_vs_siren_pct``, ``reduction_pct``,
    ``reduction_vs_siren``, list totals) gives the same report as this version's files."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(tiny_run, old)
    converted = 0
    for path in old.rglob("eval.json"):
        data = json.loads(path.read_text())
        path.write_text(json.dumps(_old_records(data, "emv_time_reduction_vs_siren_pct")))
        converted += 1
    for path in (old / "sumo").glob("*/summary.json"):
        data = json.loads(path.read_text())
        path.write_text(json.dumps(_old_records(data, "reduction_vs_siren")))
        converted += 1
    assert converted == 7  # 5 trained runs with a final evaluation, 2 SUMO studies
    assert "ci95" in (old / "sumo" / "learned" / "summary.json").read_text()
    runner = CliRunner()
    for folder in (old, old / "train" / "central", tiny_run, tiny_run / "train" / "central"):
        res = runner.invoke(app, ["report", str(folder)])
        assert res.exit_code == 0, res.output + repr(res.exception)

    def tables(folder: Path) -> list[str]:
        return [ln for ln in (folder / "report.md").read_text().splitlines()
                if ln.startswith("|")]

    for sub in (".", "train/central"):
        assert tables(old / sub) == tables(tiny_run / sub), sub
        assert json.loads((old / sub / "report.json").read_text())["tables"] == json.loads(
            (tiny_run / sub / "report.json").read_text())["tables"]
    sumo = "\n".join(tables(old))
    assert "| learned | rl_replay |" in sumo and " ± " in sumo
    # The variants table of the old files is the same too.
    from dqjl_marl.experiments.variants import summarize_comparison

    before = (old / "train" / "central" / "table.md").read_text()
    prof = rp.load_profile("tiny")
    summarize_comparison(old / "train" / "central", prof.centralized.recipe,
                         list(prof.centralized.variants), list(prof.centralized.seeds))
    assert (old / "train" / "central" / "table.md").read_text() == before
