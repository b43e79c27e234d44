#!/usr/bin/env bash
# Install (scripts/setup.sh) and run the quick reproduction of the paper's study:
# `dqjl reproduce --profile quick` writes runs/reproduce-quick/report.md and report.html
# (at most 15 minutes with the install on a 2-core machine; rerun to resume an interrupted run).
# Extra arguments go to dqjl reproduce, e.g. `bash scripts/reproduce.sh --profile paper`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/dqjl reproduce --profile quick "$@"
