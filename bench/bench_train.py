"""Training throughput of one PPO expert: one table, for the GPU machine.

    JAX_DEFAULT_MATMUL_PRECISION=highest python bench/bench_train.py          # about 8 minutes
    python bench/bench_train.py --num-envs 16 --iterations 3 --speeds 0.5 --allow-cpu  # CPU check

For each batch size and network precision it runs `python ppo_expert.py --speed S` for a few
iterations in a fresh folder (a subprocess, as a user runs it) and reports
  - compile (s): the "compiled one iteration" line of a cold start (an empty compilation cache),
    and with --warm that of a resume that finds its program in the cache;
  - env steps/s: the median charts/SPS of log.csv after the first two iterations, the whole PPO
    iteration (rollout, GAE, update) per env step.
Set JAX_DEFAULT_MATMUL_PRECISION=highest, as for training; bench/bench_env.py gives the physics
floor of the same batch to compare with.
"""

from __future__ import annotations

import csv
import os
import re
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal, Optional, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dual_layer import run as run_lib  # noqa: E402


@dataclass(frozen=True)
class Args:
    """Measure one expert's training throughput per batch size and network precision."""

    num_envs: tuple[int, ...] = (8192, 32768)
    """Batch sizes (robots)."""
    precisions: tuple[Literal["float32", "tensorfloat32"], ...] = ("float32", "tensorfloat32")
    """ppo_expert.py's --matmul-precision values to measure."""
    speeds: tuple[float, ...] = (2.5,)
    """Tiers (their ground and recipe); the time per step hardly depends on the tier."""
    iterations: int = 12
    """PPO iterations per measurement (the first two are left out of the median)."""
    warm: bool = True
    """Also resume each run once with the compile cache filled, and report that compile."""
    allow_cpu: bool = False
    """Run even without a GPU (small sizes only)."""

    RANGES: ClassVar[dict] = dict(num_envs=(1, 1_048_576), speeds=(0.5, 3.5),
                                  iterations=(3, 10_000))


def train(flags: Sequence[str], cache: Path) -> str:
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "PYTHONUNBUFFERED": "1"}
    out = subprocess.run([sys.executable, str(ROOT / "ppo_expert.py"), *flags], cwd=ROOT,
                         env=env, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"error: ppo_expert.py {' '.join(flags)} failed:\n{out.stdout[-2000:]}"
                 f"{out.stderr[-2000:]}")
    return out.stdout


def compile_s(stdout: str) -> float:
    found = re.findall(r"compiled one iteration in ([0-9.]+) s", stdout)
    return float(found[-1]) if found else float("nan")


def measure(args: Args, speed: float, n: int, precision: str, folder: Path) -> dict:
    cache, run = folder / "jax_cache", folder / "run"
    flags = ["--speed", str(speed), "--num-envs", str(n), "--matmul-precision", precision,
             *(["--allow-cpu"] if args.allow_cpu else [])]
    steps = lambda iterations: ["--total-timesteps", str(n * 24 * iterations)]  # noqa: E731
    cold = train([*flags, *steps(args.iterations), "--out-dir", str(run)], cache)
    rows = list(csv.DictReader(open(run / "log.csv")))
    sps = statistics.median(float(r["charts/SPS"]) for r in rows[2:])
    row = {"speed": speed, "num_envs": n, "precision": precision, "compile_s": compile_s(cold),
           "env_steps_per_s": round(sps)}
    if args.warm:  # one iteration more, from the checkpoint, its program in the cache
        warm = train([*flags, *steps(args.iterations + 1), "--resume",
                      str(run / "checkpoint.msgpack")], cache)
        row["warm_compile_s"] = compile_s(warm)
    return row


def main(args: Args) -> None:
    machine = run_lib.machine()
    print("| card | tier | envs | precision | compile (s) | warm compile (s) | env steps/s |\n"
          "|---|---|---|---|---|---|---|", flush=True)
    for speed in args.speeds:
        for n in args.num_envs:
            for precision in args.precisions:
                with tempfile.TemporaryDirectory() as tmp:
                    r = measure(args, speed, n, precision, Path(tmp))
                print(f"| {machine} | {speed} | {n:,} | {precision} | {r['compile_s']:.1f} | "
                      f"{r.get('warm_compile_s', float('nan')):.1f} | "
                      f"{r['env_steps_per_s']:,} |", flush=True)
    print(f"\n{args.iterations} iterations of 24 steps per robot each; env steps/s: the median "
          "over the iterations after the second; compile: the first iteration's.")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    return run_lib.parse_flags(Args, argv)


if __name__ == "__main__":
    main(parse_args())
