# On the GPU machine (carry .whl), about 3 min: the kernels not yet timed on a GPU against the
# measured ones. "fused-split" (hidden sizes padded to 208 in power-of-two blocks) against
# "fused" (256) on the walker2d-sized planner (1 seed); "rollout" (the whole horizon in one
# kernel per CEM iteration) on the pendulum-mbbl e2e planner (E, 10 seeds) and walker2d E and
# TSinf, against fused and XLA bf16. A case that fails to lower is recorded with its error.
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
for rw in "16 4" "32 4" "64 4" "128 8"; do
  set -- $rw
  cases+=(--case "{$P, \"kernel\": \"rollout\", \"compute_dtype\": \"bfloat16\", \"block_rows\": $1, \"num_warps\": $2}")
done
cases+=(--case "{$P, \"kernel\": \"rollout\", \"compute_dtype\": \"float32\", \"block_rows\": 32, \"num_warps\": 4}")
cases+=(--case "{$W, \"propagation\": \"expectation\", \"kernel\": \"rollout\", \"compute_dtype\": \"bfloat16\", \"block_rows\": 32, \"num_warps\": 4}")
for rw in "32 4" "64 4" "128 8"; do   # TSinf, the issue's walker2d target configuration
  set -- $rw
  cases+=(--case "{$W, \"propagation\": \"tsinf\", \"kernel\": \"rollout\", \"compute_dtype\": \"bfloat16\", \"block_rows\": $1, \"num_warps\": $2}")
done
python3 benchmarks/profile_planner.py --out "$OUT/kernels.jsonl" "${cases[@]}" 2>&1 | grep -v -i warn
# KERNELS_THEN_E2E=1: in the same call, run the pendulum end-to-end experiment with the fastest
# pendulum planner just timed (kernel, dtype, tile), limited to what is left of KERNELS_BUDGET s.
if [[ ${KERNELS_THEN_E2E:-0} == 1 ]]; then
  flags=$(python3 - "$OUT/kernels.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
ok = [r for r in rows if r.get("problem") == "pendulum" and "error" not in r]
best = min(ok, key=lambda r: r["ms_per_call"])
f = f"--planner-kernel {best['kernel']} --planner-dtype {best['compute_dtype']}"
if best["kernel"] != "xla":
  f += f" --planner-block-rows {best.get('block_rows', 128)} --planner-warps {best.get('num_warps', 8)}"
print(f)
PY
)
  left=$(( ${KERNELS_BUDGET:-580} - SECONDS ))
  echo "e2e with: $flags (limit $left s)" | tee "$OUT/e2e_flags.txt"
  E2E_PARTS=pendulum E2E_PENDULUM_LIMIT=$left bash benchmarks/gpu_e2e.sh $flags
fi
