#!/usr/bin/env bash
# Retrains every shipped policy from the code's defaults, one chunk of wall clock per call:
#   1. the four experts, `python ppo_expert.py --speed S` (S = 0.5 1.5 2.5 3.5), side by side on
#      one GPU, into runs/ppo_<S>;
#   2. then the two selectors over them, `python ddqn_speed.py` and `python ddqn_speed.py
#      --experts single`, side by side, into runs/ddqn_four and runs/ddqn_single, and installs
#      what evaluate.py loads into assets/experts/<S>/ and assets/selectors/<four|single>/;
#   3. then the selector variants (dual_layer.policy.SELECTOR_VARIANTS: `python ddqn_speed.py
#      <flags>`) side by side into runs/ddqn_<name>, and installs each into
#      assets/selectors/<name>/.
# Every call that trains prints the table of the stages so far (GPU wall clock, env steps, env
# steps/s, compile seconds, card) and writes it to $RUNS/train_all.md.
#   usage: scripts/train_all.sh [CHUNK_S]      (seconds of training per call, 10..540, default 540)
#          SHIPPED_EXPERTS=1 scripts/train_all.sh [CHUNK_S]   (step 3 alone: see SHIPPED_EXPERTS)
# Each call trains the first unfinished stage for at most CHUNK_S seconds: each of its runs that
# has not reached its end (as `<trainer> ... --dry-run` says) resumes its checkpoint.msgpack (or
# starts), and is stopped with SIGTERM when the chunk ends (the trainers checkpoint within
# seconds); a finished run is skipped. Call it
# again until it exits 0. A call takes CHUNK_S plus up to about a minute (checks, stop, packing).
# Exit status: 0 all trained and installed; 3 the chunk ended with training left (call again);
# 1 a trainer failed (the line names its log); 2 bad input (nothing started).
# Variables (all optional):
#   CHUNK_S        the chunk, if no argument is given
#   RUNS           the run folders' parent (default runs): ppo_<S>, ddqn_<four|single>, experts/
#                  (the selectors' copies of the experts), jax_cache/ (JAX's compiled programs),
#                  train_all.csv (one line per chunk: date, stage, seconds, card, runs) and
#                  train_all.md (the stage table)
#   INSTALL        where step 3 writes (default assets)
#   EXPERT_ARGS    flags added to every expert's command line, SELECTOR_ARGS to every selector's,
#                  e.g. small sizes and --allow-cpu to try the pipeline on a CPU; pass the same
#                  ones on every call (a resume takes its settings from the command line)
#   VARIANTS       the selector variants stage 3 trains and installs, names of
#                  dual_layer.policy.SELECTOR_VARIANTS separated by spaces (default: all), e.g.
#                  VARIANTS="all look" to spend a short GPU budget on two
#   SHIPPED_EXPERTS  1: train stage 3 only, the variants over the experts installed in
#                  $INSTALL/experts/ (the shipped ones), and install only the variants (default 0)
#   PYTHON         the interpreter (default python3)
#   OUT            with it set, the light files of each run of the stage this call trained
#                  (checkpoint.msgpack, its policy.msgpack or selector.msgpack, log.csv, curve.png,
#                  choices.md/png, train.log: not the robots' envstate.msgpack) are packed into
#                  $OUT/<run>.tar, the compile cache into $OUT/jax_cache.tar (with a checksum
#                  manifest; left out over 16 MiB), train_all.csv and .md copied there: unpack
#                  the tars into RUNS on another machine to go on there, the programs compiled.
#                  A cache whose files differ from its manifest (a broken unpack) is refused.
# Relative paths are taken from the repository root, where the script runs.
set -uo pipefail
cd "$(dirname "$0")/.."
chunk=${1:-${CHUNK_S:-540}}
if ! [[ $chunk =~ ^[0-9]+$ ]] || [ "$chunk" -lt 10 ] || [ "$chunk" -gt 540 ]; then
  echo "error: CHUNK_S $chunk must be a whole number of seconds in [10, 540] (a call must stay" \
       "under 10 minutes)" >&2
  exit 2
fi
RUNS=${RUNS:-runs}; INSTALL=${INSTALL:-assets}; PYTHON=${PYTHON:-python3}
EXPERT_ARGS=${EXPERT_ARGS:-}; SELECTOR_ARGS=${SELECTOR_ARGS:-}; OUT=${OUT:-}
SPEEDS="0.5 1.5 2.5 3.5"
shipped=${SHIPPED_EXPERTS:-0}
if [ "$shipped" != 0 ] && [ "$shipped" != 1 ]; then
  echo "error: SHIPPED_EXPERTS $shipped must be 0 or 1" >&2
  exit 2
