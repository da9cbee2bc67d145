# On the GPU machine (carry .whl): the fused kernel with hidden sizes padded to 208 in
# power-of-two blocks (kernel "fused-split") against the power-of-two one ("fused", 256) and XLA,
# on the walker2d-sized planner (1 seed) and the pendulum-mbbl e2e planner (E, 10 seeds).
. benchmarks/gpu_setup.sh
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
W='"problem": "walker2d"'
P='"problem": "pendulum", "propagation": "expectation", "seeds": 10, "delay": 1'
cases=()
for prop in tsinf ts1 expectation; do
  for k in '"kernel": "fused"' '"kernel": "fused-split"'; do
    cases+=(--case "{$W, \"propagation\": \"$prop\", $k, \"compute_dtype\": \"bfloat16\"}")
  done
done
cases+=(--case "{$W, \"propagation\": \"tsinf\", \"kernel\": \"fused-split\", \"compute_dtype\": \"float32\"}")
cases+=(--case "{$W, \"propagation\": \"tsinf\", \"kernel\": \"fused-split\", \"compute_dtype\": \"bfloat16\", \"block_rows\": 32, \"num_warps\": 4}")
for k in fused fused-split; do
  cases+=(--case "{$P, \"kernel\": \"$k\", \"compute_dtype\": \"bfloat16\"}")
done
cases+=(--case "{$P, \"kernel\": \"xla\", \"compute_dtype\": \"bfloat16\"}")
python3 benchmarks/profile_planner.py --out "$OUT/split.jsonl" "${cases[@]}" 2>&1 | grep -v -i warn
