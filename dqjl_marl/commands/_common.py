"""Shared helpers of the command modules: error reporting and output folders."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import typer

from dqjl_marl.config import ConfigError


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn input errors (bad config, scenario, value) into a one-line message and exit code 2."""
    try:
        yield
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(code=2) from None