fi
if [ "$shipped" = 1 ]; then
  for s in $SPEEDS; do
    if [ ! -f "$INSTALL/experts/$s/policy.msgpack" ]; then
      echo "error: SHIPPED_EXPERTS=1 trains the variants over" \
           "$INSTALL/experts/<S>/policy.msgpack, and $INSTALL/experts/$s/policy.msgpack is" \
           "missing" >&2
      exit 2
    fi
  done
fi
export JAX_DEFAULT_MATMUL_PRECISION=highest \
       XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_triton_gemm_any=true" \
       JAX_COMPILATION_CACHE_DIR=$RUNS/jax_cache PYTHONUNBUFFERED=1
card=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
card=${card:-cpu}
if [ -f "$RUNS/jax_cache/MANIFEST" ] && \
   ! (cd "$RUNS/jax_cache" && sha256sum --quiet --check MANIFEST >/dev/null 2>&1); then
  echo "error: $RUNS/jax_cache is half-written (its files differ from its MANIFEST): delete it," \
       "or unpack jax_cache.tar into $RUNS again" >&2
  exit 2
fi

helper() {
  # `helper variants`: each selector variant's name and flags; `helper table`: the stage table.
  # Neither imports a trainer: what a run is to do comes from the trainer itself (--dry-run).
  JAX_PLATFORMS=cpu JAX_COMPILATION_CACHE_DIR= "$PYTHON" - "$RUNS" "$card" "$@" <<'PY'
import csv, json, re, sys
from pathlib import Path
sys.path.insert(0, ".")
from dual_layer.policy import SELECTOR_VARIANTS
from dual_layer.run import read_blob

runs, card, mode = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
if mode == "variants":
    for name, flags in SELECTOR_VARIANTS.items():
        print(name, " ".join(flags))
    sys.exit()
# the table: per stage its GPU wall clock over its chunks (train_all.csv; the runs of a chunk
# share the GPU), env steps of its runs (their files' meta), env steps/s over that wall clock,
# and compile seconds (per chunk the slowest run's "compiled one iteration in" line)
chunks = {}
if (runs / "train_all.csv").is_file():
    for date, stage, seconds, chunk_card, names in csv.reader(open(runs / "train_all.csv")):
        c = chunks.setdefault(stage, {"s": 0, "n": 0, "cards": {}, "runs": {}})
        c["s"], c["n"] = c["s"] + int(seconds), c["n"] + 1
        c["cards"][chunk_card] = None
        c["runs"].update(dict.fromkeys(names.split()))
rows = ["| stage | runs | chunks | GPU wall clock (s) | env steps | env steps/s | compile (s) "
        "| card |", "|---|---|---|---|---|---|---|---|"]
for stage, c in chunks.items():
    steps, compile_s = 0, {}
    for name in c["runs"]:
        light = next((runs / name / f for f in ("policy.msgpack", "selector.msgpack")
                      if (runs / name / f).is_file()), None)
        steps += json.loads(read_blob(light)["meta"])["env_steps"] if light else 0
        log = runs / name / "train.log"
        parts = log.read_text().split("\n=== ") if log.is_file() else []
        for k, part in enumerate(parts):  # one part per chunk of this run
            found = re.findall(r"compiled one iteration in ([0-9.]+) s", part)
            compile_s[k] = max(compile_s.get(k, 0.0), sum(map(float, found)))
    rows.append(f"| {stage} | {' '.join(c['runs'])} | {c['n']} | {c['s']} | {steps:,} | "
                f"{steps / max(c['s'], 1):,.0f} | {sum(compile_s.values()):.0f} | "
                f"{' + '.join(c['cards'])} |")
total = sum(c["s"] for c in chunks.values())
text = (f"Training from {runs}, stage by stage (scripts/train_all.sh); GPU wall clock summed "
        f"over the chunks, machine starts excluded: {total} s in all.\n\n" + "\n".join(rows) + "\n")
(runs / "train_all.md").write_text(text)
print("\n" + text + f"(written to {runs / 'train_all.md'})")
PY
}

from_of() {  # $1 run folder: the flags that continue it, or start it there
  if [ -f "$1/checkpoint.msgpack" ]; then echo "--resume $1/checkpoint.msgpack"
  else echo "--out-dir $1"; fi
}

