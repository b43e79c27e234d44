"""One SUMO episode from a core scenario (docs/model.md §11), returning the docs/model.md §7
metric names.

How the core scenario is put into SUMO (the choices are documented in ``docs/results_sumo.md``):

- **Insertion.** Every non-EMV gets its own vType (length ``l_i``, ``decel = b*_i``, top speed
  ``v_b``, SUMO's default Krauss car-following with ``minGap = idm_min_gap``,
  ``tau = idm_headway``, ``accel = idm_accel``, dawdling ``sigma`` 0 by default so that a free
  vehicle drives at exactly ``v_b`` as in the MDP) and is inserted at its exact front position,
  lane and speed with ``--insertion-checks none``. SUMO inserts vehicles at the end of its first
  step, so the harness runs that step before model time ``t = 0`` starts.
- **EMV.** ``vClass="emergency"``, length ``emv_length``, SUMO's IDM with the core's EMV
  parameters, top speed ``emv_max_speed`` (10 m/s), starting at ``v_b`` in the EMV lane with its
  front exactly at the start of the study edge: it is inserted on the approach edge at
  ``departPos`` = the approach length (SUMO positions are fronts), its body still on the approach.
  It keeps its lane (lane-change mode 0) except for ``bluelight``, whose device steers it.
- **Non-EMV lane changes.** Off by default (lane-change mode 0), as in the MDP, where a vehicle
  only leaves its lane by pulling over; ``SumoConfig.lane_changes`` gives SUMO's LC2013 back.
- **A yield.** On an instruction at step ``t`` the reaction time ``r`` is drawn exactly as the
  core draws it (``rng.geometric(key, REACTION, t, slot, dt / 2.3 s)``); from step ``t + r`` the
  vehicle brakes with the core's per-step deceleration ``max(0, b* + eps)`` (same noise draws,
  ``eps ~ N(0, sigma_lane)``) commanded with ``setSpeed`` (speed mode 27: SUMO's safe speed still
  applies, its comfortable-deceleration cap does not), and ``setSpeed(0)`` holds it once stopped
  (``slowDown`` would let it speed up again).
- **Pull-over.** A stopped, yielding EMV-lane vehicle gets a roadside **parking stop** at its
  position (``setStop(..., flags=PARKING)``): it leaves the lane for the shoulder at once,
  whether or not the curb lane has a gap (SUMO never changes lanes into a lane without a gap).
  In the MDP it lands in lane 1; here it is off both lanes, so it can never collide there. For the
  closed-loop policies a parked vehicle is shown in lane 1 at its position, as the MDP shows it.
  ``SumoConfig(pullover="lane_change")`` uses a gap-respecting TraCI lane change instead (the
  paper's ``changeLane``): it may wait for ever next to stopped curb-lane vehicles.
- **Metrics.** ``emv_passing_time``: EMV front from 0 to L, interpolated within the step;
  ``clear_time``: first time no on-segment vehicle is in the EMV lane (NaN if not before the EMV
  passes; ``bluelight`` vehicles never leave their lane, they shift sideways); ``collided``: a
  SUMO collision (gap below zero: ``--collision.mingap-factor 0``, action ``warn``);
  ``n_instructed``; ``vehicle_delay``: time lost by the non-EMVs against ``v_b`` while on the
  segment until the EMV passes. Extra: ``n_emergency_brakes``, ``n_collisions``, ``sim_steps``.

libsumo is the default backend (one simulation per process, no socket); traci on request. The
:class:`Session` starts SUMO once per process and ``load()``s every further episode.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dqjl_marl.core import rng
from dqjl_marl.core.emv import lane0_leader, siren_instructions
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State, sort_order
from dqjl_marl.sumo.network import (
    APPROACH,
    EXIT,
    STUDY,
    SUMO_LANE,
    build_network,
)
from dqjl_marl.sumo.session import (  # noqa: F401 (re-exported)
    _LC_RESPECT_GAPS,
    _ROUTE,
    _ROUTE_STUDY,
    _STOP_PARKING,
    _YIELD_SPEED_MODE,
    BACKENDS,
    EMV_ID,
    PULLOVERS,
    Session,
    SumoConfig,
    _import_backend,
    close_sessions,
    route_file,
    session,
)


class Controller:
    """Decides the yield instructions of one episode (see :mod:`dqjl_marl.sumo.systems`).

    ``needs_state``: build the live core state every step for :meth:`instruct`.
    ``bluelight``: run SUMO's ``device.bluelight`` on the EMV (sublane model) instead.
    """

    name = "controller"
    needs_state = False
    bluelight = False

    def reset(self, state: State, params: Params) -> None:
        """Called before the episode with the core's initial state (batch of one)."""

    def instruct(self, t: int, live: State | None, params: Params) -> np.ndarray:
        """(K,) bool: the vehicles told to yield at step ``t``."""
        raise NotImplementedError


