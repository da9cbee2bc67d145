#!/usr/bin/env bash
# One GPU call per experiment piece: `dats-jax train` with the given options, its small outputs
# (config, metrics, summary, plot, a sweep's by_delay/, wall.txt; not the checkpoint) packed
# into $OUT/NAME.tgz. For example, the
# remaining paper-budget Fig. 3 pieces on pendulum-mbbl, one call each (about 4.5 min on an H200
# with the fastest measured planner):
#   bash experiments/gpu_train.sh pets-d0 --algo pets --env pendulum-mbbl --delay 0 --preset paper \
#     --seeds 10 --planner-kernel fused-split --planner-dtype bfloat16
# GPU_TRAIN_LIMIT (seconds, default 560) stops the run in time for the copy; a cut-off run still
# returns the trials it finished. GPU_TRAIN_CMD=transfer runs `dats-jax transfer` instead (Table 1;
# its --out is the same /tmp/runs/NAME):
#   GPU_TRAIN_CMD=transfer bash experiments/gpu_train.sh table1 --env pendulum-mbbl --preset paper \
#     --trials 9 --seeds 10 --train-delays 1 2 4 8 --test-delays 1 2 4 8 16 --baselines rtac
set -uo pipefail
name=${1:?usage: experiments/gpu_train.sh NAME [dats-jax train (or GPU_TRAIN_CMD) options]}; shift
. benchmarks/gpu_setup.sh
export DATS_COMMIT=${DATS_COMMIT:-unknown}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/gpu.txt"
start=$SECONDS
timeout "${GPU_TRAIN_LIMIT:-560}" python3 -m dats_jax.cli "${GPU_TRAIN_CMD:-train}" --out "/tmp/runs/$name" "$@" 2>&1 \
  | tr '\r' '\n' | grep -v -i warn | tail -n 3
mkdir -p "/tmp/runs/$name"
echo "$name: wall $((SECONDS - start)) s (process start and compiles included)" \
  | tee "/tmp/runs/$name/wall.txt"
# One archive per piece: a call brings back only a few files, and a sweep writes many.
# Unpack here with `tar xzf NAME.tgz` (checkpoint and model are left out: too large).
tar czf "$OUT/$name.tgz" -C /tmp/runs --exclude='*.msgpack' "$name"
exit 0
