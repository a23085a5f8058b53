"""Reproduce the paper's Table 4 and Figures 4-5 from the shipped checkpoints.

    python evaluate.py                   # Table 4 on 10 unseen maps x 7 routes, breakdown, figures
    python evaluate.py --track-speed     # also the experts' speed-tracking report (slow on a CPU)

The paper (Zhang et al. 2024, §3, Table 4) compares the distance the Go1 walks forward in 10 s under
six control methods:
  1-4  a fixed 0.5 / 1.5 / 2.5 / 3.5 m/s command, each with its own expert;
  5    the 2.5 m/s expert, its command chosen every 0.4 s by a selector trained over it;
  6    the dual-layer method: the selector picks the command and the matching expert.
Every method walks the same routes: on each of the evaluation maps (the 7x7 mixed layout, seeds
terrain.EVAL_SEEDS, disjoint from every training seed) a robot starts at the centre of each tile of
the grid's first column facing +x (10 s at 3.5 m/s stays on the map). Distance = displacement
along the initial heading; a fall stops the distance where the robot fell. All routes of all methods
run as one batch through one compiled rollout, in a few chunks so that progress shows.

Outputs under --out: table4.md, table4.json, table4.png (ours beside the paper), breakdown.md
(distance and falls per terrain type), figure4.png / figure4_experts.png (training curves from the
committed CSV logs), figure5.png (gait at a step obstacle: fixed 3.5 m/s vs dual layer, rendered
frames when an offscreen OpenGL is available, and commanded vs actual speed).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

import ddqn_speed
import go1_env
import ppo_expert
import terrain as terrain_lib
from go1_env import EnvConfig, EnvError
from ppo_expert import CheckpointError
from terrain import TIERS, TERRAIN_TYPES, TerrainConfig, TerrainError

PAPER_TABLE4 = {1: 4.8, 2: 13.8, 3: 21.1, 4: 20.5, 5: 24.2, 6: 25.5}
METHODS = {
    1: "0.5 m/s constant command, 0.5 m/s expert",
    2: "1.5 m/s constant command, 1.5 m/s expert",
    3: "2.5 m/s constant command, 2.5 m/s expert",
    4: "3.5 m/s constant command, 3.5 m/s expert",
    5: "2.5 m/s expert, command from the selector",
    6: "dual layer: selector picks command and expert",
}
DECISIONS = 25  # 10 s / 0.4 s


@dataclass(frozen=True)
class Args:
    """Evaluate the shipped checkpoints (Table 4, breakdown, Figures 4 and 5)."""

    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); must differ from every training seed."""
    methods: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    """Methods of Table 4 to run (1-6)."""
    episodes: int = 7
    """Routes per map: a robot starts on each of the first `episodes` tiles of the grid's first column."""
    out: str = "results"
    """Folder for the tables and figures."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/checkpoint.msgpack for the four experts."""
    selector_four: str = "assets/selectors/four/checkpoint.msgpack"
    """Selector over the four experts (method 6)."""
    selector_single: str = "assets/selectors/single/checkpoint.msgpack"
    """Selector over the 2.5 m/s expert (method 5)."""
    figures: bool = True
    """Write Figures 4 and 5 (Figure 5 adds a step-obstacle map to the batch)."""
    step_height: float = 0.12
    """Height of Figure 5's step obstacle (m); the paper's 0.5 m is above a Go1's 0.3 m trunk height."""
    track_speed: bool = False
    """Also report each expert's speed tracking on flat ground and its falls on its training terrain."""
    track_episodes: int = 256
    """Episodes per expert for --track-speed."""
    chunks: int = 5
    """The 25 decisions run in this many compiled calls, with progress between them."""
    noise_level: float = 1.0
    """Observation noise, in units of the training noise (legged_gym's noise scales): 1.0 = the sensor
    model every expert and selector trained with; 0 = exact observations. The selectors are far from
    robust to exact observations (README, "Observation noise at evaluation")."""
    noise_seed: int = 0
    """Seed of the observation noise; robot (map, route) draws the same noise key under every method."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the evaluation tiles' difficulty, uniform per tile: (0, 1) = the range the experts'
    curricula span (the paper's test tiles, the default); (1, 1) = every tile at its Table 2 row's
    full heights. The maps' tile types and tiers stay the same (README, "Tile difficulty")."""

    def __post_init__(self):
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise EnvError(f"unknown method(s) {bad}: the methods are 1-6")
        overlap = set(self.seeds) & set(range(min(terrain_lib.EVAL_SEEDS)))
        if overlap:
            raise EnvError(f"evaluation seeds {sorted(overlap)} are training seeds; use seeds >= {min(terrain_lib.EVAL_SEEDS)}")
        if not 1 <= self.episodes <= 7:
            raise EnvError(f"--episodes {self.episodes}: the 7x7 grid has 1-7 routes per map")
        if DECISIONS % self.chunks:
            raise EnvError(f"--chunks {self.chunks} must divide the {DECISIONS} decisions")
        try:  # the env and terrain configs own the range checks
            eval_env_config(self.noise_level, self.difficulty)
        except EnvError as e:
            raise EnvError(f"--noise-level: {e}") from None
        except TerrainError as e:
            raise EnvError(f"--difficulty: {e}") from None


