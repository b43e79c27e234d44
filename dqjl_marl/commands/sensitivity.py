"""``dqjl sensitivity``: the paper's SUMO sensitivity study over a suite (docs/model.md §11).

Runs every (scenario, system) pair in SUMO with parallel worker processes, appending each finished
episode to ``<out>/episodes.csv`` (an interrupted study resumes when rerun with the same
``--out``), retries a crashed or hung episode once, then records it as failed. Writes
``summary.json``, ``summary.md``, ``sensitivity.png``, ``heatmap.png`` and ``mdp_vs_sumo.csv``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dqjl_marl.commands._common import PROGRESS_HELP, default_progress, user_errors


def register(app: typer.Typer) -> None:
    """Add the ``sensitivity`` command to ``app``."""
    app.command("sensitivity")(sensitivity)


def sensitivity(
    systems: str = typer.Option(
        "none,siren,rl_replay,rl_closed_loop,bluelight",
        "--systems",
        help="Comma-separated SUMO systems: none, siren, rl_replay, rl_closed_loop, bluelight.",
    ),
    policy: str | None = typer.Option(
        None, "--policy", "-p",
        help="Policy of the RL systems: a registry name (siren, all_now, ...) or a trained run.",
    ),
    suite: str = typer.Option("paper_grid", "--suite", help="Scenario suite (name or YAML)."),
    workers: int = typer.Option(2, "--workers", "-j", help="Worker processes."),
    out: Path = typer.Option(Path("runs/sensitivity"), "--out", "-o", help="Output folder."),
    traci: bool = typer.Option(False, "--traci", help="Use traci instead of libsumo."),
    timeout_s: float = typer.Option(60.0, "--timeout", help="Per-episode wall-clock limit [s]."),
    limit: int | None = typer.Option(
        None, "--limit", help="Only the first N scenarios of every cell (smoke runs)."
    ),
    progress: bool = typer.Option(None, "--progress/--no-progress", help=PROGRESS_HELP),
    pullover: str = typer.Option(
        "park", "--pullover",
        help="EMV-lane yielders leave by a roadside parking stop (park) or a gap-respecting "
        "lane change (lane_change).",
    ),
    summary_only: bool = typer.Option(
        False, "--summary-only", help="Only rebuild the summary and figures from episodes.csv."
    ),
    executor: str = typer.Option(
        "process", "--executor", help="process (local SUMO worker pool) or ray (episodes as Ray"
        " tasks)"
    ),
    ray_address: str | None = typer.Option(
        None, "--ray-address", help="Ray cluster address (default: start a local Ray instance)"
    ),
) -> None:
    """Run the SUMO sensitivity study of a suite; resumable, fault tolerant."""
    from dqjl_marl.experiments.sensitivity import StudySpec, run_study, summarize
    from dqjl_marl.suites import load_suite
    from dqjl_marl.sumo.network import SumoNotAvailable

    with user_errors(SumoNotAvailable):  # a missing `sumo` extra: one line naming it
        if summary_only:
            summarize(out)
            typer.echo(f"summary written to {out}")
            return
        names = tuple(s.strip() for s in systems.split(",") if s.strip())
        indices = None
        if limit is not None:
            if limit < 1:
                raise ValueError(f"--limit = {limit} is invalid; valid: >= 1")
            indices = tuple(it["index"] for it in load_suite(suite).items()
                            if it["index"] % load_suite(suite).scenarios_per_cell < limit)
        spec = StudySpec(suite=suite, systems=names, policy=policy,
                         backend="traci" if traci else "libsumo", indices=indices,
                         pullover=pullover)
        from dqjl_marl.experiments.executor import make_executor

        ex = make_executor(executor, workers=workers, address=ray_address)
        try:
            run_study(spec, out, workers=workers, timeout_s=timeout_s, executor=ex,
                      progress=default_progress(progress))
        finally:
            ex.close()
    typer.echo(f"results in {out} (episodes.csv, summary.md, sensitivity.png, heatmap.png)")
