"""``dqjl variants``: train and compare the four DQN variants over several seeds."""

from __future__ import annotations

from pathlib import Path

import typer

from dqjl_marl.commands._common import user_errors


def variants_command(
    recipe: str = typer.Option("paper", "--recipe", help="recipe family: paper or fast"),
    seeds: str = typer.Option("0,1,2", "--seeds", help="comma-separated seeds"),
    episodes: int = typer.Option(None, "--episodes", help="episodes per run (default: recipe's)"),
    workers: int = typer.Option(1, "--workers", help="runs trained in parallel (processes)"),
    only: str = typer.Option(None, "--variants", help="subset, e.g. ddqn,dueling (default all)"),
    overrides: list[str] = typer.Option(
        None, "--set", help="extra key=value recipe override for every run (repeatable)"
    ),
    out: Path = typer.Option(Path("runs/variants-paper"), "--out", help="output folder"),
    summarize_only: bool = typer.Option(
        False, "--summarize-only", help="train nothing: redraw the figure and table from the "
        "finished runs in --out"
    ),
    executor: str = typer.Option(
        "process", "--executor", help="process (local pool, default) or ray (one Ray task per run)"
    ),
    ray_address: str = typer.Option(
        None, "--ray-address", help="Ray cluster address (default: start a local Ray instance)"
    ),
) -> None:
    """Train dqn, ddqn, dueling and d3qn with several seeds; figure + table of final scores."""
    with user_errors():
        from dqjl_marl.config import parse_overrides
        from dqjl_marl.experiments.variants import run_comparison, summarize_comparison
        from dqjl_marl.train.variants import VARIANTS

        try:
            seed_list = [int(s) for s in seeds.split(",") if s.strip()]
        except ValueError:
            raise ValueError(f"--seeds {seeds!r} is invalid; valid: e.g. 0,1,2") from None
        if not seed_list:
            raise ValueError("--seeds is empty; valid: e.g. 0,1,2")
        if workers < 1:
            raise ValueError(f"--workers {workers} is invalid; valid: >= 1")
        names = [v.strip() for v in only.split(",")] if only else None
        if summarize_only:
            if not out.is_dir():
                raise ValueError(f"--out {out} does not exist; nothing to summarize")
            summary = summarize_comparison(out, recipe, names or list(VARIANTS), seed_list)
        else:
            from dqjl_marl.experiments.executor import make_executor
            from dqjl_marl.train.base import TrainingInterrupted

            ex = make_executor(executor, workers=workers, address=ray_address)
            try:
                summary = run_comparison(recipe, seed_list, out, episodes=episodes,
                                         workers=workers, variants=names,
                                         extra=parse_overrides(overrides or []), executor=ex)
            except TrainingInterrupted as exc:
                typer.secho(
                    f"interrupted: {exc.run_dir} checkpointed; run the same command to continue",
                    err=True, fg=typer.colors.YELLOW,
                )
                raise typer.Exit(code=130) from None
            finally:
                ex.close()
        typer.echo(summary["table"])
        typer.echo(f"figure: {out / 'comparison.png'}")


def register(app: typer.Typer) -> None:
    app.command("variants")(variants_command)
