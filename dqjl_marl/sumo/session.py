"""SUMO settings (:class:`SumoConfig`), the process-wide SUMO :class:`Session` (started once,
``load()``-ed for every further episode) and the cached route file of the study network.

Split from :mod:`dqjl_marl.sumo.harness` (which runs the episodes and re-exports these
names).
"""

from __future__ import annotations

import atexit
import hashlib
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqjl_marl.core.params import Params
from dqjl_marl.runs import write_atomic
from dqjl_marl.sumo.network import (
    APPROACH,
    EXIT,
    STUDY,
    SUMO_EXTRA,
    NetSpec,
    SumoNotAvailable,
    cache_root,
    sumo_binary,
    sumo_version,
)

BACKENDS = ("libsumo", "traci")
PULLOVERS = ("park", "lane_change")
#: Lane-change mode of a TraCI pull-over request that respects the speed and brake gaps of others.
_LC_RESPECT_GAPS = 512
_ROUTE = "r0"  # the EMV's route: approach, study, exit
_ROUTE_STUDY = "r1"  # the non-EMVs' route: study, exit
EMV_ID = "emv"
#: SUMO speed mode of a yielding vehicle: safe speed, max accel, right of way, red lights
#: (31 without bit 2, so the commanded braking may exceed the vType's comfortable decel).
_YIELD_SPEED_MODE = 27
_STOP_PARKING = 1


@dataclass(frozen=True)
class SumoConfig:
    """Settings of the SUMO side of the validation. Units in brackets."""

    backend: str = "libsumo"
    """``libsumo`` (default, in-process) or ``traci`` (socket, ``traci.start`` once)."""
    sigma: float = 0.0
    """Krauss dawdling of the non-EMVs (0: a free vehicle keeps ``v_b``, as the MDP)."""
    lane_changes: bool = False
    """Let SUMO's lane-change model move non-yielding non-EMVs (default: keep lanes, as the MDP)."""
    pullover: str = "park"
    """How a stopped EMV-lane yielder leaves the lane: ``park`` (a roadside parking stop, always
    possible) or ``lane_change`` (a TraCI lane change to the curb lane that respects the gaps of
    others, as SUMO's ``changeLane`` in the paper: it waits, blocking the EMV, while there is no
    gap)."""
    lateral_resolution: float = 0.4
    """Sublane resolution [m] used by ``bluelight`` (the device needs the sublane model)."""
    emergency_decel: float = 9.0
    """Emergency deceleration of every non-EMV [m/s^2]."""
    max_time: float | None = None
    """Episode time limit [s]; None: ``3 L / v_b + 60 s``. The EMV has passed long before."""
    approach_length: float = 100.0
    """Approach edge [m]."""
    exit_length: float = 300.0
    """Exit edge [m]."""

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"SUMO backend {self.backend!r} is invalid; valid: {BACKENDS}")
        if not self.sigma >= 0 or self.sigma > 1:
            raise ValueError(f"sigma = {self.sigma!r} is invalid; valid: [0, 1]")
        if self.pullover not in PULLOVERS:
            raise ValueError(f"pullover = {self.pullover!r} is invalid; valid: {PULLOVERS}")
        if not 0 < self.lateral_resolution <= 0.4:
            raise ValueError(
                f"lateral_resolution = {self.lateral_resolution!r} is invalid; valid: (0, 0.4] m"
            )
        if self.max_time is not None and not self.max_time > 0:
            raise ValueError(f"max_time = {self.max_time!r} is invalid; valid: > 0 s or None")

    def net_spec(self, params: Params) -> NetSpec:
        return NetSpec(params.road_length, self.approach_length, self.exit_length)


# --------------------------------------------------------------------------------------------
# Session: SUMO started once per process, load() per episode
# --------------------------------------------------------------------------------------------


def _import_backend(backend: str) -> Any:
    try:
        if backend == "libsumo":
            import libsumo

            return libsumo
        import traci

        return traci
    except ImportError as exc:
        raise SumoNotAvailable(
            f"the SUMO backend {backend!r} is not installed; it is part of dqjl_marl's optional"
            f" 'sumo' extra: {SUMO_EXTRA}"
        ) from exc


class Session:
    """A SUMO process (libsumo: this process) reused for many episodes with ``load()``."""

    def __init__(self, backend: str = "libsumo") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"SUMO backend {backend!r} is invalid; valid: {BACKENDS}")
        self.backend = backend
        self._mod = _import_backend(backend)
        self._started = False
        self._label = f"dqjl-{os.getpid()}-{id(self)}"
        self.api: Any = None
        self.version = sumo_version()
        self.start_time = math.nan

    def run(self, args: list[str]) -> None:
        """Start SUMO with ``args`` (first time) or reload it with them."""
        binary = str(sumo_binary("sumo"))  # a clear error when the binary is missing
        if not self._started:
            t0 = time.perf_counter()
            if self.backend == "libsumo":
                self._mod.start([binary, *args])
                self.api = self._mod
            else:
                self._mod.start([binary, *args], label=self._label)
                self.api = self._mod.getConnection(self._label)
            self._started = True
            self.start_time = time.perf_counter() - t0
        else:
            self.api.load(args)

    def close(self) -> None:
        if self._started:
            try:
                self.api.close()
            except Exception:
                pass
            self._started = False

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_SESSIONS: dict[str, Session] = {}


def session(backend: str = "libsumo") -> Session:
    """The process-wide session of ``backend`` (created on first use)."""
    if backend not in _SESSIONS:
        if not _SESSIONS:
            atexit.register(close_sessions)
        _SESSIONS[backend] = Session(backend)
    return _SESSIONS[backend]


def close_sessions() -> None:
    for s in _SESSIONS.values():
        s.close()
    _SESSIONS.clear()


# --------------------------------------------------------------------------------------------
# Files: route file with the EMV type (cached by content)
# --------------------------------------------------------------------------------------------

_ROUTES = """<routes>
  <vType id="emv_type" vClass="emergency" guiShape="emergency" length="{length}" width="2.0"
         minGap="{min_gap}" maxSpeed="{vmax}" speedFactor="1" speedDev="0" accel="{accel}"
         decel="{decel}" emergencyDecel="9" sigma="0" tau="{tau}" carFollowModel="IDM"
         latAlignment="arbitrary">
    <param key="device.bluelight.reaction-prob-near" value="{prob}"/>
    <param key="device.bluelight.reaction-prob-far" value="{prob}"/>
  </vType>
  <route id="{route}" edges="{a} {s} {e}"/>
  <route id="{route1}" edges="{s} {e}"/>
</routes>
"""


def _write_once(folder: Path, name: str, text: str) -> Path:
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    path = folder / f"{name}-{digest}.xml"
    if not path.is_file():
        write_atomic(path, text)
    return path


def route_file(params: Params, cache: Path | None = None) -> Path:
    """Route file with the EMV vType (bluelight reaction probability 1 / reaction_mean per s)."""
    text = _ROUTES.format(
        length=params.emv_length, min_gap=params.emv_min_gap, vmax=params.emv_max_speed,
        accel=params.emv_accel, decel=params.emv_decel, tau=params.emv_headway,
        prob=f"{1.0 / params.reaction_mean:.6f}", route=_ROUTE, route1=_ROUTE_STUDY,
        a=APPROACH, s=STUDY, e=EXIT,
    )
    return _write_once(Path(cache) if cache else cache_root() / "routes", "routes", text)


# --------------------------------------------------------------------------------------------
# Controllers (what a system does each step) and the episode result
# --------------------------------------------------------------------------------------------