def eval_env_config(noise_level: float = 1.0, difficulty: tuple[float, float] = (0.0, 1.0)) -> EnvConfig:
    """The evaluation env: eval layout, the training sensor noise and tile difficulty drawn over [0, 1]
    by default, no auto-reset, facing +x at the tile centre."""
    terrain = TerrainConfig(layout="eval", seed=terrain_lib.EVAL_SEEDS[0], eval_difficulty=tuple(difficulty))
    return EnvConfig(tier=3.5, terrain=terrain,
                     noise_level=noise_level, auto_reset=False, random_heading=False, spawn_jitter=0.0,
                     curriculum=False, command_curriculum=False)


def require(path, command: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint {path}: make it with `{command}`")
    return path


# ----------------------------------------------------------------------------------------------
# The batched rollout
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Plan:
    """Per-robot roles of one map's batch (numpy, static): len(methods) x episodes robots."""

    method: np.ndarray  # [R] method number
    route: np.ndarray  # [R] tile row of the start
    fixed: np.ndarray  # [R] tier index of a constant command, -1 = from a selector
    selector: np.ndarray  # [R] 0 none, 1 single (method 5), 2 four (method 6)
    expert: np.ndarray  # [R] tier index of the expert, -1 = the chosen command's


def make_plan(methods, episodes) -> Plan:
    rows = [(m, r) for m in methods for r in range(episodes)]
    method = np.array([m for m, _ in rows])
    fixed = np.where(method <= 4, method - 1, -1)
    selector = np.select([method == 5, method == 6], [1, 2], 0)
    expert = np.where(method <= 4, method - 1, np.where(method == 5, TIERS.index(2.5), -1))
    return Plan(method=method, route=np.array([r for _, r in rows]), fixed=fixed, selector=selector, expert=expert)


def make_rollout(env: go1_env.Go1Env, plan: Plan, actor_hidden, q_hidden: dict, chunk_decisions: int,
                 noise_seed: int = 0, command_rule: Optional[Callable] = None):
    """Compiled (init, chunk): init places the robots; chunk runs `chunk_decisions` decisions.

    command_rule(params, state) -> [maps, R] tier index, optional: where it is >= 0 it replaces the
    robot's command at each decision (`scripts/rule_commands.py` drives robots by terrain type)."""
    over = ddqn_speed.over_maps
    speeds = jnp.asarray(TIERS)
    fixed, sel, exp = (jnp.asarray(x) for x in (plan.fixed, plan.selector, plan.expert))

    def q_of(which, sels, obs):
        s = sels[which]
        return ppo_expert.MLP(q_hidden[which], len(TIERS)).apply({"params": s["params"]},
                                                                 ppo_expert.normalize(s["normalizer"], obs))

    def choose(sels, obs):
        choice = fixed
        for which, code in (("single", 1), ("four", 2)):
            if which in sels:
                greedy = jnp.argmax(q_of(which, sels, obs), axis=-1)
                choice = jnp.where(sel == code, greedy, choice)
        return choice

    def init(params):
        def one(p, route, key):
            return env.reset_to(p, key, jnp.array([0, route]), 0.0, 0.0)
        # the only randomness is the observation noise: robot (map, route) gets the same key under
        # every method, so that the methods meet the same noise as long as their states agree
        base = jax.random.PRNGKey(noise_seed)
        n_maps = params.heights.shape[0]
        keys = jax.vmap(lambda m: jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(base, m), r))(
            jnp.asarray(plan.route)))(jnp.arange(n_maps))
        return jax.vmap(lambda p, k: jax.vmap(one, (None, 0, 0))(p, jnp.asarray(plan.route), k))(params, keys)

    step = over(env.step, (None, 0, 0))
    type_under = over(lambda p, xy: ddqn_speed.tile_type_under(env, p, xy), (None, 0))
    set_command = over(env.set_command, (0, 0), (0, 0))

    @jax.jit
    def chunk(params, experts, sels, carry):
        def decision(carry, _):
            state, alive, fell, by_type = carry
            choice = jax.vmap(lambda o: choose(sels, o))(state.obs)  # [M, R]
            if command_rule is not None:
                ruled = command_rule(params, state)
                choice = jnp.where(ruled >= 0, ruled, choice)
            state = set_command(state, speeds[choice])
            which = jnp.where(exp >= 0, exp, choice)

            def substep(carry, _):
                state, alive, fell, by_type = carry
                act = jax.vmap(lambda w, o: ddqn_speed.stacked_action(actor_hidden, experts, w, o))(which, state.obs)
                before = state.data.qpos[..., :2]
                kind = type_under(params, before)
                new = step(params, state, act)
                dx = jnp.where(alive, new.data.qpos[..., 0] - before[..., 0], 0.0)
                by_type = by_type + jax.nn.one_hot(kind, len(TERRAIN_TYPES)) * dx[..., None]
                fell = fell | (alive & new.terminated)
                alive = alive & ~(new.terminated | new.truncated)
                trace = {"qpos": new.data.qpos, "command": new.command[..., 0],
                         "speed": new.metrics["speed/forward"], "alive": alive, "fell": fell}
                return (new, alive, fell, by_type), trace

            return jax.lax.scan(substep, (state, alive, fell, by_type), None,
                                length=ddqn_speed.DECISION_STEPS)

        carry, trace = jax.lax.scan(decision, carry, None, length=chunk_decisions)
        trace = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)  # [steps, M, R, ...]
        return carry, trace

    def start(params):
        state = init(params)
        m, r = state.obs.shape[0], plan.route.size
        return (state, jnp.ones((m, r), bool), jnp.zeros((m, r), bool), jnp.zeros((m, r, len(TERRAIN_TYPES))))

    return jax.jit(start), chunk


