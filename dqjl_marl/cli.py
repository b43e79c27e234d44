"""The ``dqjl`` command line.

Each module in :mod:`dqjl_marl.commands` defines ``register(app)`` adding its command(s); they
are discovered here, so a new command is a new module. Command modules import heavy libraries
(torch, SUMO, matplotlib) inside the command functions, so ``dqjl --help`` stays fast.
"""

from __future__ import annotations

import importlib
import pkgutil

import typer

from dqjl_marl import commands

app = typer.Typer(
    name="dqjl",
    help="Dynamic queue-jump lanes for emergency vehicles: simulate, train, evaluate, validate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from dqjl_marl import __version__

        typer.echo(f"dqjl_marl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True,
        help="Print the dqjl_marl version and exit.",
    ),
) -> None:
    """Dynamic queue-jump lanes for emergency vehicles: simulate, train, evaluate, validate."""
    # A callback keeps `dqjl <command>` a command group even while only one command exists.


for _info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
    if not _info.name.startswith("_"):
        importlib.import_module(f"{commands.__name__}.{_info.name}").register(app)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
