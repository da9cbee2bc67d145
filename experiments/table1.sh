#!/usr/bin/env bash
# Table 1 of the paper: DATS models trained at delay i in {1,2,4,8} plan at delay n in
# {1,2,4,8,16}, each model from 2,000 transitions (pendulum: 10 trials of 200 steps); RTAC,
# which cannot transfer, is retrained at every n with the same number of trials.
#   experiments/table1.sh [TASK] [extra options]     (default TASK: pendulum-mbbl)
# An interrupted table continues with `dats-jax transfer --resume experiments/results/table1_TASK`.
set -euo pipefail
task=${1:-pendulum-mbbl}; shift || true
dats-jax transfer --env "$task" --preset paper --trials 9 --seeds 10 \
  --train-delays 1 2 4 8 --test-delays 1 2 4 8 16 --baselines rtac --out "experiments/results/table1_$task" "$@"
