#!/usr/bin/env bash
# One GPU call: DATS on walker2d-mbbl (paper preset, n = 1), 2 planning trials of 1000 steps,
# 1 and 10 seeds. Trial 2's rollout time is the compile-free wall time per 1000 env steps.
set -euo pipefail
. benchmarks/gpu_setup.sh
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
for s in 1 10; do
  start=$SECONDS
  python3 -m dats_jax.cli train --algo dats --env walker2d-mbbl --delay 1 --preset paper \
    --trials 2 --seeds $s --out /tmp/runs/walker-s$s 2>&1 | tr '\r' '\n' | tail -n 1
  echo "walker2d-mbbl seeds=$s: wall $((SECONDS - start)) s in all"
  cp /tmp/runs/walker-s$s/summary.csv "$OUT/walker2d-mbbl_seeds$s.csv"
  cat "$OUT/walker2d-mbbl_seeds$s.csv"
done