# ----------------------------------------------------------------------------------------------
# Tables and figures
# ----------------------------------------------------------------------------------------------

def eval_maps(cfg: go1_env.EnvConfig, seeds, extra_terrains=()) -> tuple[go1_env.Go1Env, go1_env.EnvParams, list]:
    """The env and the stacked params of the evaluation maps of `seeds`, then of `extra_terrains`,
    and the evaluation maps' Terrain objects (host side: their tiles' types, rows and difficulties)."""
    terrains = [terrain_lib.make_terrain(dataclasses.replace(cfg.terrain, seed=s)) for s in seeds]
    env = go1_env.Go1Env(cfg, terrains[0])
    return env, ddqn_speed.stack_params([env.make_params(t) for t in [*terrains, *extra_terrains]]), terrains


def run_rollout(env, plan: Plan, params, experts, actor_hidden, sels: dict, q_hidden: dict, chunks: int,
                noise_seed: int = 0, command_rule: Optional[Callable] = None) -> tuple[tuple, dict]:
    """All routes of `plan` for 10 s, in `chunks` compiled calls with progress between them.
    Returns the final carry (state, alive, fell, by_type) and the trace [T, maps, R, ...]
    on the host, with the spawn points' x as trace["start_x"] [maps, R]."""
    start, chunk = make_rollout(env, plan, actor_hidden, q_hidden, DECISIONS // chunks, noise_seed, command_rule)
    carry = start(params)
    start_x = np.asarray(carry[0].data.qpos[..., 0])
    traces = []
    for c in range(chunks):
        t = time.time()
        carry, trace = chunk(params, experts, sels, carry)
        traces.append(jax.device_get(trace))
        done = (c + 1) * DECISIONS // chunks * 0.4
        print(f"  simulated {done:4.1f} s of 10 s ({time.time() - t:.1f} s{' incl. compile' if c == 0 else ''})",
              flush=True)
    trace = {k: np.concatenate([tr[k] for tr in traces]) for k in traces[0]}
    return jax.device_get(carry), {**trace, "start_x": start_x}


def route_distance(start_x, x, alive) -> np.ndarray:
    """Displacement along the initial heading (+x), frozen at the step a robot's episode ended.

    start_x [...]; x, alive [T, ...] after each step; alive[t] False from the step of a fall on."""
    return np.take_along_axis(x, last_step(alive)[None], axis=0)[0] - start_x


def last_step(alive) -> np.ndarray:
    """[...]: the step each episode ended in (the first one after which the robot was no longer
    alive), or the last step for a robot that walked all of them. alive [T, ...] after each step."""
    return np.where(alive.all(axis=0), alive.shape[0] - 1, np.argmin(alive, axis=0))


def fall_tiles(terrains, xy, alive, fell, dt: float) -> dict:
    """Where each robot fell, [maps, R] each: "kind" and "row" (tier index) of the tile, -1 where it
    did not fall or fell off the tile grid; the tile's "difficulty" and the robot's "x_in_tile" (m
    past the tile's near edge along +x), NaN there; "time_s" of the fall. xy [T, maps, R, 2] and
    alive [T, maps, R] after each step of dt seconds (as in route_distance), fell [maps, R]."""
    step = last_step(alive)
    where = np.take_along_axis(xy, step[None, ..., None], axis=0)[0]  # [maps, R, 2]
    out = {"kind": np.full(fell.shape, -1), "row": np.full(fell.shape, -1),
           "difficulty": np.full(fell.shape, np.nan), "x_in_tile": np.full(fell.shape, np.nan),
           "time_s": np.where(fell, (step + 1) * dt, np.nan)}
    for k, t in enumerate(terrains):
        i, j, inside = terrain_lib.tile_of(where[k], t.tile_size, t.tile_types.shape, np)
        on = fell[k] & inside
        out["kind"][k] = np.where(on, t.tile_types[i, j], -1)
        out["row"][k] = np.where(on, t.tile_tiers[i, j], -1)
        out["difficulty"][k] = np.where(on, t.tile_difficulty[i, j], np.nan)
        out["x_in_tile"][k] = np.where(on, where[k, :, 0] - i * t.tile_size, np.nan)
    return out


def command_use(command, alive) -> tuple[np.ndarray, np.ndarray]:
    """Mean commanded speed of each robot over the steps it walked, [...], and the share of those
    steps at each tier speed, [..., 4]. command, alive [T, ...]: the command of step t, and whether
    the robot was still walking after step t."""
    walking = np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)  # before step t
    n = np.maximum(walking.sum(axis=0), 1)
    mean = (command * walking).sum(axis=0) / n
    share = np.stack([((np.abs(command - s) < 1e-3) & walking).sum(axis=0) / n for s in TIERS], axis=-1)
    return mean, share


