#!/usr/bin/env bash
# Rewrites results/ from the installed policies (assets/experts/, assets/selectors/), one
# evaluate.py command per part, so that every file in results/ comes from one commit:
#   table4    python evaluate.py --track-speed                              -> results/
#   mujoco    python evaluate.py --engine mujoco --track-speed              -> results/mujoco/
#   variants  python evaluate.py --out results/variants --no-figure4 --variants NAME ...
#   variants_mujoco  the same with --engine mujoco                          -> results/variants/mujoco/
#   noise0    python evaluate.py --noise-level 0 --out results/noise0 --no-figure4
#   full      python evaluate.py --difficulty 1 1 --out results/full_difficulty --no-figure4
#   seeds     python evaluate.py --seeds 2000 ... 2009 --out results/map_seeds --no-figure4
#             (ten maps that no training run or choice of setting has used)
#   ablation  python scripts/ablation.py                                    -> results/ablation/
#   crossing  python evaluate.py --crossing                                 -> results/crossing.md
#   crossing_mujoco  python evaluate.py --crossing --engine mujoco          -> results/mujoco/
#   rules     python scripts/rule_commands.py --out results/rules           -> results/rules/
# table4 and mujoco are the README's commands, methods 1-6, so that a user's run of either
# writes the same rows (a robot's float rounding depends on the batch it runs in, and so, through
# the falls it decides, on which methods share that batch). Every part after them adds
# `--variants NAME ...` for the variants installed in assets/selectors/<name>/ (the names of
# dual_layer.policy.SELECTOR_VARIANTS that scripts/train_all.sh trains), so that each variant
# has its row (methods 7, 8, ...); the variants parts are skipped where none is installed, and
# the crossings run the experts alone. At the end scripts/results_page.py rewrites
# results/README.md from every results file's meta. results/gpu/ holds GPU runs and
# results/hard_ground/ the hard-ground recipe's, which this script does not write (their
# commands: their meta).
#   usage: scripts/make_results.sh [--list] [PART ...]     (no PART: all eleven, in this order)
# --list prints the commands and runs nothing. The parts run one after another; each writes its
# own files when it ends, so a part that fails leaves the others' files as they are: the script
# stops there (exit 1, naming the part) and `scripts/make_results.sh PART ...` runs the rest.
# Each table's json records its command, commit, date, machine and wall time. On a 2-core CPU
# the eleven parts take about two and three quarter hours, most of it the experts' reports and
# the crossings.
# Exit status: 0 done; 1 a part failed; 2 bad input (nothing run).
# Variables: PYTHON, the interpreter (default python3).
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
ALL="table4 mujoco variants variants_mujoco noise0 full seeds ablation crossing crossing_mujoco rules"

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

command_of() {  # the part's command, or nothing for a variants part without variants
  case $1 in
    table4) echo "evaluate.py --track-speed" ;;
    mujoco) echo "evaluate.py --engine mujoco --track-speed" ;;
    variants) [ -n "$variants" ] && echo "evaluate.py --out results/variants --no-figure4$with_variants" ;;
    variants_mujoco) [ -n "$variants" ] && echo "evaluate.py --engine mujoco --out results/variants/mujoco --no-figure4$with_variants" ;;
    noise0) echo "evaluate.py --noise-level 0 --out results/noise0 --no-figure4$with_variants" ;;
    full) echo "evaluate.py --difficulty 1 1 --out results/full_difficulty --no-figure4$with_variants" ;;
    seeds) echo "evaluate.py --seeds $(seq -s ' ' 2000 2009) --out results/map_seeds --no-figure4$with_variants" ;;
    ablation) echo "scripts/ablation.py$with_variants" ;;
    crossing) echo "evaluate.py --crossing" ;;
    crossing_mujoco) echo "evaluate.py --crossing --engine mujoco" ;;
    rules) echo "scripts/rule_commands.py --out results/rules" ;;
  esac
  return 0
}

if [ $list -eq 1 ]; then
  for p in "${parts[@]}"; do
    c=$(command_of "$p"); if [ -n "$c" ]; then echo "$p: python $c"; else echo "$p: skipped (no variant installed)"; fi
  done
  exit 0
fi

summary=()
for p in "${parts[@]}"; do
  t0=$SECONDS
  if [ -z "$(command_of "$p")" ]; then echo "=== $p: skipped (no variant installed)"; continue; fi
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
