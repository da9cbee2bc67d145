#!/usr/bin/env bash
# One GPU call: the planner and model-training benchmarks at the paper's sizes, JSON under $OUT.
set -euo pipefail
. benchmarks/gpu_setup.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
python3 benchmarks/planner_throughput.py --out "$OUT/planner_throughput.json" > /dev/null
python3 benchmarks/model_training.py --out "$OUT/model_training.json" > /dev/null
