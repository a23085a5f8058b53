#!/usr/bin/env bash
# The command that trained the shipped selectors on one GPU: both side by side over the experts in
# runs/ppo_<speed> (left there by scripts/gpu_experts.sh), each stopped with SIGTERM after SECONDS
# at the latest (ddqn_speed.py checkpoints and exits on it).
#   usage: scripts/gpu_selectors.sh ITERATIONS [NUM_ENVS] [UPDATES_PER_ITERATION] [SECONDS]
# With $OUT set, each selector's files are packed into $OUT/selector_<four|single>.tar.
# SELECTOR_ARGS (optional) is appended to both ddqn_speed.py command lines, e.g.
# SELECTOR_ARGS="--env.terrain.eval-difficulty 1 1" for the full-difficulty maps of the shipped selectors.
# SELECTORS (optional, default "four single") picks the selectors to train, e.g. SELECTORS=four when
# only the experts other than the 2.5 m/s one changed.
# The experts are copied into runs/experts from runs/ppo_<speed>, else from assets/experts/<speed>.
# EXPERT_DIR (optional) names another folder, in which the tiers already there are kept and only the
# missing ones are copied (e.g. an older 3.5 m/s expert beside the new 0.5 m/s one). TAG (optional) is appended to the
# selectors' folders and tar names, so that two calls over different experts can run side by side.
set -uo pipefail
iters=${1:?usage: scripts/gpu_selectors.sh ITERATIONS [NUM_ENVS] [UPDATES] [SECONDS]}
# SECONDS covers the greedy choice report after training too: 40 iterations on a cold H100 took
# about 305 s and the report about 60 s more (twelfth session), hence the default.
envs=${2:-4096}; updates=${3:-250}; secs=${4:-430}; extra=${SELECTOR_ARGS:-}
export JAX_DEFAULT_MATMUL_PRECISION=highest XLA_FLAGS=--xla_gpu_triton_gemm_any=true \
       XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax_cache PYTHONUNBUFFERED=1
experts=${EXPERT_DIR:-runs/experts}; keep=${EXPERT_DIR:+1}; tag=${TAG:-}
for s in 0.5 1.5 2.5 3.5; do
  [ -n "$keep" ] && [ -f $experts/$s/checkpoint.msgpack ] && continue
  src=runs/ppo_$s/checkpoint.msgpack; [ -f $src ] || src=assets/experts/$s/checkpoint.msgpack
  mkdir -p $experts/$s && cp $src $experts/$s/
done
sha256sum $experts/*/checkpoint.msgpack | cut -c1-12 | paste -sd' ' | sed "s|^|experts ($experts, 0.5 1.5 2.5 3.5): |"
for m in ${SELECTORS:-four single}; do
  timeout -s TERM -k 60 $secs python3 ddqn_speed.py --experts $m --expert-speed 2.5 --expert-dir $experts \
      --num-envs $envs --iterations $iters --updates-per-iteration $updates --out-dir runs/sel_$m$tag $extra > runs/sel_$m$tag.log 2>&1 &
done
wait
for m in ${SELECTORS:-four single}; do
  cp runs/sel_$m$tag.log runs/sel_$m$tag/train.log
  [ -n "${OUT:-}" ] && tar -cf $OUT/selector_$m$tag.tar -C runs/sel_$m$tag checkpoint.msgpack log.csv curve.png choices.md choices.png train.log
  tail -3 runs/sel_$m$tag.log
done
