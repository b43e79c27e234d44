"""Env tests: headless matplotlib for the ``human`` render mode."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")