@dataclass
class EpisodeResult:
    """Metrics (docs/model.md §7 names where they make sense in SUMO) and the episode's records."""

    metrics: dict[str, float | int | bool]
    instructed_at: np.ndarray
    """(K,) step of each slot's instruction, -1 if never (the T* actually applied)."""
    wall_s: float
    info: dict[str, Any] = field(default_factory=dict)
    trajectory: dict[str, np.ndarray] | None = None


def _subscribe_vars():
    import traci.constants as tc

    return (tc.VAR_ROAD_ID, tc.VAR_LANEPOSITION, tc.VAR_LANE_INDEX, tc.VAR_SPEED, tc.VAR_STOPSTATE)


class SumoInsertionError(ValueError):
    """SUMO cannot insert a scenario as given (a speed above the lane limit, a position SUMO
    refuses): an input error of the scenario, not a crash."""


def _add_vehicle(veh: Any, vid: str, route: str, **kw: str) -> None:
    """``veh.add``; SUMO's refusal (a ``TraCIException``) becomes a :class:`SumoInsertionError`
    naming the vehicle and SUMO's reason."""
    try:
        veh.add(vid, route, **kw)
    except Exception as exc:
        raise SumoInsertionError(
            f"SUMO cannot insert vehicle {vid!r} (departPos {kw.get('departPos')} m, departSpeed"
            f" {kw.get('departSpeed')} m/s): {exc}"
        ) from None


def run_episode(
    state: State,
    params: Params,
    controller: Controller,
    config: SumoConfig | None = None,
    sess: Session | None = None,
    record: bool = False,
    on_step: Callable[[int, Any], None] | None = None,
) -> EpisodeResult:
    """Simulate one scenario in SUMO under ``controller``.

    Args:
        state: the core's initial state of the scenario (a batch of one; use
            ``core.take(state, [i])`` for row ``i``). Its episode key seeds the reaction and
            braking draws (as in the core) and SUMO's own random number generator.
        params: the scenario family (``road_length``, ``dt``, the EMV, ...).
        controller: the system (see :func:`dqjl_marl.sumo.systems.make_system`).
        config: SUMO settings (default :class:`SumoConfig`).
        sess: the SUMO session (default: the process-wide one of ``config.backend``).
        record: keep per-step arrays (x, lane, v, emv_x) in the result.
        on_step: debugging hook ``on_step(t, api)`` called before each step.

    Returns:
        An :class:`EpisodeResult`.

    Raises:
        SumoInsertionError: SUMO cannot insert the scenario (``v_b`` above the network's lane
            speed limit, a position it refuses); a ``ValueError``.
        SumoNotAvailable: the ``sumo`` extra is not installed.
    """
    if state.batch_size != 1:
        raise ValueError(f"run_episode takes one scenario (batch of 1), got {state.batch_size}")
    cfg = config or SumoConfig()
    ep = _Episode(state, params, controller, cfg, sess or session(cfg.backend), record)
    t = 0
    for t in range(ep.max_steps):
        ep.decide(t)  # the system decides (state at model time t)
        ep.apply_yields(t)  # brake at b* + noise, hold at 0, park when stopped in the EMV lane
        if on_step is not None:
            on_step(t, ep.api)
        ep.advance(t)  # SUMO moves everybody; read the new positions back
        if not math.isnan(ep.emv_pass):
            break
    return ep.result(t + 1)


