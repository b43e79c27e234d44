#!/usr/bin/env bash
# distill_central with both stages after training, trained from scratch, and risk_ensemble
# measured on the same runs (docs/results_learning.md, research log, "Session 19", "Session 20":
# seeds 3 and 4; the recipe's defaults since). For each
# SEED, in parallel (one core each): train `--config distill_central seed=SEED
# risk_observation=reported q_refit_steps=8000 risk_rounds=3 risk_ensemble=1`, evaluate `best` (the refit
# Q-network masked by the third round's head alone) on the full paper_grid under realistic,
# then resume with risk_ensemble=3 (two more fits of that head on the same labels, their mean
# deployed) and evaluate again. siren's and safe_sequential's rows of the same suite come first,
# niced, as the baseline of every row.
#
# Cost: ~90 min a seed on one core where benchmarks/core_throughput.py gives ~90,000 env-steps/s
# at B = 64 (docs/benchmarks.md), plus ~5 min of evaluation each; nearly three hours at Session
# 19's ~31,000. Run nothing else beside it: every other job slows the runs in proportion.
#
#   bash scripts/stage_runs.sh OUT SEED [SEED ...]      # e.g. runs/s20 3 4
#
# SUITE (default paper_grid) and TRAIN_EXTRA (more key=value settings of the training run) make
# a smoke run of the script itself, e.g. SUITE=smoke_grid TRAIN_EXTRA="episodes=6 num_envs=4 ...".
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: bash scripts/stage_runs.sh OUT SEED [SEED ...]" >&2
    exit 2
fi
out=$1
shift
dqjl=${DQJL:-.venv/bin/dqjl}
grid=(-s "${SUITE:-paper_grid}" --preset realistic -w 1 --no-progress)
read -r -a extra <<< "${TRAIN_EXTRA:-}"
mkdir -p "$out/eval"
(
    # the seeds' evaluations wait for one of these two files
    nice -n 19 "$dqjl" evaluate -p siren "${grid[@]}" -o "$out/eval/siren" ||
        { touch "$out/eval/siren.failed"; exit 1; }
    touch "$out/eval/siren.done"
    nice -n 19 "$dqjl" evaluate -p safe_sequential "${grid[@]}" --baseline "$out/eval/siren" \
        -o "$out/eval/ss"
) > "$out/baselines.log" 2>&1 &
pids=($!)
for seed in "$@"; do
    (
        run="$out/s$seed"
        "$dqjl" train --config distill_central "seed=$seed" risk_observation=reported \
            q_refit_steps=8000 risk_rounds=3 risk_ensemble=1 eval_episodes=0 progress=false \
            "${extra[@]}" \
            --run-dir "$run"
        while [ ! -f "$out/eval/siren.done" ]; do
            if [ -f "$out/eval/siren.failed" ]; then
                echo "siren's evaluation failed: see $out/baselines.log" >&2
                exit 1
            fi
            sleep 10
        done
        "$dqjl" evaluate -p "$run" "${grid[@]}" --baseline "$out/eval/siren" -o "$out/eval/r3_s$seed"
        "$dqjl" train --resume "$run" risk_ensemble=3
        "$dqjl" evaluate -p "$run" "${grid[@]}" --baseline "$out/eval/siren" \
            -o "$out/eval/r3e3_s$seed"
    ) > "$out/s$seed.log" 2>&1 &
    pids+=($!)
done
failed=0
for pid in "${pids[@]}"; do
    wait "$pid" || failed=1
done
if [ "$failed" -ne 0 ]; then
    echo "a job failed: see $out/*.log" >&2
    exit 1
fi
echo "done: $out/eval (summary.md in each folder)"
