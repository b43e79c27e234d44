"""``dqjl reproduce``: train, evaluate, simulate in SUMO and write the report of a profile."""

from __future__ import annotations

import shlex
from pathlib import Path

import typer

from dqjl_marl.commands._common import PROGRESS_HELP, default_progress, user_errors


def reproduce_command(
    profile: str = typer.Option(
        "quick", "--profile", "-p",
        help="tiny (tests), quick (<= 15 min on 2 cores), paper (the paper's budgets), or a "
        "profile YAML path",
    ),
    out: Path = typer.Option(None, "--out", "-o", help="run folder (default "
                             "runs/reproduce-<profile>)"),
    executor: str = typer.Option(
        "process", "--executor", help="process (local pool, default) or ray (Ray tasks)"
    ),
    ray_address: str = typer.Option(
        None, "--ray-address", help="Ray cluster address, e.g. ray://head:10001 or auto "
        "(default: start a local Ray instance)"
    ),
    workers: int = typer.Option(None, "--workers", "-w", help="parallel units (default: cores)"),
    stages: str = typer.Option(
        None, "--stages", help="comma-separated subset of train,evaluate,sumo,report (their "
        "upstream stages must be done)"
    ),
    docs_copy: Path = typer.Option(
        None, "--docs-copy", help="also write report.md with small PNGs into this folder "
        "(e.g. docs/report_quick)"
    ),
    progress: bool = typer.Option(None, "--progress/--no-progress", help=PROGRESS_HELP),
) -> None:
    """Reproduce the paper's experiments: every stage is skipped when its outputs exist."""
    from dqjl_marl.sumo.network import SumoNotAvailable

    with user_errors(SumoNotAvailable):  # the SUMO stage without the `sumo` extra: one line
        from dqjl_marl.experiments.reproduce import load_profile, run_reproduce

        prof = load_profile(profile)
        out_dir = out or Path("runs") / f"reproduce-{prof.name}"
        parts = ["dqjl", "reproduce", "--profile", profile]
        for flag, val in (("--out", out), ("--executor", None if executor == "process"
                                           else executor), ("--ray-address", ray_address),
                          ("--workers", workers), ("--stages", stages),
                          ("--docs-copy", docs_copy)):
            if val is not None:
                parts += [flag, str(val)]
        cmd = " ".join(shlex.quote(a) for a in parts)
        try:
            markers = run_reproduce(
                prof, out_dir, executor=executor, workers=workers, ray_address=ray_address,
                stages=[s.strip() for s in stages.split(",") if s.strip()] if stages else None,
                docs_copy=docs_copy, command=cmd,
                progress=default_progress(progress),
                log=lambda m: typer.echo(m, err=True),
            )
        except KeyboardInterrupt:
            typer.secho(f"interrupted: finished stages and units are kept in {out_dir}; run the"
                        " same command to resume", err=True, fg=typer.colors.YELLOW)
            raise typer.Exit(code=130) from None
        if "report" in markers:
            typer.echo(f"report: {out_dir / 'report.md'} and {out_dir / 'report.html'}")
        total = sum(m["wall_s"] for m in markers.values())
        typer.echo(f"stages done: {', '.join(markers)} ({total:.0f} s of work recorded)")


def register(app: typer.Typer) -> None:
    app.command("reproduce")(reproduce_command)
