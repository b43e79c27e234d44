"""CLI command modules; each defines ``register(app: typer.Typer)``. See :mod:`dqjl_marl.cli`."""
