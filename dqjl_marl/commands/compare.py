"""``dqjl compare``: one table and figure set over several evaluation folders of one suite."""

from __future__ import annotations

import typer

from dqjl_marl.commands._common import user_errors


def register(app: typer.Typer) -> None:
    @app.command("compare")
    def compare_cmd(
        runs: list[str] = typer.Option(
            ..., "--runs", "-r", help="evaluation folders written by dqjl evaluate (repeat)"
        ),
        out: str = typer.Option("runs/compare", "--out", "-o", help="output folder"),
        figures: bool = typer.Option(True, "--figures/--no-figures"),
        scenario: int = typer.Option(
            None, "--scenario", help="suite index of the time-space scenario (default: first)"
        ),
    ) -> None:
        """Compare evaluations of the same suite: compare.md/csv, cells.csv and figures."""
        with user_errors():
            from dqjl_marl.experiments.compare import compare, overall_table

            res = compare(runs, out, figures=figures, time_space_index=scenario)
            typer.echo(overall_table(res))
            typer.echo(f"wrote {out}")
