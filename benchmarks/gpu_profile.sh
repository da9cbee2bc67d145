# On the GPU machine (carry .whl and .whl-peer): where the planner's time goes, each optimisation
# and mbrl-lib side by side. Results under $OUT.
. benchmarks/gpu_setup.sh
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .whl-peer/*.whl
nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 benchmarks/profile_planner.py --out "$OUT/profile_planner.jsonl" 2>&1 | grep -v -i warn
python3 benchmarks/peer_mbrl_lib.py --out "$OUT/peer_mbrl_lib.json" \
  --ours xla,float32,1 fused,bfloat16,1 fused,bfloat16,30 2>&1 | grep -v -i warn | grep -v '^ *"'
