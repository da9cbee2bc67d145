#!/usr/bin/env bash
# One GPU call: DATS at n = 1 on pendulum-mbbl (the paper's task definition) and on pendulum
# (gymnasium's), the paper's preset, 10 seeds vmapped; small outputs under $OUT/ENV
# (each piece through experiments/gpu_train.sh, cut at GPU_TRAIN_LIMIT seconds, default 280,
# so that both fit one 10-minute call; a cut run keeps its finished trials).
set -uo pipefail
for env in pendulum-mbbl pendulum; do
  GPU_TRAIN_LIMIT=${GPU_TRAIN_LIMIT:-280} bash experiments/gpu_train.sh "$env" --algo dats \
    --env "$env" --delay 1 --preset paper --seeds 10 "$@"
done
