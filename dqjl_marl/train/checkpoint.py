"""Save and load training checkpoints atomically (model, target, optimizer, replay buffer,
exploration, counters, env states and every RNG state), so a resumed run continues exactly.

A checkpoint holds tensors and plain Python data only (dicts, lists, strings, numbers: the
numpy RNG states are their plain ``bit_generator.state`` dicts, the env state arrays are
tensors), and is read with ``torch.load(weights_only=True)``: loading a run folder given as
``--policy RUN`` or ``--resume RUN`` cannot run code. Checkpoints of dqjl_marl 0.1.0 and earlier
pickled numpy arrays; they are refused with a message saying how to convert a trusted one
(``python -m dqjl_marl.train.checkpoint convert PATH``).
"""

from __future__ import annotations

import os
import pickle
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "dqjl-central-dqn/1"
MARL_FORMAT = "dqjl-marl/1"
"""Format tags of the centralized and the multi-agent trainers' checkpoints."""


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or not a dqjl training checkpoint."""


def save(path: Path, payload: dict[str, Any], fmt: str = FORMAT) -> None:
    """Write ``payload`` to ``path`` atomically (temporary file in the same folder + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"format": fmt, **payload}, tmp)
    os.replace(tmp, path)


def copy(src: Path, dst: Path) -> None:
    """Atomic copy of a checkpoint file (``last`` -> ``best``)."""
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def load(path: Path, fmt: str = FORMAT) -> dict[str, Any]:
    """Read a checkpoint (``weights_only=True``); anything wrong is a :class:`CheckpointError`
    naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights_only" in str(exc) or "Weights only" in str(exc):
            raise CheckpointError(
                f"checkpoint {path} holds pickled Python objects (dqjl_marl <= 0.1.0 stored numpy"
                " arrays in checkpoints); checkpoints are loaded with weights_only=True only, so"
                " that a run folder cannot run code. If you trust the file, convert it once:"
                f" python -m dqjl_marl.train.checkpoint convert {path}"
            ) from None
        raise CheckpointError(_unreadable(path, exc)) from None
    except Exception as exc:
        raise CheckpointError(_unreadable(path, exc)) from None
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise CheckpointError(f"{path} is not a dqjl training checkpoint (expected {fmt})")
    return data


def load_weights(model: Any, data: dict[str, Any], path: Path) -> Any:
    """Load a checkpoint's ``model`` weights into ``model`` (every trainer's ``load_model``);
    returns it in eval mode. A mismatch is a :class:`CheckpointError` naming the file."""
    try:
        model.load_state_dict(data["model"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: model does not match the run's config ({exc})") \
            from None
    return model.eval()


def _unreadable(path: Path, exc: Exception) -> str:
    return (f"checkpoint {path} is corrupted or unreadable ({type(exc).__name__}: {exc}); "
            "the run's other files were left as they were")


def to_plain(obj: Any) -> Any:
    """``obj`` with numpy arrays as tensors and numpy scalars as Python numbers (what
    ``weights_only=True`` loads), recursively through dicts, lists and tuples."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_plain(v) for v in obj)
    return obj


def as_numpy(value: Any) -> np.ndarray:
    """A stored array (a tensor; a numpy array in converted old checkpoints) as numpy."""
    return value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def convert_legacy(path: Path) -> None:
    """Rewrite a *trusted* checkpoint of dqjl_marl <= 0.1.0 (pickled numpy arrays) in place so
    that it loads with ``weights_only=True`` (numpy arrays become tensors)."""
    path = Path(path)
    data = torch.load(path, map_location="cpu", weights_only=False)  # the caller trusts it
    if not isinstance(data, dict) or "format" not in data:
        raise CheckpointError(f"{path} is not a dqjl training checkpoint")
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(to_plain(data), tmp)
    os.replace(tmp, path)


def _main(argv: list[str]) -> int:  # pragma: no cover - exercised by hand
    if len(argv) < 2 or argv[0] != "convert":
        print("usage: python -m dqjl_marl.train.checkpoint convert CHECKPOINT.pt ...",
              file=sys.stderr)
        return 2
    for p in argv[1:]:
        convert_legacy(Path(p))
        print(f"converted {p}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main(sys.argv[1:]))