def tiles_entered(terrains, xy, alive) -> np.ndarray:
    """[maps, R, types, tiers]: how many distinct tiles of each type and Table 2 row each robot
    stood on before its episode ended (the step of a fall included). xy [T, maps, R, 2] and alive
    [T, maps, R] after each step, as in fall_tiles."""
    walked = np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)  # the robot took step t
    _, n_maps, n_robots = alive.shape
    out = np.zeros((n_maps, n_robots, len(TERRAIN_TYPES), len(TIERS)), np.int32)
    for k, t in enumerate(terrains):
        i, j, inside = terrain_lib.tile_of(xy[:, k], t.tile_size, t.tile_types.shape, np)  # [T, R] each
        on = walked[:, k] & inside
        for r in range(n_robots):
            for a, b in set(zip(i[on[:, r], r].tolist(), j[on[:, r], r].tolist())):
                out[k, r, t.tile_types[a, b], t.tile_tiers[a, b]] += 1
    return out


def falls_by_tile(kind, row, entered) -> dict:
    """{"<type>, <speed> m/s row": {"falls", "entered"}} for every tile class the robots entered:
    falls on such tiles (fall_tiles' kind, row) and tiles of it entered (tiles_entered's counts)."""
    totals = entered.reshape(-1, len(TERRAIN_TYPES), len(TIERS)).sum(axis=0)
    out = {}
    for k, r in zip(*np.nonzero(totals)):
        out[tile_class(k, r)] = {"falls": int(((kind == k) & (row == r)).sum()), "entered": int(totals[k, r])}
    return dict(sorted(out.items()))


def tile_class(kind: int, row: int) -> str:
    return f"{TERRAIN_TYPES[kind]}, {TIERS[row]} m/s row"


def fall_list(falls: dict, seeds, routes) -> list[dict]:
    """One record per fall on the tile grid (fall_tiles' arrays for one method's robots, [maps, R])."""
    out = []
    for k, r in zip(*np.nonzero(falls["kind"] >= 0)):
        out.append({"map_seed": int(seeds[k]), "route": int(routes[r]),
                    "tile": tile_class(falls["kind"][k, r], falls["row"][k, r]),
                    "difficulty": round(float(falls["difficulty"][k, r]), 3),
                    "x_in_tile_m": round(float(falls["x_in_tile"][k, r]), 2),
                    "time_s": round(float(falls["time_s"][k, r]), 2)})
    return out


