# On the GPU machine (carry .whl and .whl-peer), about 4 min: the fused-split planner (the
# fastest measured, benchmarks/README.md "Kernels timed on one NVIDIA H200") side by side with
# mbrl-lib on the same card (the 100x comparison), its tiles, and XLA command buffers
# (CUDA graphs) over the planner's loops, on walker2d TSinf and the pendulum-mbbl e2e planner.
# SPLIT_PEER=0 skips the mbrl-lib part (then .whl-peer need not be carried).
. benchmarks/gpu_setup.sh
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
if [[ ${SPLIT_PEER:-1} != 0 ]]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .whl-peer/*.whl
  python3 benchmarks/peer_mbrl_lib.py --out "$OUT/peer_mbrl_lib.json" \
    --ours fused-split,bfloat16,1,128,8 fused-split,bfloat16,1,32,4 xla,float32,1 2>&1 \
    | grep -v -i warn | grep -v '^ *[]{}"0-9]'
fi
W='"problem": "walker2d", "propagation": "tsinf", "kernel": "fused-split", "compute_dtype": "bfloat16"'
P='"problem": "pendulum", "propagation": "expectation", "seeds": 10, "delay": 1, "kernel": "fused-split", "compute_dtype": "bfloat16"'
cases=()
for rw in "64 4" "64 8" "128 4" "256 8" "32 2"; do
  set -- $rw
  cases+=(--case "{$W, \"block_rows\": $1, \"num_warps\": $2}" --case "{$P, \"block_rows\": $1, \"num_warps\": $2}")
done
cases+=(--case "{$W, \"unroll\": 30}" --case "{$P, \"unroll\": 50}")
python3 benchmarks/profile_planner.py --out "$OUT/split_tiles.jsonl" "${cases[@]}" 2>&1 | grep -v -i warn
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL" \
  python3 benchmarks/profile_planner.py --out "$OUT/split_command_buffer.jsonl" \
  --case "{$W}" --case "{$P}" 2>&1 | grep -v -i warn
