"""``dqjl train``: train the centralized DQN family (docs/model.md §10) or a multi-agent learner
(``configs/train/marl_*.yaml``: a recipe with a ``learner`` key) from a recipe, or resume a run."""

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
        from dqjl_marl.config import ConfigError, parse_overrides, read_yaml, to_dict
        from dqjl_marl.train.central_dqn import TrainingInterrupted
        from dqjl_marl.train.checkpoint import CheckpointError
        from dqjl_marl.train.config import load_config, trainer_module

        ov = parse_overrides(overrides or [])
        if (config is None) == (resume is None):
            raise ConfigError("give exactly one of --config RECIPE or --resume RUN_DIR")
        try:
            if resume is not None:
                cfg_file = Path(resume) / "config.yaml"
                if not cfg_file.is_file():
                    raise ValueError(f"{resume} is not a training run folder (no config.yaml)")
                out = trainer_module(read_yaml(cfg_file)).resume(resume, ov)
            else:
                cfg = load_config(config, ov)
                out = trainer_module(to_dict(cfg)).train(cfg, run_dir)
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
