"""Fixtures of the training tests: one tiny finished run shared by several tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from train_helpers import TINY, train_cli


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """One finished tiny paper_ddqn run folder."""
    run = tmp_path_factory.mktemp("smoke") / "run"
    res = train_cli(["--config", "paper_ddqn", "--run-dir", str(run), *TINY])
    assert res.exit_code == 0, res.output
    return run
