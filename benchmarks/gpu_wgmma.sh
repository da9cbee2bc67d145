#!/usr/bin/env bash
# One GPU call (carry .whl), about 3-4 min, or 7-8 with WGMMA_E2E=1: the Mosaic GPU kernel
# (`--planner-kernel wgmma`) on the card for the first time. (1) benchmarks/wgmma_check.py: its
# ensemble forward against float32 and beside xla/fused-split bf16, timed alone, and its plans
# against float32 plans; (2) planner ms per action, wgmma beside fused-split in one process:
# walker2d TSinf / E (1 seed, n = 4 prefix) and the pendulum-mbbl e2e planner (E, 10 seeds);
# (3) with WGMMA_E2E=1 the paper's pendulum run (DATS, 10 seeds, 50 trials) with wgmma.
set -uo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
timeout ${WGMMA_CHECK_LIMIT:-200} python3 benchmarks/wgmma_check.py --out "$OUT/wgmma_check.json" \
  2>&1 | grep -v -i warn | grep -v '^ *[]{}"0-9]' | cut -c1-600
W='"problem": "walker2d", "compute_dtype": "bfloat16"'
P='"problem": "pendulum", "propagation": "expectation", "seeds": 10, "delay": 1, "compute_dtype": "bfloat16"'
cases=()
for kr in "wgmma 128" "wgmma 64" "fused-split 128"; do
  set -- $kr
  K="\"kernel\": \"$1\", \"block_rows\": $2"
  cases+=(--case "{$W, \"propagation\": \"tsinf\", $K}"
          --case "{$W, \"propagation\": \"expectation\", \"particles\": 1, $K}"
          --case "{$P, $K}")
done
timeout ${WGMMA_PLANNER_LIMIT:-200} python3 benchmarks/profile_planner.py \
  --out "$OUT/wgmma_planner.jsonl" "${cases[@]}" 2>&1 | grep -v -i warn | cut -c1-600
if [[ ${WGMMA_E2E:-0} == 1 ]]; then
  start=$SECONDS
  timeout ${WGMMA_E2E_LIMIT:-300} python3 -m dats_jax.cli train --algo dats --env pendulum-mbbl \
    --delay 1 --preset paper --seeds 10 --planner-kernel wgmma --planner-dtype bfloat16 \
    --planner-block-rows ${WGMMA_ROWS:-128} \
    --out /tmp/runs/pendulum-wgmma 2>&1 | tr '\r' '\n' | grep -v -i warn | tail -n 3
  echo "pendulum-mbbl wgmma 10 seeds x 50 trials: wall $((SECONDS - start)) s" | tee "$OUT/e2e_wall.txt"
  mkdir -p "$OUT/e2e_pendulum_wgmma"
  cp /tmp/runs/pendulum-wgmma/{config.json,summary.csv,learning_curve.png} "$OUT/e2e_pendulum_wgmma/" 2>/dev/null
fi
exit 0