def summarise(plan: Plan, dist, fell, by_type, command, alive, falls: dict, entered, seeds) -> dict:
    """Per-method statistics; dist etc. are [maps, R] and command, alive [T, maps, R], for the
    evaluation maps (seeds) only; falls = fall_tiles(...), entered = tiles_entered(...)."""
    out = {}
    mean_cmd, share = command_use(command, alive)
    fall_type = np.where(falls["kind"] >= 0, falls["kind"], terrain_lib.FLAT)  # off the tile grid: the flat border
    for m in sorted(set(plan.method.tolist())):
        cols = plan.method == m
        per_map = dist[:, cols].mean(axis=1)  # mean over the routes of each map
        routes = dist[:, cols].ravel()
        types = {}
        for k, name in enumerate(TERRAIN_TYPES):
            types[name] = {"distance_per_route": float(by_type[:, cols, k].mean()),
                           "falls": int((fell[:, cols] & (fall_type[:, cols] == k)).sum())}
        out[m] = {
            "method": m, "description": METHODS[m], "paper_m": PAPER_TABLE4[m],
            "mean_m": float(per_map.mean()), "std_over_maps_m": float(per_map.std()),
            "std_over_routes_m": float(routes.std()), "routes": int(routes.size),
            "falls": int(fell[:, cols].sum()), "per_map_m": per_map.tolist(), "per_type": types,
            "falls_by_tile": falls_by_tile(falls["kind"][:, cols], falls["row"][:, cols], entered[:, cols]),
            "fall_list": fall_list({k: v[:, cols] for k, v in falls.items()}, seeds, plan.route[cols]),
            "mean_command_mps": float(mean_cmd[:, cols].mean()),
            "command_share": {str(t): float(v) for t, v in zip(TIERS, share[:, cols].mean(axis=(0, 1)))},
        }
    return out


def _difficulty_text(difficulty) -> str:
    lo, hi = difficulty
    return f", every tile at difficulty {lo:g}" if lo == hi else f", tile difficulty uniform in [{lo:g}, {hi:g}]"


def md_head(*cells: str) -> list[str]:
    """A markdown table's header line and its separator, one '---' per cell."""
    return ["| " + " | ".join(cells) + " |", "|" + "---|" * len(cells)]


def write_table(results: dict, out: Path, meta: dict) -> str:
    lines = [f"Table 4: distance walked forward in 10 s, mean +- std over {meta['maps']} evaluation maps "
             f"(seeds {meta['seeds'][0]}..{meta['seeds'][-1]}), {meta['routes_per_map']} routes per map, "
             f"observation noise {meta['noise_level']:g} x training noise" + _difficulty_text(meta["difficulty"]) + ".",
             "", *md_head("Method", "Control method", "Paper (m)", "Ours (m)", "Ours - paper (m)", "Falls",
                          "Mean command (m/s)")]
    for m, r in results.items():
        lines.append(f"| {m} | {r['description']} | {r['paper_m']:.1f} | {r['mean_m']:.1f} +- {r['std_over_maps_m']:.1f} | "
                     f"{r['mean_m'] - r['paper_m']:+.1f} | {r['falls']} / {r['routes']} | {r['mean_command_mps']:.2f} |")
    best = max(results.values(), key=lambda r: r["mean_m"])
    lines += ["", f"Best: method {best['method']} ({best['mean_m']:.1f} m). Checkpoints: " +
              ", ".join(f"{k} {v[:12]}" for k, v in meta["checkpoints"].items())]
    other = [k for k, same in meta.get("selector_trained_over_these_experts", {}).items() if not same]
    if other:
        lines += ["", "Note: the " + " and ".join(f"'{k}'" for k in other) + " selector(s) were trained over "
                  "other expert checkpoints than these (their sha256 differ)."]
    text = "\n".join(lines) + "\n"
    (out / "table4.md").write_text(text)
    (out / "table4.json").write_text(json.dumps({"meta": meta, "methods": results}, indent=1))

    breakdown = ["Distance walked on each terrain type per route (m) and falls that happened on it.", "",
                 *md_head("Method", *TERRAIN_TYPES)]
    for m, r in results.items():
        cells = [f"{r['per_type'][t]['distance_per_route']:.1f} m, {r['per_type'][t]['falls']} falls"
                 for t in TERRAIN_TYPES]
        breakdown.append(f"| {m} | " + " | ".join(cells) + " |")
    breakdown += ["", "'flat' is the border and the flat parts of no tile type: routes that run past the grid's "
                  "last column.", "", "Falls by the tile they happened on, its type and the Table 2 row its "
                  "parameters were drawn from (the 0.5 m/s tier's row is the hardest ground): falls / tiles of "
                  "that class the method's robots entered. Classes no method fell on are left out.", ""]
    kinds = sorted({k for r in results.values() for k, v in r["falls_by_tile"].items() if v["falls"]})
    if kinds:
        breakdown += md_head("Method", *kinds, "All falls")
        for m, r in results.items():
            cells = [r["falls_by_tile"].get(k, {"falls": 0, "entered": 0}) for k in kinds]
            breakdown.append(f"| {m} | " + " | ".join(f"{c['falls']} / {c['entered']}" for c in cells) +
                             f" | {r['falls']} |")
    else:
        breakdown.append("No method fell.")
    (out / "breakdown.md").write_text("\n".join(breakdown) + "\n")
    return text


