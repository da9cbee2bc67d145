#!/usr/bin/env bash
# One GPU call: DATS at n = 1 on pendulum-mbbl (the paper's task definition) and on pendulum
# (gymnasium's), the paper's preset, 10 seeds vmapped. Small outputs are copied under $OUT.
set -euo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
for env in pendulum-mbbl pendulum; do
  start=$SECONDS
  python3 -m dats_jax.cli train --algo dats --env "$env" --delay 1 --preset paper --seeds 10 \
    --out "/tmp/runs/$env" 2>&1 | tr '\r' '\n' | tail -n 3
  echo "$env: wall $((SECONDS - start)) s (process start and compiles included)"
  mkdir -p "$OUT/$env"
  cp /tmp/runs/$env/{config.json,metrics.jsonl,summary.csv,learning_curve.png} "$OUT/$env/"
done
