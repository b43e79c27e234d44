"""``dqjl yield-indicator``: the yield time indicator T* of a trained policy (docs/model.md §10)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dqjl_marl.commands._common import user_errors


def yield_indicator_command(
    run: Path = typer.Option(..., "--run", help="training run folder (runs/<run>)"),
    n: int = typer.Option(12, "--n", help="vehicles of the random scenario"),
    v_b: float = typer.Option(5.0, "--v-b", help="background speed [m/s] of the random scenario"),
    seed: int = typer.Option(0, "--seed", help="scenario seed (layout and noise)"),
    scenario: Path = typer.Option(
        None, "--scenario", help="exact scenario file (YAML/JSON) instead of a random draw"
    ),
    index: int = typer.Option(0, "--index", help="which scenario of --scenario"),
    checkpoint: str = typer.Option("best", "--checkpoint", help="best or last"),
    out: Path = typer.Option(None, "--out", help="write the JSON here (default: stdout)"),
) -> None:
    """Roll out the greedy policy on one scenario; write T* (one entry per vehicle) as JSON."""
    with user_errors():
        from dqjl_marl.train.checkpoint import CheckpointError
        from dqjl_marl.train.yield_indicator import yield_indicator

        try:
            result = yield_indicator(run, n=n, v_b=v_b, seed=seed, scenario_file=scenario,
                                     scenario_index=index, checkpoint=checkpoint)
        except CheckpointError as exc:
            raise ValueError(str(exc)) from None
        text = json.dumps(result, indent=2)
        if out is None:
            typer.echo(text)
        else:
            from dqjl_marl.runs import write_atomic

            write_atomic(out, text + "\n")
            m = result["metrics"]
            typer.echo(
                f"T* = {result['T_star']} -> {out}  (clear time {m['clear_time']} s, "
                f"EMV passing time {m['emv_passing_time']} s, collided {m['collided']})"
            )


def register(app: typer.Typer) -> None:
    app.command("yield-indicator")(yield_indicator_command)
