# On the GPU machine (carry .whl and .whl-peer): second round after benchmarks/gpu_profile.sh:
# cuBLAS instead of XLA's Triton GEMMs, fused-kernel tiles, mbrl-lib side by side, and the
# pendulum-mbbl planner of the end-to-end run (E, N 500, H 50, 10 seeds vmapped) per variant.
. benchmarks/gpu_setup.sh
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .whl-peer/*.whl
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
J="$OUT/tune.jsonl"
XLA_FLAGS=--xla_gpu_enable_triton_gemm=false python3 benchmarks/profile_planner.py --out "$OUT/tune_cublas.jsonl" \
  --case '{"propagation": "tsinf"}' --case '{"propagation": "tsinf", "compute_dtype": "bfloat16"}' \
  --case '{"propagation": "expectation", "compute_dtype": "bfloat16"}' 2>&1 | grep -v -i warn
python3 benchmarks/peer_mbrl_lib.py --out "$OUT/peer_mbrl_lib.json" \
  --ours xla,float32,1 fused,bfloat16,1,128,8 2>&1 | grep -v -i warn | grep -v '^ *[]{}"0-9]'
python3 benchmarks/profile_planner.py --out "$J" \
  --case '{"propagation": "tsinf", "kernel": "fused", "compute_dtype": "bfloat16", "block_rows": 16, "num_warps": 2}' \
  --case '{"propagation": "tsinf", "kernel": "fused", "compute_dtype": "bfloat16", "block_rows": 32, "num_warps": 2}' \
  --case '{"propagation": "tsinf", "kernel": "fused", "compute_dtype": "bfloat16", "block_rows": 128, "num_warps": 16}' \
  2>&1 | grep -v -i warn
P='"problem": "pendulum", "propagation": "expectation", "seeds": 10, "delay": 1'
for flags in "" "--xla_gpu_enable_triton_gemm=false"; do
  XLA_FLAGS=$flags python3 benchmarks/profile_planner.py --out "$OUT/tune_pendulum${flags:+_cublas}.jsonl" \
    --case "{$P}" --case "{$P, \"compute_dtype\": \"bfloat16\"}" \
    --case "{$P, \"kernel\": \"fused\", \"compute_dtype\": \"bfloat16\"}" \
    --case "{$P, \"kernel\": \"fused\", \"compute_dtype\": \"bfloat16\", \"block_rows\": 64, \"num_warps\": 4}" \
    2>&1 | grep -v -i warn
done
