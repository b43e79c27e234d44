"""``dqjl report RUN_DIR``: report.md / report.html / report.json of a finished folder.

Built from the folder's files alone (:func:`dqjl_marl.report.build.build_report`), the same
function the ``report`` stage of ``dqjl reproduce`` calls: a finished ``reproduce`` folder gives
the full reproduction report, a ``variants`` folder the learning curves, the final table and one
row per run.
"""

from __future__ import annotations

from pathlib import Path

import typer

from dqjl_marl.commands._common import user_errors


def report_command(
    run_dir: Path = typer.Argument(..., help="a finished `dqjl reproduce` or `dqjl variants` "
                                             "folder"),
    docs_copy: Path = typer.Option(
        None, "--docs-copy", help="also write report.md with small PNGs into this folder"
    ),
) -> None:
    """Write report.md, report.html and report.json into RUN_DIR from its files."""
    with user_errors():
        from dqjl_marl.report.build import build_report

        man = build_report(run_dir, docs_copy=docs_copy)
        typer.echo(f"wrote {run_dir / 'report.md'}, {run_dir / 'report.html'} "
                   f"({len(man.get('figures', []))} figure(s), {len(man.get('tables', []))} "
                   "table(s))")


def register(app: typer.Typer) -> None:
    app.command("report")(report_command)
