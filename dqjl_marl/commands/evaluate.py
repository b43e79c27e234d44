"""``dqjl evaluate``: any policy on a scenario suite (per-episode CSV + summaries, resumable)."""

from __future__ import annotations

import typer

from dqjl_marl.commands._common import PROGRESS_HELP, default_progress, user_errors


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    def evaluate_cmd(
        policy: str = typer.Option(
            ..., "--policy", "-p",
            help="registry name with optional options (planner:n_samples=8,horizon=40), or a"
            " trained run directory (its best checkpoint; RUN:checkpoint=last for its last)",
        ),
        suite: str = typer.Option("paper_grid", "--suite", "-s", help="suite name or YAML path"),
        out: str = typer.Option(None, "--out", "-o", help="output folder"),
        workers: int = typer.Option(None, "--workers", "-w", help="processes (default: cores)"),
        shield: str = typer.Option(
            None, "--shield", help="safety shield: rule, rollout or rollout:THRESHOLD[,k=v]"
        ),
        preset: str = typer.Option(None, "--preset", help="run the suite under another preset"),
        set_: list[str] = typer.Option(
            None, "--set",
            help="scenario parameter override key=value on top of the preset, e.g. rho=0.5"
            " (repeatable; recorded in meta.json)",
        ),
        shard_size: int = typer.Option(30, "--shard-size", help="scenarios per shard"),
        seed: int = typer.Option(0, "--seed", help="base seed of the policy's own randomness"),
        baseline: str = typer.Option(
            None, "--baseline", help="siren evaluation folder of the same suite (default: rerun)"
        ),
        progress: bool = typer.Option(None, "--progress/--no-progress", help=PROGRESS_HELP),
        executor: str = typer.Option("process", "--executor", help="process or ray"),
        ray_address: str = typer.Option(None, "--ray-address", help="Ray cluster address"),
    ) -> None:
        """Evaluate a policy on a suite; writes episodes.csv, summary.{json,md}, cells.csv."""
        with user_errors():
            from dqjl_marl.config import parse_overrides
            from dqjl_marl.experiments.evaluate import (
                TABLE_HEADER,
                TABLE_SEPARATOR,
                evaluate,
                table_row,
            )

            res = evaluate(
                policy, suite, out=out, workers=workers, shield=shield, preset=preset,
                overrides=parse_overrides(set_ or []),
                shard_size=shard_size, seed=seed, progress=default_progress(progress),
                baseline=baseline,
                executor=_ray(workers, ray_address) if executor == "ray" else executor,
            )
            typer.echo(TABLE_HEADER)
            typer.echo(TABLE_SEPARATOR)
            typer.echo(table_row(res.summary["meta"]["policy"], res.summary["overall"]))
            typer.echo(f"wrote {res.out} ({res.computed_shards} shard(s) computed)")


def _ray(workers: int | None, address: str | None):
    """The Ray executor of ``--executor ray`` (``--ray-address``: a cluster; default local)."""
    from dqjl_marl.experiments.executor import make_executor

    return make_executor("ray", workers=workers, address=address)
