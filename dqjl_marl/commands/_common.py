"""Shared helpers of the command modules: error reporting and output folders."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import typer

from dqjl_marl.config import ConfigError

PROGRESS_HELP = "tqdm progress bars (default: on when stderr is a terminal)"


def default_progress(flag: bool | None) -> bool:
    """``--progress/--no-progress`` as given, else on exactly when stderr is a terminal (so a
    long command shows a bar in a shell and writes none into a log file)."""
    if flag is not None:
        return bool(flag)
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # a closed or replaced stderr
        return False


@contextlib.contextmanager
def user_errors(*extra: type[BaseException]) -> Iterator[None]:
    """Turn input errors (bad config, scenario, value, a path that is not what it should be,
    and the ``extra`` kinds, e.g. a missing optional dependency) into a one-line message and
    exit code 2."""
    try:
        yield
    except (ConfigError, ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
            PermissionError, FileExistsError, *extra) as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=2) from None
