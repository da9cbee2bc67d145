#!/usr/bin/env bash
# One GPU call: planner timing by precision (+ plan-quality check), and a short paper-preset
# pendulum run (10 seeds, 5 planning trials) in float32 and in bfloat16. Results under $OUT.
set -euo pipefail
. benchmarks/gpu_setup.sh
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
python3 benchmarks/precision.py --out "$OUT/precision.json" > /dev/null
for dt in float32 bfloat16; do
  start=$SECONDS
  python3 -m dats_jax.cli train --algo dats --env pendulum --delay 1 --preset paper --seeds 10 \
    --trials 5 --planner-dtype $dt --out /tmp/runs/pend-$dt 2>&1 | tr '\r' '\n' | tail -n 1
  echo "pendulum $dt: wall $((SECONDS - start)) s for 6 trials, process start and compiles included"
  cp /tmp/runs/pend-$dt/summary.csv "$OUT/pendulum_paper_5trials_$dt.csv"
done
