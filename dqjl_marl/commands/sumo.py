"""``dqjl sumo``: one SUMO episode of a scenario under a system (debugging aid, docs/model.md §11).

Prints the SUMO metrics beside the core's (MDP) metrics of the same scenario and writes them to
``<out>/sumo_episode.json``.
"""

from __future__ import annotations

import math
from pathlib import Path

import typer

from dqjl_marl.commands._common import user_errors


def register(app: typer.Typer) -> None:
    """Add the ``sumo`` command to ``app``."""
    app.command("sumo")(sumo)


def sumo(
    system: str = typer.Option("siren", "--system", "-s",
                               help="none, siren, rl_replay, rl_closed_loop or bluelight."),
    policy: str = typer.Option("siren", "--policy", "-p",
                               help="Policy of the RL systems: registry name or trained run."),
    preset: str = typer.Option("paper", "--preset", help="Scenario preset."),
    n: int = typer.Option(12, "--n", help="Number of vehicles."),
    v_b: float = typer.Option(5.0, "--v-b", help="Background speed [m/s]."),
    seed: int = typer.Option(0, "--seed", help="Episode seed."),
    traci: bool = typer.Option(False, "--traci", help="Use traci instead of libsumo."),
    pullover: str = typer.Option("park", "--pullover", help="park or lane_change."),
    out: Path = typer.Option(Path("runs/sumo"), "--out", "-o", help="Output folder."),
) -> None:
    """Run one SUMO episode and compare it with the MDP on the same scenario."""
    from dqjl_marl import core
    from dqjl_marl.policies import make_policy, rollout
    from dqjl_marl.sumo.harness import SumoConfig, run_episode
    from dqjl_marl.sumo.network import SumoNotAvailable
    from dqjl_marl.sumo.systems import make_system
    from dqjl_marl.train.resolve import resolve_policy

    # A scenario SUMO cannot insert is a ValueError (SumoInsertionError); a missing `sumo`
    # extra a SumoNotAvailable naming it: both one line, exit code 2.
    with user_errors(SumoNotAvailable):
        params = core.make_params(preset)
        state = core.sample(params, core.keys_from_seeds([seed]), n=n, v_b=v_b)
        rl = resolve_policy(policy) if system.startswith("rl_") else None
        ctrl = make_system(system, rl)
        res = run_episode(state, params, ctrl, SumoConfig(backend="traci" if traci else "libsumo",
                                                        pullover=pullover))
        mdp_policy = {"none": "none", "siren": "siren", "bluelight": "siren"}.get(system)
        pol = make_policy(mdp_policy) if mdp_policy else resolve_policy(policy)
        _f, m, _ = rollout(params, pol, state)
        mdp = {k: float(v[0]) for k, v in m.items()}
    record = {"system": system, "policy": policy, "preset": preset, "n": n, "v_b": v_b,
              "seed": seed, "sumo": res.metrics, "mdp": mdp, "info": res.info,
              "t_star": res.instructed_at[state.real[0]].tolist(), "wall_s": res.wall_s}
    from dqjl_marl.runs import write_json

    write_json(out / "sumo_episode.json", record)
    for k in ("emv_passing_time", "clear_time", "collided", "n_instructed"):
        s, c = res.metrics[k], mdp.get(k, math.nan)
        typer.echo(f"{k:18s} SUMO {float(s):8.3f}   MDP {float(c):8.3f}")
    typer.echo(f"SUMO {res.info['sumo_version']} ({res.info['backend']}), "
               f"wall {res.wall_s * 1000:.1f} ms, written to {out / 'sumo_episode.json'}")