def plot_table(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = list(results)
    x = np.arange(len(ms))
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.bar(x - 0.2, [PAPER_TABLE4[m] for m in ms], 0.4, color="0.7", label="paper (Isaac Gym)")
    ax.bar(x + 0.2, [results[m]["mean_m"] for m in ms], 0.4, yerr=[results[m]["std_over_maps_m"] for m in ms],
           color="tab:blue", capsize=3, label="ours (MJX)")
    ax.set_xticks(x, [f"{m}" for m in ms])
    ax.set(xlabel="method", ylabel="distance in 10 s (m)", title="Table 4: distance walked in 10 s")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _curve(ax, csv_path: Path, title: str):
    if not csv_path.is_file():
        ax.text(0.5, 0.5, f"no log at\n{csv_path}", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(title)
        return
    ppo_expert.draw_curve(ax, csv_path)
    ax.set(title=title, xlabel="iteration (the paper's 'episode')", ylabel="mean episode reward")


def figure4(args: Args, out: Path) -> None:
    """Training curves from the committed CSV logs, in the paper's Figure 4 style."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7, 6), dpi=110)
    _curve(axes[0], Path(args.selector_four).with_name("log.csv"), "Dual layer (method 6): selector over four experts")
    _curve(axes[1], Path(args.selector_single).with_name("log.csv"), "Method 5: selector over the 2.5 m/s expert")
    fig.tight_layout()
    fig.savefig(out / "figure4.png")
    plt.close(fig)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), dpi=110)
    for ax, s in zip(axes.ravel(), TIERS):
        _curve(ax, ddqn_speed.expert_path(args.expert_dir, s).with_name("log.csv"), f"PPO expert {s} m/s")
    fig.tight_layout()
    fig.savefig(out / "figure4_experts.png")
    plt.close(fig)


def render_frames(mj_model, qpos_list, size=(240, 320)) -> Optional[list]:
    """Offscreen frames of the robot at each qpos, or None when no OpenGL context can be made.

    MuJoCo picks its OpenGL backend once, at import, and a missing one can abort the process, so
    the frames are rendered in a child process: MUJOCO_GL if set, else OSMesa, then EGL."""
    import mujoco

    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["osmesa", "egl"]
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveModel(mj_model, os.path.join(tmp, "model.mjb"), None)
        np.save(os.path.join(tmp, "qpos.npy"), np.asarray(qpos_list))
        for backend in backends:
            env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
            env["MUJOCO_GL"] = backend
            code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); "
                    f"from evaluate import _render_worker; _render_worker({tmp!r}, {size[0]}, {size[1]})")
            run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=300)
            frames = os.path.join(tmp, "frames.npy")
            if run.returncode == 0 and os.path.isfile(frames):
                return list(np.load(frames))
    return None


def _render_worker(folder: str, height: int, width: int) -> None:
    """Child process of render_frames: model.mjb + qpos.npy in `folder` -> frames.npy."""
    import mujoco

    model = mujoco.MjModel.from_binary_path(os.path.join(folder, "model.mjb"))
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 1.6, 100.0, -12.0
    frames = []
    for q in np.load(os.path.join(folder, "qpos.npy")):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        cam.lookat[:] = [q[0], q[1], q[2] - 0.1]
        renderer.update_scene(data, cam)
        frames.append(renderer.render().copy())
    renderer.close()
    np.save(os.path.join(folder, "frames.npy"), np.stack(frames))


def figure5(args: Args, env, step_terrain, plan: Plan, trace: dict, step_x: float, depth: float, out: Path) -> str:
    """Fixed 3.5 m/s (method 4) vs the dual layer (method 6) at the step obstacle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {m: int(np.where((plan.method == m) & (plan.route == 0))[0][0]) for m in (4, 6) if m in plan.method}
    if len(rows) < 2:
        return "figure 5 needs methods 4 and 6"
    t = np.arange(trace["speed"].shape[0]) * env.cfg.ctrl_dt
    model = env.mj_model_for(step_terrain)
    picks, notes = {}, []
    for m, r in rows.items():
        qpos = trace["qpos"][:, -1, r]  # the step map is the last map of the batch
        x = qpos[:, 0]
        fall = int(np.argmax(trace["fell"][:, -1, r])) if trace["fell"][:, -1, r].any() else None
        idx = []
        for target in (step_x - 0.6, step_x + depth / 2, step_x + depth + 0.8):
            hit = np.where(x >= target)[0]
            idx.append(int(hit[0]) if hit.size else -1)
        if -1 in idx:  # it never got past the step: show it before, at and after its fall
            end = fall if fall is not None else len(t) - 1
            idx = [max(0, end - 20), end, min(len(t) - 1, end + 25)]
        picks[m] = idx
        notes.append(f"method {m}: {'fell at t = %.2f s' % t[fall] if fall is not None else 'no fall'}, "
                     f"{x[-1] - x[0]:.1f} m in 10 s")
    frames = {m: render_frames(model, [trace["qpos"][i, -1, rows[m]] for i in picks[m]]) for m in rows}
    have_frames = all(f is not None for f in frames.values())
    fig = plt.figure(figsize=(11, 7 if have_frames else 3.5), dpi=110)
    grid = fig.add_gridspec(3 if have_frames else 1, 3, height_ratios=[1, 1, 1.1] if have_frames else [1])
    if have_frames:
        for row, (m, label) in enumerate(((6, "A: dual layer"), (4, "B: fixed 3.5 m/s"))):
            for j in range(3):
                ax = fig.add_subplot(grid[row, j])
                ax.imshow(frames[m][j])
                ax.set_axis_off()
                ax.set_title(f"{label[0]}{j + 1} (t = {t[picks[m][j]]:.2f} s)", fontsize=9)
    ax = fig.add_subplot(grid[-1, :])
    for m, color in ((6, "tab:blue"), (4, "tab:red")):
        r = rows[m]
        ax.plot(t, trace["speed"][:, -1, r], color=color, lw=1.2, label=f"method {m} actual")
        ax.plot(t, trace["command"][:, -1, r], color=color, lw=1, ls="--", label=f"method {m} command")
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="time (s)", ylabel="forward speed (m/s)",
           title=f"Step obstacle {args.step_height:.2f} m high at x = {step_x - 4:.0f} m from the start")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "figure5.png")
    plt.close(fig)
    note = "; ".join(notes)
    if not have_frames:
        note += " (no offscreen OpenGL: frames skipped; install libosmesa6, README)"
    return note


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------

