#!/usr/bin/env bash
# One GPU call: end-to-end wall times with the planner settings given as extra CLI flags, e.g.
#   bash benchmarks/gpu_e2e.sh --planner-kernel fused --planner-dtype bfloat16 --planner-unroll 50
# E2E_PARTS="pendulum walker" (the default) picks the parts, so each fits one 10-minute call;
# "env" adds `dats-jax bench env` first (the tasks stepped alone, about 1-2 min), e.g.
#   E2E_PARTS="env pendulum" bash benchmarks/gpu_e2e.sh --planner-kernel fused-split --planner-dtype bfloat16
# "graphs" times the same with XLA command buffers (CUDA graphs, conditionals and loops included)
# over the MJX step, whose 9.5 ms per walker2d step is launches and host round trips, not math.
# E2E_WALKER_SEEDS (default "1 10") and E2E_*_LIMIT (seconds) bound the walker and pendulum runs.
# (1) the paper's pendulum-mbbl experiment: DATS n = 1, 10 seeds vmapped, 50 trials x 200 steps,
#     compile included; (2) walker2d-mbbl, paper preset, 2 trials of 1000 steps, 1 and 10 seeds.
set -uo pipefail
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
parts=${E2E_PARTS:-pendulum walker}
if [[ $parts == *env* ]]; then
  timeout ${E2E_ENV_LIMIT:-180} python3 -m dats_jax.cli bench env --out "$OUT/env_stepping.json" 2>&1 \
    | grep -v -i warn | grep -v '^ *[]{}"0-9]'
fi
if [[ $parts == *graphs* ]]; then
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL" \
    timeout ${E2E_ENV_LIMIT:-180} python3 -m dats_jax.cli bench env --out "$OUT/env_stepping_graphs.json" 2>&1 \
    | grep -v -i warn | grep -v '^ *[]{}"0-9]'
fi
if [[ $parts == *pendulum* ]]; then
start=$SECONDS
timeout ${E2E_PENDULUM_LIMIT:-540} python3 -m dats_jax.cli train --algo dats --env pendulum-mbbl --delay 1 --preset paper --seeds 10 \
  --out /tmp/runs/pendulum-mbbl "$@" 2>&1 | tr '\r' '\n' | grep -v -i warn | tail -n 3
echo "pendulum-mbbl 10 seeds x 50 trials: wall $((SECONDS - start)) s (process start and compiles included)" | tee "$OUT/pendulum_wall.txt"
mkdir -p "$OUT/pendulum-mbbl"
cp /tmp/runs/pendulum-mbbl/{config.json,metrics.jsonl,summary.csv,learning_curve.png} "$OUT/pendulum-mbbl/" 2>/dev/null
fi
[[ $parts == *walker* ]] && for s in ${E2E_WALKER_SEEDS:-1 10}; do
  start=$SECONDS
  timeout ${E2E_WALKER_LIMIT:-200} python3 -m dats_jax.cli train --algo dats --env walker2d-mbbl --delay 1 --preset paper \
    --trials 2 --seeds $s --out /tmp/runs/walker-s$s "$@" 2>&1 | tr '\r' '\n' | grep -v -i warn | tail -n 1
  echo "walker2d-mbbl seeds=$s: wall $((SECONDS - start)) s in all"
  cp /tmp/runs/walker-s$s/metrics.jsonl "$OUT/walker2d-mbbl_seeds$s.jsonl" 2>/dev/null
  cp /tmp/runs/walker-s$s/summary.csv "$OUT/walker2d-mbbl_seeds$s.csv" && cat "$OUT/walker2d-mbbl_seeds$s.csv"
done
