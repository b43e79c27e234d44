#!/usr/bin/env bash
# Install (scripts/setup.sh) and run the default test suite: ruff, then pytest (slow tests excluded).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check dqjl_marl tests benchmarks scripts
.venv/bin/python -m pytest -q "$@"
