#!/usr/bin/env bash
# The command that trained the shipped experts on one GPU: the four tiers side by side, each
# resumed from its latest checkpoint for SECONDS of wall clock, then stopped with SIGTERM
# (ppo_expert.py finishes its chunk, checkpoints and exits). Run it again to train further.
#   usage: scripts/gpu_experts.sh SECONDS [NUM_ENVS]
# Each run lives in runs/ppo_<speed> (started from assets/experts/<speed> if absent); with $OUT set,
# each tier's checkpoint, log, curve and console log are packed into $OUT/expert_<speed>.tar.
# EXPERT_ARGS (optional) is appended to the four command lines, e.g. EXPERT_ARGS="--env.max-init-level 4"
# for a resume from checkpoints written before they saved the robots' terrain levels.
# ARGS_<tier> (optional, the tier's dot as an underscore: ARGS_3_5) is appended to that tier's command
# line only, e.g. ARGS_3_5="--env.terrain-tier 2.5".
# TIERS (optional, default "0.5 1.5 2.5 3.5") picks the tiers to train; the GPU's memory is split
# evenly between them.
# MEM_FRACTION (optional) overrides each tier's share of the GPU's memory (default 0.88 / tiers), e.g.
# 0.45 to train beside scripts/gpu_selectors.sh.
# FRESH=1 (optional) starts a tier whose runs/ppo_<speed> holds no checkpoint from scratch instead of
# from assets/experts/<speed>; a later call resumes it from runs/ppo_<speed> as usual.
set -uo pipefail
secs=${1:?usage: scripts/gpu_experts.sh SECONDS [NUM_ENVS]}; envs=${2:-4096}; extra=${EXPERT_ARGS:-}
tiers=${TIERS:-0.5 1.5 2.5 3.5}; n=$(echo $tiers | wc -w)
export JAX_DEFAULT_MATMUL_PRECISION=highest XLA_FLAGS=--xla_gpu_triton_gemm_any=true \
       XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-$(python3 -c "print(round(0.88 / $n, 2))")} \
       JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax_cache PYTHONUNBUFFERED=1
for s in $tiers; do
  d=runs/ppo_$s; resume="--resume $d/checkpoint.msgpack"; what=resume; v=ARGS_${s/./_}; mine="$extra ${!v:-}"
  if [ ! -f $d/checkpoint.msgpack ]; then
    mkdir -p $d
    if [ -n "${FRESH:-}" ]; then resume=""; what="train from scratch"
    else cp assets/experts/$s/{checkpoint.msgpack,log.csv,train.log} $d/; fi
  fi
  echo "=== $(date -u +%FT%TZ) $what for ${secs} s on $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1), $envs robots: python3 ppo_expert.py --speed $s --num-envs $envs --total-timesteps 1000000000 $resume --out-dir $d $mine" >> $d/train.log
  timeout -s TERM -k 90 $secs python3 ppo_expert.py --speed $s --num-envs $envs --total-timesteps 1000000000 \
      $resume --out-dir $d $mine >> $d/train.log 2>&1 &
done
wait
printf '\n%-5s %6s %13s %9s %6s %11s %7s\n' tier iter env_steps SPS falls vx/cmd cmd_max
for s in $tiers; do
  d=runs/ppo_$s
  python3 - $d/log.csv <<'PY'
import csv, sys
r = list(csv.DictReader(open(sys.argv[1])))[-1]
f = lambda k: float(r[k])
print(f"{sys.argv[1].split('_')[1].split('/')[0]:5s} {r['iteration']:>6s} {int(r['env_steps']):>13,d} {f('charts/SPS'):9.0f} "
      f"{f('episode/fall_rate'):6.3f} {f('speed/forward'):5.2f}/{f('speed/command'):5.2f} {f('curriculum/command_max'):7.1f}")
PY
  tail -2 $d/train.log | head -1
  [ -n "${OUT:-}" ] && tar -cf $OUT/expert_$s.tar -C $d checkpoint.msgpack log.csv curve.png train.log
done
