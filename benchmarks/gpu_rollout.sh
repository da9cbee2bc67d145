#!/usr/bin/env bash
# One GPU call (carry .whl, and .whl-peer for part 3), about 4 min: the whole-horizon Mosaic GPU
# kernel (`--planner-kernel wgmma-rollout`, TSinf) on the card. (1) benchmarks/wgmma_rollout_check.py:
# its states against a float32 step loop at walker2d sizes and its time alone, for the cases
# below; (2) planner ms per action for walker2d TSinf (1 seed, n = 4
# prefix) beside the per-step wgmma kernel in one process; (3) with ROLLOUT_PEER=1 (default),
# both beside mbrl-lib (benchmarks/peer_mbrl_lib.py). ROLLOUT_*_LIMIT bound the parts.
set -uo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
# Cases: BLOCK,SLOTS,ROWS[,ACTIVATIONS] (ROLLOUT_CASES overrides): the default ring with the
# activations in shared memory (3 slots at 128 rows) and in registers (5 slots; 3 to separate
# the slots from the register operands).
cases=${ROLLOUT_CASES:-"128,0,2000,smem 128,0,2000,registers 128,3,2000,registers"}
timeout ${ROLLOUT_CHECK_LIMIT:-90} python3 benchmarks/wgmma_rollout_check.py \
  $(for c in $cases; do echo --case "$c"; done) \
  --out "$OUT/wgmma_rollout_check.json" 2>&1 | grep -E "wgmma-rollout|Error" | cut -c1-400
W='"problem": "walker2d", "compute_dtype": "bfloat16", "propagation": "tsinf"'
timeout ${ROLLOUT_PLANNER_LIMIT:-90} python3 benchmarks/profile_planner.py \
  --out "$OUT/rollout_planner.jsonl" \
  --case "{$W, \"kernel\": \"wgmma-rollout\", \"block_rows\": 128}" \
  --case "{$W, \"kernel\": \"wgmma-rollout\", \"block_rows\": 128, \"activations\": \"registers\"}" \
  --case "{$W, \"kernel\": \"wgmma\", \"block_rows\": 128}" 2>&1 | grep sweep | cut -c1-400
if [ "${ROLLOUT_PEER:-1}" = 1 ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .whl-peer/*.whl
  timeout ${ROLLOUT_PEER_LIMIT:-100} python3 benchmarks/peer_mbrl_lib.py --propagations tsinf \
    --ours wgmma-rollout,bfloat16,1,128,8 wgmma-rollout,bfloat16,1,128,8,registers \
    wgmma,bfloat16,1,128,8 \
    --out "$OUT/peer_rollout.json" 2>&1 | grep -v -i warn | tail -n 6 | cut -c1-400
fi
exit 0
