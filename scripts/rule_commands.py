"""Diagnostic: how far would the four experts walk if the speed command came from a rule that
knows the terrain type, instead of from the DDQN selector?

Each rule maps a terrain type to a tier; the column HARD ("stepping, 0.5 m/s row") is a
stepping-stone tile whose parameters came from the 0.5 m/s tier's Table 2 row (the smallest stones
and widest, deepest gaps), where evaluate.py's breakdown finds most of the falls; a rule that names
no tier for it uses its stepping-stone tier there. Every 0.4 s (the selector's decision interval)
a robot looks up the tile type under it and `--ahead` metres in front of it and takes the slower of
the two tiers; the matching expert drives it, as in method 6 (one rule keeps the 2.5 m/s expert at
every command instead, as method 5 does). The rules see the map's tile types, which the selector
does not, so they bound what a selector that slows down on certain terrain types could gain with
these experts. Same maps, routes, noise, rollout and distance measure as `evaluate.py`
(`dual_layer.routes.make_rollout` with its `command_rule` hook).

    python scripts/rule_commands.py                 # the 10 evaluation maps, 7 routes each
    python scripts/rule_commands.py --seeds 1000 --routes 1
    python scripts/rule_commands.py --difficulty 1 1 --ahead 1.5   # every tile at full height
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import terrain as terrain_lib  # noqa: E402
from dual_layer import routes  # noqa: E402
from dual_layer import run as run_lib  # noqa: E402
from dual_layer.policy import load_experts  # noqa: E402
from go1_env import EnvError  # noqa: E402
from terrain import TERRAIN_TYPES, TIERS  # noqa: E402

HARD = "stepping, 0.5 m/s row"
TYPES = list(TERRAIN_TYPES) + [HARD]
FAST = {name: 3 for name in TYPES}  # tier index 3 = 3.5 m/s everywhere
METHOD5_EXPERT = "the 2.5 m/s expert commanded 3.5 m/s everywhere (method 5's expert, no selector)"
RULES = {
    "3.5 m/s everywhere (method 4's commands)": FAST,
    METHOD5_EXPERT: FAST,
    "2.5 m/s on stepping stones": {**FAST, "stepping": 2, HARD: 2},
    "1.5 m/s on stepping stones": {**FAST, "stepping": 1, HARD: 1},
    "0.5 m/s on stepping stones (a handover from 3.5 m/s at each stone tile)":
        {**FAST, "stepping": 0, HARD: 0},
    "1.5 m/s on the 0.5 m/s row's stepping stones only": {**FAST, HARD: 1},
    "0.5 m/s on the 0.5 m/s row's stepping stones only": {**FAST, HARD: 0},
    "2.5 m/s on stepping stones and pyramids":
        {**FAST, "stepping": 2, HARD: 2, "concave": 2, "convex": 2},
    "2.5 m/s everywhere (method 3's commands)": {name: 2 for name in TYPES},
}
# rules whose robots keep one expert whatever the command, as method 5 does; the others run the
# command's expert, as method 6 does
ONE_EXPERT = {METHOD5_EXPERT: TIERS.index(routes.METHOD5_EXPERT)}


@dataclass(frozen=True)
class Args:
    """Drive the four experts with terrain-type speed rules on evaluate.py's maps and routes."""

    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); 1000 and up, the seeds no training run uses."""
    routes: int = 7
    """Routes per map (tiles of the grid's first column)."""
    ahead: float = 0.5
    """How far ahead of the robot (m) the rule also looks at the tile type."""
    noise_level: float = 1.0
    """Observation noise in units of the training noise, as in evaluate.py."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the tiles' difficulty, as evaluate.py's --difficulty: (0, 1) the paper's test
    tiles, (1, 1) every tile at its Table 2 row's full heights."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/policy.msgpack for the four experts."""

    RANGES: ClassVar[dict] = dict(seeds=(min(terrain_lib.EVAL_SEEDS), 2**31 - 1), routes=(1, 7),
                                  ahead=(0.0, 8.0), noise_level=(0.0, 10.0),
                                  difficulty=(0.0, 1.0))


def rule_columns(env, terrains):
    """column_under(params, xy [maps, R, 2]) -> [maps, R]: the column of a rule table (TYPES) for
    the tile under each point of map k = terrains[k]: its type, or HARD for stepping stones of the
    0.5 m/s row; the border counts as flat. It is Go1Env.tile_type_under on a copy of the
    params whose tile types are these columns."""
    kinds = np.stack([t.tile_types for t in terrains])  # [maps, tx, ty]
    rows = np.stack([t.tile_tiers for t in terrains])
    columns = jnp.asarray(np.where((kinds == terrain_lib.STEPPING) & (rows == TIERS.index(0.5)),
                                   TYPES.index(HARD), kinds))
    type_under = routes.over_maps(env.tile_type_under, (None, 0))
    return lambda params, xy: type_under(params.replace(tile_types=columns), xy)


def run(args: Args) -> dict:
    experts, _ = load_experts(args.expert_dir, TIERS)
    cfg = routes.eval_env_config(args.noise_level, args.difficulty)
    env, params, terrains = routes.stacked_maps(cfg, args.seeds)
    # one robot per (rule, route); no fixed command and no selector: the rule's tier sets the
    # command and so the expert, as in method 6, except for the ONE_EXPERT rules
    rule = np.repeat(np.arange(len(RULES)), args.routes)
    expert = np.array([ONE_EXPERT.get(name, -1) for name in RULES])[rule]
    plan = routes.Plan(method=rule, route=np.tile(np.arange(args.routes), len(RULES)),
                       fixed=np.full(rule.size, -1), selector=np.full(rule.size, -1),
                       expert=expert, every=np.ones_like(rule))
    table = jnp.asarray([[r[name] for name in TYPES] for r in RULES.values()])  # [rules, types]
    column_under = rule_columns(env, terrains)

    def command_rule(params, state):
        xy = state.data.qpos[..., :2]
        here = column_under(params, xy)
        ahead = column_under(params, xy + jnp.array([args.ahead, 0.0]))
        return jnp.minimum(table[rule, here], table[rule, ahead])  # the slower tier of the two

    print(f"{len(RULES)} rules x {len(args.seeds)} maps x {args.routes} routes"
          f"{routes.difficulty_text(args.difficulty)}, {jax.devices()[0].platform}", flush=True)
    t = time.time()
    (walk, trace), = routes.run_rollout(env, plan, params, experts, {}, chunks=5,
                                        command_rule=command_rule)
    fell = walk.fell
    # [maps, robots]
    dist = routes.route_distance(trace["start_x"], trace["qpos"][..., 0], trace["alive"])
    out = {}
    for i, name in enumerate(RULES):
        per_map = dist[:, rule == i].mean(axis=1)
        out[name] = {"mean_m": float(per_map.mean()), "std_over_maps_m": float(per_map.std()),
                     "falls": int(fell[:, rule == i].sum()),
                     "routes": int((rule == i).sum() * len(args.seeds))}
    print(f"done in {time.time() - t:.0f} s\n")
    print(f"| rule (looks {args.ahead} m ahead) | distance (m) | falls |\n|---|---|---|")
    for name, r in out.items():
        print(f"| {name} | {r['mean_m']:.1f} +- {r['std_over_maps_m']:.1f} | "
              f"{r['falls']} / {r['routes']} |")
    return out


def check_args(args: Args) -> None:
    if not args.seeds:
        raise EnvError("--seeds needs at least one value")
    routes.check_difficulty(args.difficulty)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range check; a bad flag prints one line `error: ...` to stderr
    and exits 2 (tyro's own code), before any work."""
    return run_lib.parse_flags(Args, argv, check_args)


def main(args: Args) -> None:
    try:
        run(args)
    except routes.CHECKPOINT_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main(parse_args())
