#!/usr/bin/env bash
# Rewrites results/ from the installed policies (assets/experts/, assets/selectors/), one
# evaluate.py command per part, so that every file in results/ comes from one commit:
#   table4    python evaluate.py --track-speed                              -> results/
#   noise0    python evaluate.py --noise-level 0 --out results/noise0 --no-figure4
#   full      python evaluate.py --difficulty 1 1 --out results/full_difficulty --no-figure4
#   mujoco    python evaluate.py --engine mujoco --track-speed              -> results/mujoco/
#   ablation  python scripts/ablation.py                                    -> results/ablation/
#   crossing  python evaluate.py --crossing                                 -> results/crossing.md
#   crossing_mujoco  python evaluate.py --crossing --engine mujoco          -> results/mujoco/
# Every part but the crossings (experts only) adds `--variants NAME ...` for the variants in
# assets/selectors/<name>/ (the names of dual_layer.policy.SELECTOR_VARIANTS that
# scripts/train_all.sh trains), so that each variant has its row in every table; at the end
# scripts/results_page.py rewrites results/README.md from every results file's meta. results/gpu/
# holds GPU runs and results/hard_ground/ the hard-ground recipe's, which this script does not
# write (their commands: their meta).
#   usage: scripts/make_results.sh [--list] [PART ...]     (no PART: all seven, in this order)
# --list prints the commands and runs nothing. The parts run one after another; each writes its
# own files when it ends, so a part that fails leaves the others' files as they are: the script
# stops there (exit 1, naming the part) and `scripts/make_results.sh PART ...` runs the rest.
# Each table's json records its command, commit, date, machine and wall time. On a 2-core CPU
# the seven parts take about two hours, most of it the experts' reports and the crossings.
# Exit status: 0 done; 1 a part failed; 2 bad input (nothing run).
# Variables: PYTHON, the interpreter (default python3).
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
ALL="table4 noise0 full mujoco ablation crossing crossing_mujoco"

list=0; parts=()
for a in "$@"; do
  if [ "$a" = --list ]; then list=1
  elif [[ $a != *" "* && " $ALL " == *" $a "* ]]; then parts+=("$a")
  else echo "error: unknown part '$a'; the parts are: $ALL (and --list)" >&2; exit 2; fi
done
[ ${#parts[@]} -eq 0 ] && read -ra parts <<< "$ALL"

variants=$(JAX_PLATFORMS=cpu "$PYTHON" -c '
import sys; sys.path.insert(0, ".")
from dual_layer.routes import installed_variants
print(" ".join(installed_variants()))') || exit 1
with_variants=${variants:+ --variants $variants}

command_of() {
  case $1 in
    table4) echo "evaluate.py --track-speed$with_variants" ;;
    noise0) echo "evaluate.py --noise-level 0 --out results/noise0 --no-figure4$with_variants" ;;
    full) echo "evaluate.py --difficulty 1 1 --out results/full_difficulty --no-figure4$with_variants" ;;
    mujoco) echo "evaluate.py --engine mujoco --track-speed$with_variants" ;;
    ablation) echo "scripts/ablation.py$with_variants" ;;
    crossing) echo "evaluate.py --crossing" ;;
    crossing_mujoco) echo "evaluate.py --crossing --engine mujoco" ;;
  esac
}

if [ $list -eq 1 ]; then
  for p in "${parts[@]}"; do echo "$p: python $(command_of "$p")"; done
  exit 0
fi

summary=()
for p in "${parts[@]}"; do
  t0=$SECONDS
  echo "=== $(date -u +%FT%TZ) $p: python $(command_of "$p")"
  # shellcheck disable=SC2046  # the command's words are split on purpose
  "$PYTHON" $(command_of "$p")
  rc=$?
  summary+=("$(printf '%-9s %6d s  exit %d  python %s' "$p" $((SECONDS - t0)) $rc "$(command_of "$p")")")
  if [ $rc -ne 0 ]; then
    echo "error: part $p failed (exit $rc); the files of the parts before it are written" >&2
    printf '%s\n' "${summary[@]}"
    exit 1
  fi
done
"$PYTHON" scripts/results_page.py || exit 1
echo "=== done at commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
printf '%s\n' "${summary[@]}"
