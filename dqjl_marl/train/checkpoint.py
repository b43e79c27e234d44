"""Save and load training checkpoints atomically (model, target, optimizer, replay buffer,
exploration, counters, env states and every RNG state), so a resumed run continues exactly.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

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
    """Read a checkpoint; anything wrong is a :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        # Our own files: they hold numpy RNG states and arrays, so weights_only=False.
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {path} is corrupted or unreadable ({type(exc).__name__}: {exc}); "
            "the run's other files were left as they were"
        ) from None
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise CheckpointError(f"{path} is not a dqjl training checkpoint (expected {fmt})")
    return data
