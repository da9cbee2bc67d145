#!/usr/bin/env bash
# One GPU call per experiment piece: `dats-jax train` with the given options, its small outputs
# (config, metrics, summary, plot, a sweep's by_delay/; not the checkpoint) copied to $OUT/NAME. For example, the
# remaining paper-budget Fig. 3 pieces on pendulum-mbbl, one call each (about 4.5 min on an H200
# with the fastest measured planner):
#   bash experiments/gpu_train.sh pets-d0 --algo pets --env pendulum-mbbl --delay 0 --preset paper \
#     --seeds 10 --planner-kernel fused-split --planner-dtype bfloat16
# GPU_TRAIN_LIMIT (seconds, default 560) stops the run in time for the copy; a cut-off run still
# returns the trials it finished.
set -uo pipefail
name=${1:?usage: experiments/gpu_train.sh NAME [dats-jax train options]}; shift
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
start=$SECONDS
timeout "${GPU_TRAIN_LIMIT:-560}" python3 -m dats_jax.cli train --out "/tmp/runs/$name" "$@" 2>&1 \
  | tr '\r' '\n' | grep -v -i warn | tail -n 3
echo "$name: wall $((SECONDS - start)) s (process start and compiles included)" | tee "$OUT/$name.wall.txt"
cp -r "/tmp/runs/$name" "$OUT/$name" 2>/dev/null || mkdir -p "$OUT/$name"
rm -f "$OUT/$name"/*.msgpack   # checkpoint and model: too large to bring back
exit 0
