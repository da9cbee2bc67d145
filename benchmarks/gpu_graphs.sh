#!/usr/bin/env bash
# One GPU call (carry .whl), about 2.5 min (estimated, not yet run): do XLA's command buffers
# (CUDA graphs) around the planner's loops, or a longer horizon unroll, shorten the pendulum e2e
# planner (pendulum-mbbl sizes: E, P 1, N 500, H 50, 5 iterations, 10 vmapped seeds, n = 1;
# `wgmma` bf16, 128 rows)? The profile of the walker2d-sized E planner (same kernel) found 9.4
# launches per model step and about a fifth of the GPU time idle between them
# (benchmarks/README.md). One process per XLA_FLAGS setting (the flags are read once per process);
# rows go to $OUT/graphs.jsonl with the flags in "environment".
# GRAPHS_LIMIT bounds each process (default 60 s).
set -uo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
P='"problem": "pendulum", "propagation": "expectation", "particles": 1, "seeds": 10, "delay": 1'
K='"kernel": "wgmma", "compute_dtype": "bfloat16", "block_rows": 128'
for flags in "" \
    "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
    "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"; do
  XLA_FLAGS="$flags" timeout ${GRAPHS_LIMIT:-60} python3 benchmarks/profile_planner.py \
    --out "$OUT/graphs.jsonl" --case "{$P, $K}" --case "{$P, $K, \"unroll\": 10}" 2>&1 \
    | grep sweep | sed "s|^|[${flags:-default}] |" | cut -c1-300
done
exit 0
