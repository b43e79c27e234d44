"""``dqjl simulate``: run one episode of the core with a policy, write metrics and a diagram.

Writes into ``--out``: ``metrics.json`` (docs/model.md §7 metrics, NaN as null, the yield time
indicator
``T*`` and what produced the run), ``scenario.json`` (the exact scenario, reloadable with
``--scenario``) and ``time_space.png``. Files are replaced atomically; other files in the folder
are left alone.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import typer

from dqjl_marl.commands._common import user_errors

_FILES = ("metrics.json", "scenario.json", "time_space.png")


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to ``app``."""
    app.command("simulate")(simulate)


def simulate(
    policy: str = typer.Option(
        "siren",
        "--policy",
        "-p",
        help="Policy name (none, all_now, siren, random, ...) or a trained run folder.",
    ),
    preset: str = typer.Option(
        "paper", "--preset", help="Scenario preset (paper, realistic, ...) or a YAML file."
    ),
    n: int | None = typer.Option(None, "--n", help="Number of vehicles (1 <= n <= K)."),
    spacing: float | None = typer.Option(
        None, "--spacing", help="Spacing L / n [m/veh], instead of --n."
    ),
    v_b: float | None = typer.Option(None, "--v-b", help="Background speed [m/s]."),
    seed: int = typer.Option(0, "--seed", help="Episode seed (scenario draw and all noise)."),
    scenario: Path | None = typer.Option(
        None,
        "--scenario",
        help="Exact scenario file (YAML/JSON), e.g. a scenario.json written by this command.",
    ),
    index: int = typer.Option(
        0, "--index", help="Which scenario of a --scenario file holding several (0-based)."
    ),
    overrides: list[str] = typer.Option(
        [],
        "--set",
        help="Scenario parameter override key=value (repeatable), e.g. --set car_following=idm.",
    ),
    out: Path = typer.Option(Path("runs/simulate"), "--out", "-o", help="Output folder."),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Write time_space.png."),
) -> None:
    """Run one episode with a policy; write metrics.json, scenario.json and time_space.png.

    Without --n, --spacing or --scenario the scenario is drawn from the preset's training
    distribution (a missing --v-b is drawn too).
    """
    started = time.perf_counter()
    with user_errors():
        result = run_simulation(
            policy=policy,
            preset=preset,
            n=n,
            spacing=spacing,
            v_b=v_b,
            seed=seed,
            scenario=scenario,
            index=index,
            overrides=overrides,
            out=out,
            plot=plot,
        )
    _print_summary(result, out, time.perf_counter() - started)


def _load_policy(name: str) -> tuple[Any, str]:
    """A policy object and its label (:func:`dqjl_marl.train.resolve.resolve_policy`)."""
    from dqjl_marl.train.resolve import resolve_policy

    return resolve_policy(name), name


