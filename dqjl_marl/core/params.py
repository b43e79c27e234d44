"""Scenario parameters (docs/model.md §1-9) as one frozen dataclass, and the presets.

Presets are data: ``configs/scenarios/<name>.yaml``, each listing every field with a comment.
Use :func:`load_preset` (strict: unknown or missing keys are errors) and :func:`make_params`
(a preset plus validated overrides).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from dqjl_marl.config import (
    field_checker,
    from_mapping,
    override,
    read_yaml,
    shipped_path,
)

#: Largest number of vehicle slots. The counter-based random streams reserve 6 bits for the slot.
K_LIMIT = 64


@dataclass(frozen=True)
class Params:
    """Every number that defines a DQJL scenario family. Units in brackets."""

    name: str
    """Preset name, for run folders and reports."""
    road_length: float
    """``L`` [m]: length of the two-lane study segment."""
    dt: float
    """Step length [s]."""
    max_vehicles: int
    """``K``: number of vehicle slots (observation rows); real vehicles ``n <= K``."""
    safety_gap: float
    """``d`` [m]: minimum gap; follower front + d > leader rear is a collision."""
    initial_gap: float
    """``g0`` [m]: minimum gap between vehicles (and before the upstream-most rear) at t = 0."""
    reaction_mean: float
    """Mean perception-reaction time [s]; reaction steps are Geometric(dt / reaction_mean)."""
    decel_noise_lane0: float
    """``sigma_0`` [m/s^2]: std of the deceleration noise when pulling over (lane 0)."""
    decel_noise_lane1: float
    """``sigma_1`` [m/s^2]: std of the deceleration noise when braking to a stop (lane 1)."""
    length_min: float
    """Vehicle length lower bound [m] (uniform draw)."""
    length_max: float
    """Vehicle length upper bound [m]."""
    decel_mean: float
    """Mean comfortable deceleration ``b*`` [m/s^2] (normal draw)."""
    decel_std: float
    """Std of ``b*`` [m/s^2]."""
    decel_min: float
    """``b*`` is redrawn until it lies in [decel_min, decel_max] [m/s^2]."""
    decel_max: float
    """Upper bound of ``b*`` [m/s^2]."""
    n_min: int
    """Training distribution: smallest number of vehicles."""
    n_max: int
    """Training distribution: largest number of vehicles (<= max_vehicles)."""
    speed_min: float
    """Training distribution: lowest background speed ``v_b`` [m/s]."""
    speed_max: float
    """Training distribution: highest background speed ``v_b`` [m/s]."""
    max_steps: int | None
    """Episode step limit; null means the paper's bound ``ceil(L / (v_b dt))``."""
    lane0_reward: float
    """Reward per on-segment lane-0 vehicle per step (the paper: -1)."""
    collision_reward: float
    """Reward of a step with a collision, replacing the lane-0 term (the paper: -2000)."""
    terminate_on_collision: bool
    """End the episode (terminated) at the first collision."""
    car_following: Literal["none", "idm"]
    """``none``: constant speed unless yielding (the paper); ``idm``: IDM behind the leader."""
    idm_accel: float
    """IDM maximum acceleration ``a`` of non-EMVs [m/s^2]."""
    idm_min_gap: float
    """IDM standstill gap ``s0`` of non-EMVs [m]."""
    idm_headway: float
    """IDM time headway ``T`` of non-EMVs [s]."""
    idm_max_decel: float
    """Cap on IDM deceleration [m/s^2]."""
    pullover_requires_gap: bool
    """A stopped lane-0 vehicle moves to lane 1 only if that leaves at least ``d`` to lane 1."""
    emv_max_speed: float
    """EMV top speed [m/s] (the paper's SUMO setting: 10)."""
    emv_length: float
    """EMV length [m]."""
    emv_accel: float
    """EMV IDM maximum acceleration [m/s^2]."""
    emv_decel: float
    """EMV IDM comfortable deceleration [m/s^2]."""
    emv_min_gap: float
    """EMV IDM standstill gap [m]."""
    emv_headway: float
    """EMV IDM time headway [s]."""
    siren_range: float
    """``R_s`` [m]: the siren benchmark instructs vehicles whose rear is within this of the EMV."""
    rho: float
    """Penetration rate of connectivity in [0, 1]: each vehicle is connected with probability
    ``rho`` (drawn per vehicle at scenario generation). Only connected vehicles can be
    instructed (they are the agents); unconnected ones yield by the siren rule. 1: the paper."""

    def __post_init__(self) -> None:
        need = field_checker(self, "scenario parameter")

        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                need(False, f.name, "a finite number")
        need(self.road_length > 0, "road_length", "> 0 m")
        need(self.dt > 0, "dt", "> 0 s")
        need(1 <= self.max_vehicles <= K_LIMIT, "max_vehicles", f"an integer in [1, {K_LIMIT}]")
        need(self.safety_gap >= 0, "safety_gap", ">= 0 m")
        need(self.initial_gap >= self.safety_gap, "initial_gap", ">= safety_gap")
        need(self.reaction_mean >= self.dt, "reaction_mean", ">= dt (p = dt / mean <= 1)")
        need(self.decel_noise_lane0 >= 0, "decel_noise_lane0", ">= 0")
        need(self.decel_noise_lane1 >= 0, "decel_noise_lane1", ">= 0")
        need(self.length_min > 0, "length_min", "> 0 m")
        need(self.length_max >= self.length_min, "length_max", ">= length_min")
        need(self.decel_std >= 0, "decel_std", ">= 0")
        need(self.decel_min > 0, "decel_min", "> 0 m/s^2")
        need(self.decel_max >= self.decel_min, "decel_max", ">= decel_min")
        need(
            self.decel_std > 0 or self.decel_min <= self.decel_mean <= self.decel_max,
            "decel_mean",
            "inside [decel_min, decel_max] when decel_std is 0",
        )
        need(1 <= self.n_min, "n_min", ">= 1")
        need(self.n_min <= self.n_max <= self.max_vehicles, "n_max", "in [n_min, max_vehicles]")
        need(self.speed_min > 0, "speed_min", "> 0 m/s")
        need(self.speed_min <= self.speed_max <= 40.0, "speed_max",
             ">= speed_min and <= 40 m/s (core.scenario.V_B_MAX)")
        need(self.max_steps is None or self.max_steps >= 1, "max_steps", "null or >= 1")
        need(self.car_following in ("none", "idm"), "car_following", "'none' or 'idm'")
        need(self.idm_accel > 0, "idm_accel", "> 0")
        need(self.idm_min_gap >= 0, "idm_min_gap", ">= 0")
        need(self.idm_headway >= 0, "idm_headway", ">= 0")
        need(self.idm_max_decel > 0, "idm_max_decel", "> 0")
        need(self.emv_max_speed > 0, "emv_max_speed", "> 0")
        need(self.emv_length > 0, "emv_length", "> 0")
        need(self.emv_accel > 0, "emv_accel", "> 0")
        need(self.emv_decel > 0, "emv_decel", "> 0")
        need(self.emv_min_gap >= 0, "emv_min_gap", ">= 0")
        need(self.emv_headway >= 0, "emv_headway", ">= 0")
        need(self.siren_range >= 0, "siren_range", ">= 0 m")
        need(0.0 <= self.rho <= 1.0, "rho", "a number in [0, 1]")

    # Derived values -------------------------------------------------------------------------
    @property
    def K(self) -> int:
        """Number of slots."""
        return self.max_vehicles

    @property
    def n_actions(self) -> int:
        """Centralized actions: one per slot plus "instruct nobody" (index K)."""
        return self.max_vehicles + 1

    @property
    def reaction_p(self) -> float:
        """Per-step success probability of the geometric reaction time, ``dt / reaction_mean``."""
        return self.dt / self.reaction_mean

    def t_max(self, v_b: Any) -> Any:
        """Step limit for background speed ``v_b`` (array or scalar): ``ceil(L / (v_b dt))``."""
        import numpy as np

        if self.max_steps is not None:
            return np.full(np.shape(v_b), self.max_steps, dtype=np.int32)
        # The small tolerance keeps 150 / (5 * 0.2) at 150, not 151, despite rounding.
        # Clipped so that a tiny v_b cannot overflow int32 (and truncate at once).
        steps = np.ceil(self.road_length / (np.asarray(v_b) * self.dt) - 1e-9)
        return np.minimum(steps, _INT32_MAX).astype(np.int32)


_INT32_MAX = 2**31 - 1  # np.iinfo(np.int32).max, without its ~1 us per call (once per reset)

PRESETS = ("paper", "su2020ev_code", "multi_agent_dqjl_code", "realistic")


def preset_path(name: str) -> Path:
    """Path of a shipped preset YAML; an unknown name is a ConfigError listing the presets."""
    return shipped_path("scenarios", name, "scenario preset", or_path=False)


def load_params(path: str | Path) -> Params:
    """Load a scenario YAML file strictly (every field, no unknown keys)."""
    return from_mapping(Params, read_yaml(path), source=str(path))


def load_preset(name: str) -> Params:
    """Load a shipped preset by name (``paper``, ``realistic``, ...) or a path to a YAML file."""
    return load_params(shipped_path("scenarios", name, "scenario preset", or_path=False))


def make_params(preset: str | Params = "paper", **overrides: Any) -> Params:
    """A preset with validated overrides, e.g. ``make_params("paper", car_following="idm")``."""
    base = preset if isinstance(preset, Params) else load_preset(preset)
    if not overrides:
        return base
    return override(base, overrides, source="scenario overrides")