declare -A cmd variant_flags
expert_runs=$(printf 'ppo_%s ' $SPEEDS); selector_runs="ddqn_four ddqn_single"
variants=$(helper variants) || exit 1
while read -r name flags; do variant_flags[$name]=$flags; done <<< "$variants"
variant_names=$(echo "$variants" | awk '{print $1}')
if [ -n "${VARIANTS:-}" ]; then
  for v in $VARIANTS; do
    if ! grep -qx -- "$v" <<< "$variant_names"; then
      echo "error: VARIANTS names '$v'; the variants are:" $variant_names >&2
      exit 2
    fi
  done
  variant_names=$(printf '%s\n' $VARIANTS | awk '!seen[$0]++')
fi
variant_runs=$(printf 'ddqn_%s ' $variant_names)
expert_dir=$RUNS/experts
commands() {  # each run's command line as it stands: resume or start
  local s v
  for s in $SPEEDS; do cmd[ppo_$s]="ppo_expert.py --speed $s $(from_of $RUNS/ppo_$s) $EXPERT_ARGS"; done
  cmd[ddqn_four]="ddqn_speed.py $(from_of $RUNS/ddqn_four) --expert-dir $expert_dir $SELECTOR_ARGS"
  cmd[ddqn_single]="ddqn_speed.py --experts single $(from_of $RUNS/ddqn_single)"
  cmd[ddqn_single]+=" --expert-dir $expert_dir $SELECTOR_ARGS"
  for v in $variant_names; do
    cmd[ddqn_$v]="ddqn_speed.py ${variant_flags[$v]} $(from_of $RUNS/ddqn_$v)"
    cmd[ddqn_$v]+=" --expert-dir $expert_dir $SELECTOR_ARGS"
  done
}

todo() {  # $@ run names: those not finished, as each trainer's --dry-run says (side by side);
  # a flag a trainer refuses: its one-line error and exit 2
  local r rc tmp; tmp=$(mktemp -d)
  commands
  declare -A pid
  for r in "$@"; do
    JAX_PLATFORMS=cpu JAX_COMPILATION_CACHE_DIR= "$PYTHON" ${cmd[$r]} --dry-run > "$tmp/$r" \
      2> "$tmp/$r.err" &
    pid[$r]=$!
  done
  for r in "$@"; do
    wait "${pid[$r]}"; rc=$?
    if [ $rc -ne 0 ]; then
      grep -m 1 . "$tmp/$r.err" >&2; rm -rf "$tmp"; return 2
    fi
  done
  for r in "$@"; do [ "$(tail -n 1 "$tmp/$r")" = done ] || echo "$r"; done
  rm -rf "$tmp"
}

