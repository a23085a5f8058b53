"""Throughput of the Go1 env on the paper's 7x7 terrain: one table, for the GPU machine.

    JAX_DEFAULT_MATMUL_PRECISION=highest python bench/bench_env.py                 # about a minute
    JAX_DEFAULT_MATMUL_PRECISION=highest python bench/bench_env.py --contacts legs feet
    python bench/bench_env.py --num-envs 16 --steps 5 --repeats 1                  # a CPU check

For each collision set and batch size it measures
  - env steps/s: `Go1Env.step` (5 PD substeps, observation with the height scan, rewards,
    termination, pushes, auto-reset) with random actions, vmapped and scanned for --steps policy
    steps, the robots' dynamics randomised per episode as in training (--randomize);
  - the physics floor: the physics part of that step alone, on the same model, terrain, robots
    and actions: `Go1Env.physics` (the targets, the episode's model, per substep
    `substep_torque` and `mjx.step`; no observation, reward, push or reset), in policy steps/s;
  - compile time of the env program, and its device memory from XLA's memory analysis
    (arguments + outputs + temporaries).
Timings are the median of --repeats calls after one warm-up call, each ended by block_until_ready.
The table names each collision set's contact slots (the rows of MJX's contact array per robot).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from dataclasses import dataclass
from typing import ClassVar, Literal, Optional, Sequence

import jax

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import go1_env  # noqa: E402
from go1_env import EnvConfig, NUM_ACTIONS  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from terrain import TerrainConfig  # noqa: E402


@dataclass(frozen=True)
class Args:
    """Measure the env's throughput per collision set and batch size."""

    contacts: tuple[str, ...] = ("legs",)
    """Collision sets to measure (go1_env.CONTACT_GEOMS); `--contacts legs feet` adds the feet-only
    set for comparison (about as long again)."""
    num_envs: tuple[int, ...] = (8192,)
    """Batch sizes (robots), each measured for every collision set."""
    randomize: Literal["uniform", "off", "edges"] = "uniform"
    """The robots' domain randomisation (EnvConfig.randomize): 'uniform' is training's, 'off' the
    nominal robot of evaluation."""
    physics_floor: bool = True
    """Also measure the physics floor (one more compile per row); --no-physics-floor skips it."""
    steps: int = 50
    """Policy steps (0.02 s each) per timed call."""
    repeats: int = 2
    """Timed calls per measurement (after one warm-up)."""

    RANGES: ClassVar[dict] = dict(num_envs=(1, 1_048_576), steps=(1, 100_000), repeats=(1, 1000))


def time_call(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_one(args: Args, contacts: str, n: int) -> dict:
    cfg = EnvConfig(tier=2.5, contacts=contacts, randomize=args.randomize,
                    terrain=TerrainConfig(layout="eval", seed=0))
    env, params = go1_env.make_env(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    state = jax.jit(jax.vmap(env.reset, (None, 0)))(params, keys)
    step = jax.vmap(env.step, (None, 0, 0))

    def physics(params, state, action):
        """`Go1Env.step` up to `finish_step` (`Go1Env.physics`)."""
        action, data = env.physics(params, state, action)
        return state.replace(data=data, last_action=action)

    def run(step_fn):
        def program(params, state, key):
            def body(state, k):
                return step_fn(params, state, jax.random.normal(k, (n, NUM_ACTIONS))), None
            return jax.lax.scan(body, state, jax.random.split(key, args.steps))[0]
        return program

    key = jax.random.PRNGKey(1)
    t = time.perf_counter()
    env_c = jax.jit(run(step)).lower(params, state, key).compile()
    compile_s = time.perf_counter() - t
    mem = env_c.memory_analysis()
    mem_gib = None
    if mem is not None:
        total = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
        mem_gib = total / 2**30
    env_s = time_call(env_c, params, state, key, repeats=args.repeats)
    phys_s = None
    if args.physics_floor:
        phys_c = jax.jit(run(jax.vmap(physics, (None, 0, 0)))).lower(params, state, key).compile()
        phys_s = time_call(phys_c, params, state, key, repeats=args.repeats)
    slots = int(params.data0._impl.contact.dist.shape[0])  # MJX-JAX's contacts, as Go1Env reads them
    return dict(contacts=contacts, envs=n, slots=slots, env_sps=n * args.steps / env_s,
                phys_sps=n * args.steps / phys_s if phys_s else None, compile_s=compile_s,
                mem_gib=mem_gib)


def main(args: Args) -> None:
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, "
          f"matmul precision {jax.config.jax_default_matmul_precision}, "
          f"randomize {args.randomize}", flush=True)
    rows = []
    for contacts in args.contacts:
        for n in args.num_envs:
            r = bench_one(args, contacts, n)
            rows.append(r)
            print(f"  {contacts:10s} {n:7d} envs: env {r['env_sps']:>10,.0f} steps/s, physics "
                  f"{r['phys_sps'] or 0:>10,.0f}, compile {r['compile_s']:.1f} s", flush=True)
    print("\n| card | collision set (slots) | envs | env steps/s | physics floor | env / floor | "
          "compile (s) | memory (GiB) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        mem = f"{r['mem_gib']:.2f}" if r["mem_gib"] is not None else "n/a"
        phys = f"{r['phys_sps']:,.0f}" if r["phys_sps"] else "-"
        ratio = f"{r['env_sps'] / r['phys_sps']:.2f}" if r["phys_sps"] else "-"
        print(f"| {dev.device_kind} | {r['contacts']} ({r['slots']}) | {r['envs']:,} | "
              f"{r['env_sps']:,.0f} | {phys} | {ratio} | {r['compile_s']:.1f} | {mem} |")
    print(f"\n{args.steps} policy steps per call (5 physics substeps each), median of "
          f"{args.repeats} calls after a warm-up, random actions, eval layout seed 0, "
          f"randomize {args.randomize}.")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work."""
    args = terrain_lib.parse_cli(Args, argv)
    try:
        go1_env.check_ranges(args)
        if not args.contacts or set(args.contacts) - set(go1_env.CONTACT_GEOMS):
            raise go1_env.EnvError(f"--contacts {' '.join(args.contacts)}: give one or more of "
                                   f"{', '.join(go1_env.CONTACT_GEOMS)}")
        if not args.num_envs:
            raise go1_env.EnvError("--num-envs needs at least one batch size")
    except go1_env.EnvError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


if __name__ == "__main__":
    main(parse_args())