def run_simulation(
    policy: str = "siren",
    preset: str = "paper",
    n: int | None = None,
    spacing: float | None = None,
    v_b: float | None = None,
    seed: int = 0,
    scenario: Path | None = None,
    index: int = 0,
    overrides: list[str] | tuple[str, ...] = (),
    out: Path = Path("runs/simulate"),
    plot: bool = True,
) -> dict[str, Any]:
    """The work of ``dqjl simulate``; returns the content of ``metrics.json``.

    Raises:
        ValueError: any bad input (a ConfigError/ScenarioError names the field and valid values).
    """
    import numpy as np

    from dqjl_marl import __version__, core
    from dqjl_marl.config import parse_overrides
    from dqjl_marl.core.metrics import row as metrics_row
    from dqjl_marl.policies import rollout

    # Validate every input before doing any work.
    if n is not None and spacing is not None:
        raise ValueError("give --n or --spacing, not both")
    if scenario is not None and (n is not None or spacing is not None or v_b is not None):
        raise ValueError(
            "--scenario fixes the vehicles and v_b; do not combine it with --n, --spacing or --v-b"
        )
    if seed < 0:
        raise ValueError(f"--seed {seed} is invalid; valid: an integer >= 0")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    params_over = parse_overrides(list(overrides))
    params = core.make_params(preset, **params_over)
    pol, policy_label = _load_policy(policy)
    if n is not None and not 1 <= n <= params.K:
        raise ValueError(f"--n {n} is invalid; valid: 1 <= n <= K = {params.K}")
    if spacing is not None and not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"--spacing {spacing} is invalid; valid: a number > 0 m/veh")
    if v_b is not None and not (math.isfinite(v_b) and v_b > 0):
        raise ValueError(f"--v-b {v_b} is invalid; valid: a number > 0 m/s")

    keys = core.keys_from_seeds([seed])
    if scenario is not None:
        spec = core.load_scenario(scenario, index, what="--index")
        state0 = core.exact(params, [spec], keys=keys)
        source = f"file {scenario} [{index}]"
    else:
        state0 = core.sample(params, keys, n=n, v_b=v_b, spacing=spacing)
        if n is None and spacing is None:
            source = "training distribution" + ("" if v_b is None else " at the given v_b")
        else:
            source = "drawn at the given cell"

    final, metrics, traj = rollout(params, pol, state0, seed=seed, record=True)
    assert traj is not None
    m = metrics_row(metrics, 0)
    dt = params.dt
    real = state0.real[0]
    t_star = final.instructed_at[0, real].astype(int).tolist()
    arrays = traj.arrays()
    vehicles = []
    for slot in np.nonzero(real)[0]:
        step_i = int(final.instructed_at[0, slot])
        x_at = float(arrays["x"][step_i, 0, slot]) if step_i >= 0 else None
        vehicles.append(
            {
                "slot": int(slot),
                "lane": int(state0.lane[0, slot]),
                "x": float(state0.x[0, slot]),
                "T_star": step_i,
                "time_s": round(step_i * dt, 9) if step_i >= 0 else None,
                "x_at_instruction": x_at,
            }
        )
    n_real = int(real.sum())
    result: dict[str, Any] = {
        "policy": policy_label,
        "policy_name": str(getattr(pol, "name", policy_label)),
        "preset": params.name,
        "overrides": params_over,
        "seed": seed,
        "scenario_source": source,
        "cell": {
            "n": n_real,
            "n_lane0": int((state0.lane[0, real] == 0).sum()),
            "v_b": float(state0.v_b[0]),
            "spacing": params.road_length / n_real,
        },
        "dt": dt,
        "road_length": params.road_length,
        "metrics": {k: _json_value(v) for k, v in m.items()},
        "yield_time_indicator": {
            "T_star": t_star,
            "unit": "steps (time = T_star * dt); -1 = never instructed",
            "vehicles": vehicles,
        },
        "versions": {
            "dqjl_marl": __version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }

    out.mkdir(parents=True, exist_ok=True)
    _write_text(out / "scenario.json", json.dumps(core.to_exact(state0, 0), indent=2) + "\n")
    if plot:
        import matplotlib

        from dqjl_marl.envs import render

        result["versions"]["matplotlib"] = matplotlib.__version__
        cell = f"n = {n_real}, v_b = {state0.v_b[0]:.2f} m/s"
        fig = render.time_space_diagram(
            arrays,
            params,
            0,
            title=f"{policy_label} ({params.name}, {cell}, seed {seed})",
            metrics=metrics,
        )
        render.save_figure(fig, out / "time_space.png")
    _write_text(
        out / "metrics.json", json.dumps(result, indent=2, allow_nan=False, default=str) + "\n"
    )
    result["_files"] = [f for f in _FILES if plot or f != "time_space.png"]
    return result


def _json_value(v: Any) -> Any:
    """Plain JSON: NaN/inf become null, numpy scalars Python values."""
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`dqjl_marl.runs.write_atomic`)."""
    from dqjl_marl.runs import write_atomic

    write_atomic(path, text, mkdir=False)


def _fmt(v: Any, unit: str = "", digits: int = 2) -> str:
    if v is None:
        return "never" if unit == " s" else "n/a"
    return f"{v:.{digits}f}{unit}"


def _print_summary(res: dict[str, Any], out: Path, seconds: float) -> None:
    m, c = res["metrics"], res["cell"]
    if m["collided"]:
        end = "collision"
    elif m["terminated"]:
        end = "lane 0 cleared"
    else:
        end = "time limit"
    lines = [
        f"dqjl simulate: policy {res['policy']}, preset {res['preset']}, seed {res['seed']}, "
        f"{res['scenario_source']}",
        f"  scenario          n = {c['n']} ({c['n_lane0']} in lane 0), "
        f"{c['spacing']:.1f} m/veh, v_b = {c['v_b']:.2f} m/s",
        f"  clear time        {_fmt(m['clear_time'], ' s')}",
        f"  EMV passing time  {_fmt(m['emv_passing_time'], ' s')}",
        f"  collided          {'yes' if m['collided'] else 'no'}",
        f"  instructed        {m['n_instructed']} of {c['n']} vehicles, "
        f"T* = {res['yield_time_indicator']['T_star']}",
        f"  return            {m['return']:.1f}",
        f"  vehicle delay     {_fmt(m['vehicle_delay'], ' s')}",
        f"  episode           {m['length']} steps ({end})",
        f"wrote {out}/{{{', '.join(res['_files'])}}} in {seconds:.2f} s",
    ]
    typer.echo("\n".join(lines))


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run it as: dqjl simulate --help")
