#!/usr/bin/env bash
# Install (scripts/setup.sh) and run the main job: one siren episode and one all_now episode,
# written to runs/demo (metrics JSON and time-space diagram PNG).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/dqjl simulate --policy siren --n 12 --v-b 5 --seed 0 --out runs/demo
