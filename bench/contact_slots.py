"""How many of MJX's contact slots touch at once while the experts walk: the check behind the
contact cap of assets/go1.xml (`max_contact_points`).

    python bench/contact_slots.py                          # the four shipped experts (CPU: ~5 min)
    python bench/contact_slots.py --experts runs/ppo_2.5/policy.msgpack --num-envs 1024

MJX gives every sphere-heightfield pair 4 contact slots, and go1.xml keeps the deepest
`max_contact_points` of each condim group (the feet, condim 3; the knees, thighs, hips and
trunk, condim 1). A slot left out carries no force only while the slots that touch (penetration
below 0) are no more than the cap. Each expert here walks its own training ground as in
training: its tier's Table 2 row at a random level, its tier's random commands, the randomised
robot of `--randomize` (training's by default) and auto-reset after a fall. After every policy
step the touching slots of each group are counted (the contacts of the step's last substep).
The table gives per expert and group the slots a robot has without the cap and with it, the
most that touched at once, and the share of robot-steps with any touching; where the most
reaches the cap, the cap may have dropped a slot that carried force: raise it in go1.xml.
Adding collision spheres (docs/extending.md) is the usual reason to run this.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import go1_env  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from dual_layer.policy import load_policy, policy_action  # noqa: E402
from dual_layer.routes import own_terrain_start, report_env_config  # noqa: E402
from dual_layer.run import parse_flags  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Args:
    """Count the touching contact slots per condim group while experts walk their own ground."""

    experts: tuple[str, ...] = tuple(f"assets/experts/{s}/policy.msgpack"
                                     for s in terrain_lib.TIERS)
    """The experts' policy.msgpack files (a relative path not found from here is taken from the
    repository root)."""
    num_envs: int = 128
    """Robots per expert."""
    steps: int = 500
    """Policy steps (0.02 s each) per robot."""
    randomize: Literal["uniform", "off", "edges"] = "uniform"
    """The robots' dynamics (EnvConfig.randomize): 'uniform' is training's."""
    seed: int = 0
    """Seed of the map and of the robots' starts."""

    RANGES: ClassVar[dict] = dict(num_envs=(1, 1_048_576), steps=(1, 100_000), seed=(0, 2**31 - 1))


def slot_groups(env: go1_env.Go1Env, params: go1_env.EnvParams) -> dict[int, tuple[int, int]]:
    """condim -> (slots per robot without the cap: 4 per colliding sphere, with it)."""
    m = env.mj_model
    colliding = [g for g in range(m.ngeom) if m.geom_conaffinity[g]]
    dims = np.asarray(params.data0._impl.contact.dim)
    return {int(d): (4 * sum(int(m.geom_condim[g]) == d for g in colliding),
                     int((dims == d).sum())) for d in sorted(set(dims.tolist()))}


def count_expert(path: str, args: Args) -> dict:
    policy = load_policy(path)
    cfg = report_env_config(policy.env_config, policy.tier, "train", args.seed, args.randomize)
    cfg = dataclasses.replace(cfg, auto_reset=True)
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    params = env.make_params(terrain)
    groups = slot_groups(env, params)

    def start(k):
        k_start, k_reset = jax.random.split(k)
        tile, yaw, vx = own_terrain_start(env, params, k_start)
        return env.reset_to(params, k_reset, tile, yaw, vx)

    @jax.jit
    def run(key, actor_params, normalizer):
        def body(state, _):
            action = policy_action(policy.actor_hidden, actor_params, normalizer, state.obs)
            state = jax.vmap(env.step, (None, 0, 0))(params, state, action)
            contact = state.data._impl.contact  # [robots, slots]
            touching = contact.dist < 0.0
            return state, {d: jnp.sum(touching & (contact.dim == d), axis=-1) for d in groups}

        state = jax.vmap(start)(jax.random.split(key, args.num_envs))
        return jax.lax.scan(body, state, None, length=args.steps)[1]

    t = time.perf_counter()
    counts = jax.device_get(run(jax.random.PRNGKey(args.seed), policy.params, policy.normalizer))
    return {"tier": policy.tier, "groups": groups, "wall_s": time.perf_counter() - t,
            "max": {d: int(c.max()) for d, c in counts.items()},
            "share": {d: float((c > 0).mean()) for d, c in counts.items()}}


def main(args: Args) -> None:
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}); {args.num_envs} robots x {args.steps} "
          f"steps per expert, own training ground, randomize {args.randomize}", flush=True)
    rows = []
    for path in args.experts:
        r = count_expert(path, args)
        rows.append(r)
        print(f"  expert {r['tier']} m/s: {r['wall_s']:.0f} s", flush=True)
    print("\n| expert | condim group | slots without cap | slots kept | most touching at once | "
          "robot-steps with a touch | the cap holds |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        for d, (full, kept) in r["groups"].items():
            name = "feet (3)" if d == 3 else f"other spheres ({d})"
            holds = "yes" if r["max"][d] < kept or kept == full else "**no**"
            print(f"| {r['tier']} | {name} | {full} | {kept} | {r['max'][d]} | "
                  f"{100 * r['share'][d]:.1f}% | {holds} |")


def found(path: str) -> str:
    """`path`, or, if it is relative and not found from here, its place in the repository."""
    return path if os.path.isfile(path) or os.path.isabs(path) else str(REPO / path)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then the range checks and the files; a bad flag prints one line
    `error: ...` to stderr and exits 2, before any work."""
    def check(args: Args) -> None:
        if not args.experts:
            raise go1_env.EnvError("--experts needs at least one policy.msgpack")
        missing = [p for p in args.experts if not os.path.isfile(found(p))]
        if missing:
            raise go1_env.EnvError(f"--experts: no such file: {', '.join(missing)}")

    args = parse_flags(Args, argv, check)
    return dataclasses.replace(args, experts=tuple(found(p) for p in args.experts))


if __name__ == "__main__":
    main(parse_args())
