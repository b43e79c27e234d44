"""``dqjl learners``: compare trained learners (curves, evaluation table, marl-eval JSON, IQM)."""

from __future__ import annotations

from pathlib import Path

import typer

from dqjl_marl.commands._common import PROGRESS_HELP, default_progress, user_errors


def learners_command(
    runs: list[str] = typer.Option(
        ..., "--runs", help="run folders, folders of runs, or globs (repeatable)"
    ),
    suite: list[str] = typer.Option(
        None, "--suite", help="evaluation suite name or YAML (repeatable; default heldout)"
    ),
    episodes: int = typer.Option(200, "--episodes", help="first N scenarios of each suite"),
    rho: str = typer.Option("1.0", "--rho", help="comma-separated rho values, e.g. "
                            "0.25,0.5,0.75,1.0"),
    out: Path = typer.Option(Path("runs/learners"), "--out", help="output folder"),
    workers: int = typer.Option(1, "--workers", help="evaluation processes"),
    no_eval: bool = typer.Option(False, "--no-eval", help="learning curves only"),
    window: int = typer.Option(100, "--window", help="running-mean window (episodes)"),
    progress: bool = typer.Option(None, "--progress/--no-progress", help=PROGRESS_HELP),
) -> None:
    """Learning curves vs env steps and wall time, final table on suites x rho (with siren and
    none), marl-eval JSON, IQM and performance-profile figures; writes everything under --out."""
    with user_errors():
        from dqjl_marl.experiments.learners import compare_learners, parse_rhos

        if workers < 1:
            raise ValueError(f"--workers {workers} is invalid; valid: >= 1")
        if episodes < 1:
            raise ValueError(f"--episodes {episodes} is invalid; valid: >= 1")
        if window < 1:
            raise ValueError(f"--window {window} is invalid; valid: >= 1")
        res = compare_learners(runs, out, suites=suite or ["heldout"], rhos=parse_rhos(rho),
                               episodes=episodes, workers=workers, evaluate=not no_eval,
                               window=window, progress=default_progress(progress))
        if res.table:
            typer.echo(res.table)
        for n in res.notes:
            typer.secho(f"note: {n}", fg=typer.colors.YELLOW)
        typer.echo(f"wrote {res.out} (summary: {res.files['summary']})")


def register(app: typer.Typer) -> None:
    app.command("learners")(learners_command)