def load_selector(path, experts_kind: str, command: str, seeds) -> ddqn_speed.Selector:
    """A selector of the right kind that never trained on an evaluation map."""
    sel = ddqn_speed.load_selector(require(path, command))
    if sel.experts != experts_kind:
        raise CheckpointError(f"{path} is a selector over '{sel.experts}' experts, expected '{experts_kind}'")
    seen = sorted(set(sel.map_seeds) & set(seeds))
    if seen:
        raise EnvError(f"evaluation seeds {seen} were training maps of {path}")
    return sel


def evaluate(args: Args) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    experts, actor_hidden, files = ddqn_speed.load_experts(args.expert_dir, TIERS)
    checkpoints = {f"expert {f['speed']}": f["sha256"] for f in files}
    sels, q_hidden, same_experts = {}, {}, {}
    for method, kind, path, make in (
            (5, "single", args.selector_single, "python ddqn_speed.py --experts single --expert-speed 2.5 "),
            (6, "four", args.selector_four, "python ddqn_speed.py ")):
        if method in args.methods:
            s = load_selector(path, kind, make + f"--out-dir {Path(path).parent}", args.seeds)
            sels[kind], q_hidden[kind] = {"params": s.params, "normalizer": s.normalizer}, s.q_hidden
            checkpoints[f"selector {kind}"] = ddqn_speed.file_sha256(path)
            same_experts[kind] = ddqn_speed.same_experts(s.expert_files, files)
    for kind, same in same_experts.items():
        if not same:
            print(f"note: the '{kind}' selector was trained over other expert checkpoints than those in "
                  f"{args.expert_dir} (sha256 differ); it drives these experts as they are")

    cfg = eval_env_config(args.noise_level, args.difficulty)
    step_x, depth = cfg.terrain.tile_size + 1.0, 1.0  # 5 m ahead of the first column's centres
    step_terrain = None
    if args.figures:
        flat = terrain_lib.make_terrain(dataclasses.replace(cfg.terrain, layout="flat"))
        step_terrain = terrain_lib.add_step_obstacle(flat, step_x, depth, args.step_height)
    env, params, terrains = eval_maps(cfg, args.seeds, [step_terrain] if args.figures else [])
    plan = make_plan(args.methods, args.episodes)
    print(f"Table 4: methods {list(args.methods)} x {len(args.seeds)} maps x {args.episodes} routes = "
          f"{plan.route.size * len(args.seeds)} robots{' + the Figure 5 step map' if args.figures else ''}, "
          f"{jax.devices()[0].platform}")
    carry, trace = run_rollout(env, plan, params, experts, actor_hidden, sels, q_hidden, args.chunks,
                               args.noise_seed)
    state, alive, fell, by_type = carry
    dist = route_distance(trace["start_x"], trace["qpos"][..., 0], trace["alive"])
    ne = len(args.seeds)
    xy, walking = trace["qpos"][:, :ne, :, :2], trace["alive"][:, :ne]
    results = summarise(plan, dist[:ne], fell[:ne], by_type[:ne], trace["command"][:, :ne],
                        walking, fall_tiles(terrains, xy, walking, fell[:ne], cfg.ctrl_dt), tiles_entered(terrains, xy, walking),
                        args.seeds)
    meta = {"seeds": list(args.seeds), "maps": ne, "routes_per_map": args.episodes, "methods": list(args.methods),
            "noise_level": args.noise_level, "difficulty": list(args.difficulty),
            "device": jax.devices()[0].device_kind, "checkpoints": checkpoints,
            "selector_trained_over_these_experts": same_experts, "wall_time_s": round(time.time() - t0, 1)}
    text = write_table(results, out, meta)
    plot_table(results, out / "table4.png")
    print()
    print(text)
    if args.figures:
        figure4(args, out)
        note = figure5(args, env, step_terrain, plan, trace, step_x, depth, out)
        print(f"figure 5: {note}")
    if args.track_speed:
        speed_report(args, out)
    print(f"wrote {out}/ in {time.time() - t0:.0f} s")
    return results