class _Episode:
    """One SUMO episode's state: :func:`run_episode` calls :meth:`decide`, :meth:`apply_yields`
    and :meth:`advance` once per step, then :meth:`result`. The constructor starts SUMO with
    the scenario's network, routes and seed, and inserts every vehicle and the EMV."""

    def __init__(self, state: State, params: Params, controller: Controller, cfg: SumoConfig,
                 sess: Session, record: bool) -> None:
        self.state, self.params, self.controller, self.cfg, self.sess = (
            state, params, controller, cfg, sess)
        self.t_wall = time.perf_counter()
        self.dt, self.L, self.K = params.dt, params.road_length, state.n_slots
        self.key = state.key[:1]
        self.v_b = float(state.v_b[0])
        self.sumo_seed = int(self.key[0] % np.uint64(2**31 - 1))
        self.spec = cfg.net_spec(params)
        self._start()
        self._insert()
        self._records(record)
        controller.reset(state, params)

    def _start(self) -> None:
        cfg, params, spec, v_b = self.cfg, self.params, self.spec, self.v_b
        net = build_network(spec)
        routes = route_file(params)
        args = [
            "-n", str(net), "-r", str(routes),
            "--step-length", f"{self.dt}",
            "--begin", "0",
            "--seed", str(self.sumo_seed),
            "--insertion-checks", "none",
            "--collision.action", "warn",
            "--collision.mingap-factor", "0",
            "--collision.check-junctions", "false",
            "--time-to-teleport", "-1",
            "--default.speeddev", "0",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]
        if self.controller.bluelight:
            args += [
                "--lateral-resolution", f"{cfg.lateral_resolution}",
                "--device.bluelight.explicit", EMV_ID,
                "--device.bluelight.reactiondist", f"{params.siren_range}",
            ]
        if v_b > spec.speed_limit:
            raise SumoInsertionError(
                f"v_b = {v_b:g} m/s is above the SUMO network's lane speed limit of"
                f" {spec.speed_limit:g} m/s, so SUMO cannot insert the vehicles at v_b; valid:"
                f" v_b <= {spec.speed_limit:g} m/s"
            )
        self.sess.run(args)
        self.api = self.sess.api

    def _insert(self) -> None:
        """Insert the scenario (slot k is vehicle "v<k>", its own vType "t<k>")."""
        state, params, cfg, v_b = self.state, self.params, self.cfg, self.v_b
        veh, vt = self.api.vehicle, self.api.vehicletype
        self.veh = veh
        self.real = real = state.real[0]
        # rho < 1: these yield by the siren rule (docs/model.md §8)
        self.unconnected = real & ~state.connected[0]
        self.slots = slots = np.nonzero(real)[0]
        self.ids = ids = [f"v{k}" for k in range(self.K)]
        self.lane0 = lane0 = state.lane[0].astype(int)
        x0, length, b_star = state.x[0], state.length[0], state.b_star[0]
        self.x0, self.length, self.b_star = x0, length, b_star
        lc_mode = 1621 if (cfg.lane_changes or self.controller.bluelight) else 0
        for k in slots:
            tid = f"t{k}"
            vt.copy("DEFAULT_VEHTYPE", tid)
            vt.setLength(tid, float(length[k]))
            vt.setMaxSpeed(tid, v_b)
            vt.setDecel(tid, float(b_star[k]))
            vt.setApparentDecel(tid, float(b_star[k]))
            vt.setEmergencyDecel(tid, max(cfg.emergency_decel, float(b_star[k])))
            vt.setAccel(tid, params.idm_accel)
            vt.setMinGap(tid, params.idm_min_gap)
            vt.setTau(tid, params.idm_headway)
            vt.setImperfection(tid, cfg.sigma)
            vt.setSpeedFactor(tid, 1.0)
            vt.setSpeedDeviation(tid, 0.0)
            _add_vehicle(veh, ids[k], _ROUTE_STUDY, typeID=tid, depart="0",
                         departLane=str(SUMO_LANE[lane0[k]]), departPos=f"{x0[k]:.6f}",
                         departSpeed=f"{v_b:.6f}")
            if lc_mode != 1621:
                veh.setLaneChangeMode(ids[k], lc_mode)
        _add_vehicle(veh, EMV_ID, _ROUTE, typeID="emv_type", depart="0",
                     departLane=str(SUMO_LANE[0]), departPos=f"{self.spec.approach_length:.6f}",
                     departSpeed=f"{v_b:.6f}")
        if not self.controller.bluelight:
            veh.setLaneChangeMode(EMV_ID, 0)
        self.api.simulationStep()  # insertion happens at the end of SUMO's first step
        present = set(veh.getIDList())
        missing = [i for i in [*(ids[k] for k in slots), EMV_ID] if i not in present]
        if missing:
            raise SumoInsertionError(f"SUMO did not insert {missing} (exact insertion failed)")
        svars = _subscribe_vars()
        for vid in [*(ids[k] for k in slots), EMV_ID]:
            veh.subscribe(vid, svars)
        self.sub = veh.getSubscriptionResults
        self.ROAD, self.POS, self.LANE, self.SPEED, self.STOP = svars
        spec, L = self.spec, self.L
        self.offsets = {APPROACH: -spec.approach_length, STUDY: 0.0, EXIT: L}
        self.edge_length = {APPROACH: spec.approach_length, STUDY: L, EXIT: spec.exit_length}

    def _records(self, record: bool) -> None:
        """Per-slot episode records."""
        K, real, v_b, cfg, params = self.K, self.real, self.v_b, self.cfg, self.params
        self.z = np.zeros(K, dtype=bool)
        self.instructed_at = np.full(K, -1, dtype=np.int32)
        self.brake_from = np.full(K, np.iinfo(np.int32).max, dtype=np.int64)
        self.parked = np.zeros(K, dtype=bool)
        self.park_asked = np.zeros(K, dtype=bool)
        self.removed = np.zeros(K, dtype=bool)  # parked by removal (a stop could not be placed)
        self.gone = ~real.copy()  # left the network (or padding)
        self.x = self.x0.copy()
        self.v = np.where(real, v_b, 0.0)
        self.sumo_lane = np.array([SUMO_LANE[y] for y in self.lane0])
        self.lost = np.zeros(K)
        self.emv_x, self.emv_v = 0.0, v_b
        self.emv_pass = math.nan
        self.clear_time = math.nan
        self.collided, self.n_coll, self.n_ebrake = False, 0, 0
        max_time = cfg.max_time if cfg.max_time is not None else 3.0 * self.L / v_b + 60.0
        self.max_steps = math.ceil(max_time / self.dt)
        self.sig = (params.decel_noise_lane0, params.decel_noise_lane1)
        self.traj: dict[str, list] | None = (
            {"x": [], "lane": [], "v": [], "emv_x": [], "z": []} if record else None
        )
        self.on_seg = real & ~self.gone & (self.x - self.length <= self.L)

    def model_lane(self) -> np.ndarray:
        return np.where(self.parked, 1, np.where(self.sumo_lane == SUMO_LANE[0], 0, 1)).astype(
            np.int8)

    def live_state(self, t: int) -> State:
        """The live SUMO state as a core State (what a roadside unit would see)."""
        real, x, v, length, L = self.real, self.x, self.v, self.length, self.L
        lane = self.model_lane()
        departed = real & (self.gone | (x - length > L))
        active = real & ~departed
        xs = np.where(real, x, 0.0)
        vs = np.where(active, v, 0.0)
        rear, lead_v = lane0_leader(xs[None], vs[None], length[None],
                                    (active & (lane == 0))[None])
        # Remaining reaction steps as the core counts them at the start of step t (a yield
        # instructed at t0 with draw r brakes from step t0 + r = brake_from): what a connected
        # vehicle reports (the planner's belief=reported, the learner's reacted flag).
        reaction = np.where(self.z, np.maximum(self.brake_from - t, 0), 0)
        return self.state.replace(
            reaction=reaction[None].astype(self.state.reaction.dtype),
            x=xs[None], lane=lane[None], v=vs[None], z=self.z[None].copy(),
            departed=departed[None], instructed_at=self.instructed_at[None].copy(),
            order=sort_order(xs[None], lane[None], active[None], L),
            t=np.array([t], dtype=np.int32), emv_x=np.array([self.emv_x]),
            emv_v=np.array([self.emv_v]), emv_lead_rear=rear, emv_lead_v=lead_v,
        )

    def decide(self, t: int) -> None:
        """The controller's instructions at step ``t``; reaction times are drawn as in the core."""
        self.on_seg = on_seg = self.real & ~self.gone & (self.x - self.length <= self.L)
        controller, params, unconnected = self.controller, self.params, self.unconnected
        if controller.bluelight:
            return
        live = self.live_state(t) if controller.needs_state or unconnected.any() else None
        req = np.asarray(controller.instruct(t, live, params), dtype=bool).reshape(-1)[:self.K]
        if unconnected.any():  # as core.step: no instruction reaches them, the siren does
            req = (req & ~unconnected) | (siren_instructions(live, params)[0] & unconnected)
        new = req & on_seg & ~self.z
        if new.any():
            cols = np.nonzero(new)[0]
            draw = rng.geometric(np.repeat(self.key, cols.size), rng.REACTION, t, cols,
                                 params.reaction_p)
            self.z[cols] = True
            self.instructed_at[cols] = t
            self.brake_from[cols] = t + draw

    def apply_yields(self, t: int) -> None:
        """Yielders brake at b* + noise, hold at 0, and park when stopped in the EMV lane."""
        z, v, parked, sumo_lane, veh, cfg = (self.z, self.v, self.parked, self.sumo_lane,
                                             self.veh, self.cfg)
        braking = z & ~self.gone & (t >= self.brake_from)
        if not braking.any():
            return
        for k in np.nonzero(braking)[0]:
            vid = self.ids[k]
            if parked[k]:
                continue
            if v[k] <= 1e-9:
                veh.setSpeed(vid, 0.0)
                if sumo_lane[k] == SUMO_LANE[0] and not self.park_asked[k]:
                    self.park_asked[k] = True
                    if cfg.pullover == "lane_change":
                        veh.setLaneChangeMode(vid, _LC_RESPECT_GAPS)
                        veh.changeLane(vid, SUMO_LANE[1], 1e5)
                        continue
                    road = self.sub(vid)[self.ROAD]
                    if not _park(veh, vid, road, int(sumo_lane[k]), self.sub(vid)[self.POS],
                                 self.edge_length.get(road, 0.0)):
                        veh.remove(vid)  # no stop possible here: off the road all the same
                        parked[k] = self.removed[k] = True
                continue
            lane_k = 0 if sumo_lane[k] == SUMO_LANE[0] else 1
            eps = self.sig[lane_k] * float(rng.normal(self.key, rng.DECEL_NOISE, t, k)[0])
            b = max(0.0, float(self.b_star[k]) + eps)
            if t == self.brake_from[k]:
                veh.setSpeedMode(vid, _YIELD_SPEED_MODE)
                veh.setLaneChangeMode(vid, 0)
            veh.setSpeed(vid, max(0.0, v[k] - b * self.dt))

    def advance(self, t: int) -> None:
        """One SUMO step, then positions, speeds, lanes, the EMV and the records read back."""
        api, veh, sub, L, dt = self.api, self.veh, self.sub, self.L, self.dt
        x, v, gone, ids = self.x, self.v, self.gone, self.ids
        api.simulationStep()
        sim = api.simulation
        nc = sim.getCollidingVehiclesNumber()
        if nc:
            self.collided, self.n_coll = True, self.n_coll + nc
        self.n_ebrake += sim.getEmergencyStoppingVehiclesNumber()
        x_prev = x.copy()
        for k in self.slots:
            if gone[k] or self.removed[k]:
                continue
            r = sub(ids[k])
            if not r:
                gone[k] = True
                continue
            road = r[self.ROAD]
            if road in self.offsets:
                x[k] = self.offsets[road] + r[self.POS]
            v[k] = r[self.SPEED]
            self.sumo_lane[k] = r[self.LANE]
            if self.z[k] and not self.parked[k] and (r[self.STOP] & 2):  # bit 1: parking
                self.parked[k] = True
        self.lost += np.where(self.on_seg, self.v_b * dt - (x - x_prev), 0.0)
        if self.controller.bluelight:  # the device marks the vehicles that reacted to the siren
            for k in self.slots:
                if self.instructed_at[k] < 0 and not gone[k] and veh.getParameter(
                        ids[k], "rescueLane"):
                    self.instructed_at[k] = t
        r = sub(EMV_ID)
        ex_old = self.emv_x
        if r:
            self.emv_x = self.offsets.get(r[self.ROAD], math.nan) + r[self.POS]
            self.emv_v = r[self.SPEED]
        if math.isnan(self.emv_pass) and ex_old < L <= self.emv_x:
            self.emv_pass = (t + (L - ex_old) / max(self.emv_x - ex_old, 1e-12)) * dt
        lane_now = self.model_lane()
        on_seg_new = self.real & ~gone & (x - self.length <= L)
        if math.isnan(self.clear_time) and not (on_seg_new & (lane_now == 0)).any():
            self.clear_time = (t + 1) * dt
        if self.traj is not None:
            self.traj["x"].append(x.copy())
            self.traj["lane"].append(lane_now)
            self.traj["v"].append(v.copy())
            self.traj["emv_x"].append(self.emv_x)
            self.traj["z"].append(self.z.copy())

    def result(self, steps: int) -> EpisodeResult:
        """Metrics (docs/model.md §7 names where they make sense in SUMO) and the records."""
        real, v_b, L, emv_pass = self.real, self.v_b, self.L, self.emv_pass
        n = int(real.sum())
        metrics: dict[str, float | int | bool] = {
            "clear_time": self.clear_time,
            "emv_passing_time": emv_pass,
            "collided": bool(self.collided),
            "n_instructed": int((self.instructed_at >= 0).sum()),
            "vehicle_delay": float((np.maximum(self.lost, 0.0) * real).sum() / v_b / max(n, 1)),
            "length": steps,
            "n_vehicles": n,
            "v_b": v_b,
            "spacing": L / n,
            "terminated": not math.isnan(emv_pass),
            "truncated": math.isnan(emv_pass),
            "n_collisions": self.n_coll,
            "n_emergency_brakes": self.n_ebrake,
            "n_parked": int(self.parked.sum()),
        }
        info = {"sumo_version": self.sess.version, "backend": self.sess.backend,
                "sumo_seed": self.sumo_seed, "episode_key": int(self.key[0])}
        trajectory = None
        if self.traj is not None:
            trajectory = {k: np.asarray(v_) for k, v_ in self.traj.items()}
            trajectory["time"] = (np.arange(len(self.traj["x"])) + 1) * self.dt
        return EpisodeResult(metrics, self.instructed_at, time.perf_counter() - self.t_wall,
                             info, trajectory)


def _park(veh: Any, vid: str, road: str, lane_index: int, pos: float, length: float) -> bool:
    """A roadside parking stop where the stopped vehicle stands (it leaves its lane at once).

    Returns False when SUMO refuses the stop (e.g. off the known edges); the caller then takes
    the vehicle off the road by removing it.
    """
    if length <= 0:
        return False
    try:
        veh.setStop(vid, road, pos=min(pos + 0.1, length), laneIndex=lane_index,
                    duration=1e6, flags=_STOP_PARKING,
                    startPos=max(0.0, min(pos - 0.5, length - 0.6)))
    except Exception:
        return False
    return True
