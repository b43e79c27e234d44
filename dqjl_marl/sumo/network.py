"""The SUMO network of the validation (docs/model.md §11), built with ``netconvert`` into a cache
folder.

Three straight two-lane edges in a row, all on the x axis::

    approach [-A, 0]  ->  study [0, L]  ->  exit [L, L + E]

Model lane 0 (the EMV lane) is SUMO lane index 1 (the leftmost lane), model lane 1 (the curb lane)
is SUMO lane index 0. The network has no internal junction lanes (``--no-internal-links``), so a
position on an edge maps to the model's ``x`` by adding the edge's offset (:func:`model_x`).

The net only depends on a few numbers (L, A, E, lane width, speed limit) and the SUMO version; it
is built once into ``<cache>/<hash>/`` (cache: ``$DQJL_SUMO_CACHE`` or
``~/.cache/dqjl_marl/sumo``). Builders write into a temporary folder and rename it into place, so
concurrent workers never see a half-written network.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

#: Edge ids in driving order.
APPROACH, STUDY, EXIT = "approach", "study", "exit"
#: SUMO lane index of model lane 0 (EMV lane) and model lane 1 (curb lane).
SUMO_LANE = (1, 0)


SUMO_EXTRA = "pip install -c constraints.txt 'dqjl_marl[sumo]'"
"""How to install SUMO for dqjl_marl: the ``sumo`` extra (eclipse-sumo, libsumo, traci,
sumolib; about 300 MB of wheels), pinned in ``constraints.txt``."""


class SumoNotAvailable(RuntimeError):
    """SUMO (the ``eclipse-sumo`` / ``libsumo`` / ``traci`` pip packages of the ``sumo`` extra)
    cannot be used."""


@dataclass(frozen=True)
class NetSpec:
    """Geometry of the validation network. Units in brackets."""

    road_length: float
    """``L`` [m]: length of the study edge (``params.road_length``)."""
    approach_length: float = 100.0
    """``A`` [m]: approach edge before the study edge (where the EMV is inserted)."""
    exit_length: float = 300.0
    """``E`` [m]: exit edge after the study edge (vehicles leave the network at its end)."""
    lane_width: float = 3.2
    """Lane width [m] (SUMO's default)."""
    speed_limit: float = 16.67
    """Speed limit of every lane [m/s]; vehicle types cap the speeds below it."""

    def __post_init__(self) -> None:
        for name in ("road_length", "approach_length", "exit_length", "lane_width", "speed_limit"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and val > 0):
                raise ValueError(f"network {name} = {val!r} is invalid; valid: a number > 0")

    def offset(self, edge: str) -> float:
        """Model ``x`` of the start of ``edge`` [m]."""
        return {APPROACH: -self.approach_length, STUDY: 0.0, EXIT: self.road_length}[edge]


def sumo_home() -> Path:
    """``SUMO_HOME`` of the ``eclipse-sumo`` pip package (never a system SUMO)."""
    try:
        import sumo  # the eclipse-sumo package
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SumoNotAvailable(
            f"SUMO is not installed; it is the optional extra 'sumo' of dqjl_marl: {SUMO_EXTRA}"
        ) from exc
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str = "sumo") -> Path:
    """Path of a SUMO binary (``sumo``, ``netconvert``) of the pip package; clear error if none."""
    path = sumo_home() / "bin" / name
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise SumoNotAvailable(
            f"SUMO binary {name!r} not found or not executable at {path}; reinstall the "
            f"'sumo' extra ({SUMO_EXTRA} --force-reinstall)"
        )
    return path


def sumo_version() -> str:
    """Version of the SUMO pip packages, e.g. ``1.28.0``."""
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # pragma: no cover - metadata missing
        out = subprocess.run(
            [str(sumo_binary()), "--version"], capture_output=True, text=True, check=False
        ).stdout
        return out.split("\n")[0].split()[-1] if out else "unknown"


def cache_root() -> Path:
    """Where networks are cached: ``$DQJL_SUMO_CACHE`` or ``~/.cache/dqjl_marl/sumo``."""
    env = os.environ.get("DQJL_SUMO_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "dqjl_marl" / "sumo"


_NODES = """<nodes>
  <node id="n0" x="{x0:.3f}" y="0" type="priority"/>
  <node id="n1" x="0" y="0" type="priority"/>
  <node id="n2" x="{x2:.3f}" y="0" type="priority"/>
  <node id="n3" x="{x3:.3f}" y="0" type="priority"/>
</nodes>
"""
_EDGES = """<edges>
  <edge id="{a}" from="n0" to="n1" numLanes="2" speed="{v}" width="{w}" length="{la}"/>
  <edge id="{s}" from="n1" to="n2" numLanes="2" speed="{v}" width="{w}" length="{ls}"/>
  <edge id="{e}" from="n2" to="n3" numLanes="2" speed="{v}" width="{w}" length="{le}"/>
</edges>
"""


def _key(spec: NetSpec) -> str:
    blob = json.dumps({**asdict(spec), "sumo": sumo_version(), "format": 1}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_network(spec: NetSpec, cache: Path | None = None) -> Path:
    """The ``.net.xml`` of ``spec``, built with ``netconvert`` on first use and cached.

    Raises:
        SumoNotAvailable: the netconvert binary is missing or fails.
    """
    root = Path(cache) if cache is not None else cache_root()
    final = root / _key(spec)
    net = final / "dqjl.net.xml"
    if net.is_file():
        return net
    netconvert = sumo_binary("netconvert")
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
    try:
        L, A, E = spec.road_length, spec.approach_length, spec.exit_length
        (tmp / "dqjl.nod.xml").write_text(_NODES.format(x0=-A, x2=L, x3=L + E))
        (tmp / "dqjl.edg.xml").write_text(
            _EDGES.format(a=APPROACH, s=STUDY, e=EXIT, v=spec.speed_limit, w=spec.lane_width,
                          la=A, ls=L, le=E)
        )
        (tmp / "spec.json").write_text(
            json.dumps({**asdict(spec), "sumo": sumo_version()}, indent=2)
        )
        cmd = [
            str(netconvert),
            "--node-files", str(tmp / "dqjl.nod.xml"),
            "--edge-files", str(tmp / "dqjl.edg.xml"),
            "--output-file", str(tmp / "dqjl.net.xml"),
            "--no-internal-links", "true",
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--junctions.corner-detail", "0",
            "--no-warnings", "true",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0 or not (tmp / "dqjl.net.xml").is_file():
            raise SumoNotAvailable(
                f"netconvert failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}"
            )
        try:
            os.rename(tmp, final)  # atomic; fails if another builder won the race
        except OSError:
            if not net.is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return net


def model_x(spec: NetSpec, edge: str, pos: float) -> float:
    """Model ``x`` [m] of lane position ``pos`` on ``edge`` (``nan`` off the three edges)."""
    if edge == STUDY:
        return pos
    if edge == EXIT:
        return spec.road_length + pos
    if edge == APPROACH:
        return pos - spec.approach_length
    return float("nan")
