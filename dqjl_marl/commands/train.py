"""``dqjl train``: train any registered algorithm (:mod:`dqjl_marl.train.registry`: the
centralized DQN family of docs/model.md §10, the multi-agent learners, the learning recipes)
from a recipe, or resume a run."""

from __future__ import annotations

from pathlib import Path

import typer

from dqjl_marl.commands._common import user_errors


def train_command(
    overrides: list[str] = typer.Argument(
        None, help="key=value config overrides, e.g. seed=3 scenario=realistic episodes=500"
    ),
    config: str = typer.Option(
        None, "--config", "-c",
        help="recipe YAML (configs/train/paper_ddqn.yaml) or a shipped recipe name (paper_ddqn)",
    ),
    resume: Path = typer.Option(
        None, "--resume", help="continue this run folder from its last checkpoint"
    ),
    run_dir: Path = typer.Option(
        None, "--run-dir", help="write into this folder instead of runs/<scenario>__<variant>__..."
    ),
) -> None:
    """Train a DQN-family controller or a multi-agent learner (IQL, VDN, QMIX, MAPPO, IPPO);
    writes a run folder (config, metrics, checkpoints, eval)."""
    with user_errors():
        from dqjl_marl.config import ConfigError, parse_overrides
        from dqjl_marl.train import registry
        from dqjl_marl.train.base import TrainingInterrupted
        from dqjl_marl.train.checkpoint import CheckpointError

        ov = parse_overrides(overrides or [])
        if (config is None) == (resume is None):
            raise ConfigError("give exactly one of --config RECIPE or --resume RUN_DIR")
        try:
            if resume is not None:
                out = registry.resume(resume, ov)
            else:
                out = registry.train(registry.load_config(config, ov), run_dir)
        except TrainingInterrupted as exc:
            typer.secho(
                f"interrupted: checkpoint saved; continue with `dqjl train --resume {exc.run_dir}`",
                err=True, fg=typer.colors.YELLOW,
            )
            raise typer.Exit(code=130) from None
        except CheckpointError as exc:
            raise ValueError(str(exc)) from None
        s = out["summary"]
        typer.echo(
            f"run: {s['run_dir']}  episodes {s['episodes']}  env steps {s['env_steps']}  "
            f"updates {s['updates']}  wall {s['wall_s']:.1f} s  "
            f"last-100 training score {s['train_score_last100']:.1f}"
        )
        if out["eval"] is not None:
            typer.echo(out["eval"]["table"])


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
