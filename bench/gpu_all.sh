#!/usr/bin/env bash
# Every GPU measurement of bench/RESULTS.md in one run, each step capped so that a slow one
# cannot starve the next. Everything lands in one archive, $OUT/gpu_all.tar.gz (rewritten
# after every step, so a run cut short still returns what finished: one file to copy back
# from the GPU machine), plus $OUT/summary.txt.
#
#   bash bench/gpu_all.sh                         # on the GPU machine, from the repository root
#   STEPS="train env" TRAIN_CAP=200 ENV_ARGS="--n-envs 4096 ..." bash bench/gpu_all.sh
#
# Steps: env (env throughput), train (training throughput), gvv (GTRL vs vanilla on lab),
# profile (XLA cost analysis + device-kernel trace of the SAC update, then PROFILE_VARIANTS),
# study (the paper-scale study stages of STUDY_ARGS, e.g. "--stages methods --budget-minutes 8"),
# planner (the DWA baseline on the fixed 20 x 50 evaluation sets of PLANNER_WORLDS),
# envdr (env throughput with domain randomisation and with 8 pedestrians), envmjx (ENV_ARGS
# with physics=mjx: mjx.step instead of the closed-form substep),
# tts (bench/time_to_success.py: wall time until a preset reaches a success rate, TTS_ARGS),
# compile (bench/compile_time.py: cold compile seconds of the chunk per physics, COMPILE_ARGS),
# compilenoat (the same, closed-form physics, with XLA's GEMM autotuning off: how much of a
# cold GPU compile is autotuning).
set -u
OUT=${OUT:-/tmp/gpu_all}
STAGE=$(mktemp -d)
STEPS=${STEPS:-env train gvv}
ENV_ARGS=${ENV_ARGS:---n-envs 1 64 1024 4096 --sizes 160x120 80x60 --raycasters analytic mjx \
--steps 20 --repeats 3 --breakdown --mjx-max-envs 1024 --max-seconds 90}
TRAIN_ARGS=${TRAIN_ARGS:---seeds 1,5,32 --layouts shared,separate --paper-steps 2000 --budget-s 150}
GVV_ARGS=${GVV_ARGS:---total-steps 5000 --budget-s 170}
COMPILE_ARGS=${COMPILE_ARGS:---presets paper --seeds 5 --set two_encoder_passes=True model.dtype=bfloat16}
PROFILE_ARGS=${PROFILE_ARGS:---preset paper --seeds 1,5 --trace}
TTS_ARGS=${TTS_ARGS:---preset fast --gtrl --max-minutes 4}
# Further profile runs, ';'-separated lists of overrides, each its own invocation (5 seeds).
PROFILE_VARIANTS=${PROFILE_VARIANTS:-two_encoder_passes=True;two_encoder_passes=True model.dtype=bfloat16}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
{ nvidia-smi -L; python3 -c "import jax; print('jax', jax.__version__, jax.devices())"; } \
  > "$STAGE/device.txt" 2>&1
cat "$STAGE/device.txt" | tee "$OUT/summary.txt"

step() {  # step NAME SECONDS CMD...: run CMD with a time cap, log to $STAGE/NAME.{log,err}
  local name=$1 cap=$2; shift 2
  local t0=$SECONDS rc
  # a run cut short (a time limit of the machine) still returns the step so far
  ( while sleep 45; do pack; done ) & local packer=$!
  timeout "$cap" "$@" > "$STAGE/$name.log" 2> "$STAGE/$name.err"; rc=$?
  kill "$packer" 2> /dev/null
  echo "[$name] exit $rc after $((SECONDS - t0)) s" | tee -a "$OUT/summary.txt"
  tail -n 25 "$STAGE/$name.log" | tee -a "$OUT/summary.txt"
  pack
}

pack() {  # checkpoints (replay included) and demonstrations are GBs at paper scale: results only
  tar --exclude=checkpoints --exclude=demos -czf "$OUT/gpu_all.tar.gz.part" -C "$STAGE" . 2> /dev/null \
    && mv "$OUT/gpu_all.tar.gz.part" "$OUT/gpu_all.tar.gz"
}

# Steps run in the order $STEPS names them.
# shellcheck disable=SC2086  # the *_ARGS are word lists
for s in $STEPS; do
  case $s in
    env) step env "${ENV_CAP:-150}" python3 -m cli bench-env $ENV_ARGS \
           --json "$STAGE/env_throughput_gpu.json" ;;
    train) step train "${TRAIN_CAP:-240}" python3 bench/train_throughput.py $TRAIN_ARGS \
             --out "$STAGE/train_throughput.json" ;;
    gvv) step gvv "${GVV_CAP:-230}" python3 bench/gtrl_vs_vanilla.py --out "$STAGE/gvv" $GVV_ARGS ;;
    profile) step profile "${PROFILE_CAP:-200}" python3 bench/profile_train.py $PROFILE_ARGS \
               --out "$STAGE/profile_train.json"
             i=0
             IFS=';' read -ra variants <<< "$PROFILE_VARIANTS"
             for v in "${variants[@]}"; do
               i=$((i + 1))
               step "profile_v$i" "${PROFILE_VARIANT_CAP:-90}" python3 bench/profile_train.py \
                 --preset paper --seeds 5 --trace --set $v --out "$STAGE/profile_train_v$i.json"
             done ;;
    study) step study "${STUDY_CAP:-500}" python3 -m cli study --scale paper \
             --out "$STAGE/study_paper" --no-progress $STUDY_ARGS ;;
    envmjx) step env_mjx "${ENV_CAP:-150}" python3 -m cli bench-env $ENV_ARGS --set physics=mjx \
              --json "$STAGE/env_throughput_gpu_mjx_physics.json" ;;
    envdr) for v in "--randomize" "--set pedestrians=8"; do    # the cost of DR and of a crowd
             step "env_$(echo "$v" | tr -dc a-z0-9)" "${ENV_CAP:-150}" python3 -m cli \
               bench-env --n-envs 1024 4096 --sizes 160x120 80x60 --raycasters analytic \
               --steps 20 --repeats 3 --max-seconds 90 $v \
               --json "$STAGE/env_throughput_gpu_$(echo "$v" | tr -dc a-z0-9).json"
           done ;;
    compile) step compile "${COMPILE_CAP:-150}" python3 bench/compile_time.py $COMPILE_ARGS \
               --out "$STAGE/compile_time_gpu.json" ;;
    compilenoat) XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" step compile_noautotune \
                   "${COMPILE_NOAT_CAP:-70}" python3 bench/compile_time.py $COMPILE_ARGS \
                   --physics closed_form --out "$STAGE/compile_time_gpu_noautotune.json" ;;
    tts) step tts "${TTS_CAP:-300}" python3 bench/time_to_success.py $TTS_ARGS \
           --out "$STAGE/time_to_success.json" ;;
    planner) for w in ${PLANNER_WORLDS:-lab office}; do
               step "planner_$w" "${PLANNER_CAP:-150}" python3 -m cli baseline --world "$w" \
                 --batch 1000 --json "$STAGE/baseline_dwa_$w.json"
             done ;;
    *) echo "unknown step $s (env, envmjx, train, gvv, profile, study, planner, envdr, tts, compile, compilenoat)" | tee -a "$OUT/summary.txt" ;;
  esac
done
true
