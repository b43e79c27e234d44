#!/usr/bin/env bash
# Create .venv (once) and install dqjl_marl with the dev, ray and sumo extras, at the tested
# versions pinned in constraints.txt.
# Idempotent: a second run only checks that everything is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade "pip>=24" >/dev/null
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev,ray,sumo]"
