#!/usr/bin/env bash
# Every GPU measurement of bench/RESULTS.md in one device call (< 520 s), each step capped so
# that a slow one cannot starve the next; results land under $OUT (default /tmp/gpu_all).
#
#   bash bench/gpu_all.sh               # on the GPU machine, from the repository root
#   GVV_STEPS=20000 bash bench/gpu_all.sh
#
# env throughput (issue 2) -> training throughput (issue 4) -> GTRL vs vanilla on lab (issue 6).
set -u
OUT=${OUT:-/tmp/gpu_all}
GVV_STEPS=${GVV_STEPS:-5000}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
{ nvidia-smi -L; python3 -c "import jax; print('jax', jax.__version__, jax.devices())"; } \
  > "$OUT/device.txt" 2>&1
cat "$OUT/device.txt"

step() {  # step NAME SECONDS CMD...: run CMD with a time cap, log to $OUT/NAME.{log,err}
  local name=$1 cap=$2; shift 2
  local t0=$SECONDS
  timeout "$cap" "$@" > "$OUT/$name.log" 2> "$OUT/$name.err"
  echo "[$name] exit $? after $((SECONDS - t0)) s"; tail -n 25 "$OUT/$name.log"
}

step env_throughput 120 python3 bench/env_throughput.py --n-envs 1 64 1024 4096 \
  --sizes 160x120 80x60 --raycasters analytic mjx --steps 20 --breakdown --mjx-max-envs 1024 \
  --max-seconds 90 --json "$OUT/env_throughput_gpu.json"
step train_throughput 150 python3 bench/train_throughput.py --seeds 1,5,32 \
  --layouts shared,separate --paper-steps 10000 --budget-s 100 --out "$OUT/train_throughput.json"
step gtrl_vs_vanilla 230 python3 bench/gtrl_vs_vanilla.py --out /tmp/gvv \
  --total-steps "$GVV_STEPS" --budget-s 170
cp /tmp/gvv/results.json "$OUT/gtrl_vs_vanilla.json" 2>/dev/null
cp /tmp/gvv/learning_curves.png "$OUT/gtrl_vs_vanilla.png" 2>/dev/null
cp /tmp/gvv/pretrain/loss.csv "$OUT/pretrain_loss.csv" 2>/dev/null
true
