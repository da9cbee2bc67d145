#!/usr/bin/env bash
# One GPU call (carry .whl), about 2 min: the whole-horizon Mosaic GPU kernel
# (`--planner-kernel wgmma-rollout`, TSinf) on the card. (1) benchmarks/wgmma_rollout_check.py:
# its states against a float32 step loop at walker2d sizes, 64 and 128 rows, and its time alone;
# (2) planner ms per action for walker2d TSinf (1 seed, n = 4 prefix) beside the per-step wgmma
# kernel in one process. ROLLOUT_CHECK_LIMIT and ROLLOUT_PLANNER_LIMIT bound the two parts.
set -uo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
timeout ${ROLLOUT_CHECK_LIMIT:-70} python3 benchmarks/wgmma_rollout_check.py \
  --out "$OUT/wgmma_rollout_check.json" 2>&1 | grep -v -i warn | cut -c1-600
W='"problem": "walker2d", "compute_dtype": "bfloat16", "propagation": "tsinf"'
timeout ${ROLLOUT_PLANNER_LIMIT:-90} python3 benchmarks/profile_planner.py \
  --out "$OUT/rollout_planner.jsonl" \
  --case "{$W, \"kernel\": \"wgmma-rollout\", \"block_rows\": 128}" \
  --case "{$W, \"kernel\": \"wgmma-rollout\", \"block_rows\": 64}" \
  --case "{$W, \"kernel\": \"wgmma\", \"block_rows\": 128}" 2>&1 | grep -v -i warn | cut -c1-600
exit 0