def speed_report(args: Args, out: Path) -> None:
    rows = []
    for s in TIERS:
        path = ddqn_speed.expert_path(args.expert_dir, s)
        report = ppo_expert.expert_report(path, args.track_episodes)
        flat, rough, handover = report["flat"], report["train"], report["handover"]
        rows.append((s, flat, rough, handover))
        print(f"  expert {s}: flat {flat['mean_speed']:.2f} +- {flat['std_speed']:.2f} m/s at {s} m/s, "
              f"falls on its terrain {rough['fall_rate']:.1%}, after a handover at {ppo_expert.HANDOVER_SPEED} m/s "
              f"{handover['fall_rate']:.1%}", flush=True)
    levels = " / ".join(str(i) for i in range(len(rows[0][2]["falls_by_level"])))
    lines = [f"Speed tracking of the experts: {args.track_episodes} episodes of 10 s each, deterministic policy.", "",
             *md_head("Expert", "Flat: commanded (m/s)", "Flat: mean forward speed (m/s)", "within 10%?",
                      "Own terrain: Table 2 row (m/s)", "Own terrain: falls", f"falls / episodes on level {levels}",
                      f"Own terrain, handover (starts at {ppo_expert.HANDOVER_SPEED} m/s, commanded the tier speed): falls")]
    for s, flat, rough, handover in rows:
        ok = abs(flat["mean_speed"] - s) <= 0.1 * s if s < 3.5 else flat["mean_speed"] >= 3.0
        by_level = " / ".join(f"{f}/{n}" for f, n in zip(rough["falls_by_level"], rough["episodes_by_level"]))
        lines.append(f"| {s} | {s} | {flat['mean_speed']:.2f} +- {flat['std_speed']:.2f} | {'yes' if ok else 'no'} | "
                     f"{rough['terrain_row']:g} | {rough['fall_rate']:.1%} | {by_level} | {handover['fall_rate']:.1%} |")
    lines += ["", "Own terrain: the tier's training map, every level, the tier's random commands, from rest; its "
              "ground is the Table 2 row the expert last trained on (its own tier's, unless --env.terrain-tier). "
              f"Handover: the same starts, but the trunk already moving forward at {ppo_expert.HANDOVER_SPEED} m/s and the "
              "command the tier's speed, as when method 6's selector slows a running robot down."]
    (out / "speed_tracking.md").write_text("\n".join(lines) + "\n")
    (out / "speed_tracking.json").write_text(json.dumps(
        [{"tier": s, "flat": f, "train": r, "handover": h} for s, f, r, h in rows], indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    import tyro

    try:
        evaluate(tyro.cli(Args))
    except (EnvError, TerrainError, CheckpointError) as e:
        sys.exit(f"error: {e}")