pack() {  # $@ the runs of the stage this call trained
  [ -n "$OUT" ] || return 0
  mkdir -p "$OUT"
  local r files
  for r in "$@"; do
    [ -d "$RUNS/$r" ] || continue
    files=$(cd "$RUNS" && ls $r/checkpoint.msgpack $r/policy.msgpack $r/selector.msgpack \
      $r/log.csv $r/curve.png $r/choices.md $r/choices.png $r/train.log 2>/dev/null)
    tar -cf "$OUT/$r.tar" -C "$RUNS" $files
  done
  for r in train_all.csv train_all.md; do [ -f "$RUNS/$r" ] && cp "$RUNS/$r" "$OUT/"; done
  if [ -d "$RUNS/jax_cache" ]; then  # compiled programs, so that the next machine starts warm
    (cd "$RUNS/jax_cache" && find . -type f ! -name MANIFEST -print0 | sort -z \
       | xargs -0 -r sha256sum > MANIFEST)
    tar -czf "$OUT/jax_cache.tar" -C "$RUNS" jax_cache
    if [ "$(stat -c %s "$OUT/jax_cache.tar")" -gt $((16 * 2**20)) ]; then
      echo "note: the compile cache packs to over 16 MiB; left out of $OUT"
      rm -f "$OUT/jax_cache.tar"
    fi
  fi
  stat -c '%n %s' "$OUT"/* | awk '{printf "packed %s: %.1f MiB%s\n", $1, $2 / 2^20,
                                          ($2 > 16 * 2^20 ? " (over 16 MiB)" : "")}'
}

train() {  # $1 stage, then its runs: side by side for one chunk, the GPU's memory split evenly
  local stage=$1 r rc failed=0; shift
  local frac; frac=$(awk -v n=$# 'BEGIN {printf "%.2f", 0.88 / n}')
  declare -A pid
  local t0=$SECONDS
  echo "$(date -u +%FT%TZ) $stage: $* for up to $chunk s on $card (memory fraction $frac each)"
  commands
  for r in "$@"; do
    mkdir -p "$RUNS/$r"
    echo "=== $(date -u +%FT%TZ) on $card, chunk of $chunk s: python ${cmd[$r]}" >> "$RUNS/$r/train.log"
    # --foreground: one SIGTERM to the trainer only (without it timeout signals its process group
    # too, and a trainer that sees a second signal exits at once, without its last checkpoint)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout --foreground --preserve-status -s TERM -k 30 \
      "$chunk" "$PYTHON" ${cmd[$r]} >> "$RUNS/$r/train.log" 2>&1 &
    pid[$r]=$!
  done
  for r in "$@"; do
    wait "${pid[$r]}"; rc=$?
    if [ $rc -eq 143 ]; then  # the chunk's SIGTERM came before the trainer could catch it
      echo "stopped by SIGTERM before the trainer could catch it (status 143): nothing written in" \
           "this chunk" >> "$RUNS/$r/train.log"
    elif [ $rc -ne 0 ]; then
      failed=1
      what="exited with status $rc"; [ $rc -eq 137 ] && what="did not stop within 30 s of SIGTERM"
      echo "error: $r $what: see $RUNS/$r/train.log" >&2
      tail -n 3 "$RUNS/$r/train.log" | sed 's/^/    /' >&2
    fi
  done
  echo "$(date -u +%FT%TZ),$stage,$((SECONDS - t0)),$card,$*" >> "$RUNS/train_all.csv"
  local stalled=""
  for r in "$@"; do
    grep -E '^(done|stopped)' "$RUNS/$r/train.log" | tail -n 1 | sed "s/^/$r: /"
    # this chunk's part of the log (after its === line) without a progress line: no iteration ended
    awk '/^=== /{part=""} {part = part $0 "\n"} END {printf "%s", part}' "$RUNS/$r/train.log" \
      | grep -q '^it ' || stalled+=" $r"
  done
  if [ $failed -eq 0 ] && [ -n "$stalled" ]; then
    echo "warning: no iteration ended in this chunk of $chunk s for$stalled: the first compile" \
         "took longer, and a compile stopped midway is not cached; call again with a longer chunk" >&2
  fi
  if [ $failed -eq 1 ]; then pack "$@"; exit 1; fi
}

install_selectors() {  # $@ selector names
  local k
  for k in "$@"; do
    mkdir -p "$INSTALL/selectors/$k" && cp "$RUNS/ddqn_$k/selector.msgpack" "$RUNS/ddqn_$k/log.csv" \
      "$RUNS/ddqn_$k/curve.png" "$RUNS/ddqn_$k/choices.md" "$RUNS/ddqn_$k/choices.png" \
      "$INSTALL/selectors/$k/" || exit 1
  done
}

install() {
  local s
  for s in $SPEEDS; do
    mkdir -p "$INSTALL/experts/$s" && cp "$RUNS/ppo_$s/policy.msgpack" "$RUNS/ppo_$s/log.csv" \
      "$RUNS/ppo_$s/curve.png" "$INSTALL/experts/$s/" || exit 1
  done
  install_selectors four single
  echo "installed the experts into $INSTALL/experts/ and the selectors into $INSTALL/selectors/"
}

run_stage() {  # $1 stage, then its runs: returns 0 if all were done before this call; else trains
  # the unfinished ones for one chunk and packs the stage's runs, exits 3 if some are left, and
  # returns 1 if this call finished them
  local stage=$1 left; shift
  left=$(todo "$@") || exit $?
  [ -z "$left" ] && return 0
  train "$stage" $left
  helper table
  pack "$@"
  left=$(todo "$@") || exit $?
  if [ -n "$left" ]; then echo "not finished:" $left "(the next call goes on)"; exit 3; fi
  return 1
}

copy_experts() {  # $1 a prefix: copies of $1<S>/policy.msgpack for the selectors to train over
  local s
  for s in $SPEEDS; do
    mkdir -p "$expert_dir/$s" && cp "$1$s/policy.msgpack" "$expert_dir/$s/" || exit 1
  done
}

if [ "$shipped" = 1 ]; then  # stage 3 only, over the experts installed in $INSTALL/experts
  copy_experts "$INSTALL/experts/"
else
  if ! run_stage experts $expert_runs; then
    echo "the experts are done; the next call trains the selectors"; exit 3
  fi
  copy_experts "$RUNS/ppo_"
  if ! run_stage selectors $selector_runs; then
    install; echo "the selectors are done; the next call trains the variants"; exit 3
  fi
fi
run_stage variants $variant_runs || true
[ "$shipped" = 1 ] || install
install_selectors $variant_names
echo "installed the variants into $INSTALL/selectors/<name>/"
