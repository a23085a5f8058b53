"""Table 4's routes, shared by evaluate.py, scripts/ablation.py, scripts/rule_commands.py and
bench/contact_slots.py.

  - the evaluation env (`eval_env_config`) and maps (`stacked_maps`): the 7x7 mixed layout of the
    seeds terrain.EVAL_SEEDS, the nominal robot, the start on each tile of the grid's first
    column facing +x;
  - `Plan`: each robot's role in one batch (its method, route, fixed command or selector,
    expert, decision period); `METHODS`;
  - `make_rollout` / `run_rollout`: every route of every method as one batch, each policy step
    the dual layer's (`dual_layer.policy.dual_layer_step`), in MJX or in plain MuJoCo
    (`MujocoEngine`, a converged solver as a deployment simulator runs it);
  - the route statistics (distance, falls and the tiles they happened on, commands), their merge
    over noise seeds and the paired leads (`merge_seeds`, `paired_lead`, `paired_verdict`), and
    the markdown helpers of the tables;
  - `load_policies`, `run_methods`, `run_meta`: the experts and selectors a set of methods needs,
    their rollout on the evaluation maps per noise seed, and the provenance of a result;
  - the tile-class speed rules (`RULES`, `run_rules`, `rule_bound`) of
    scripts/rule_commands.py and evaluate.py --crossing;
  - the ground of an expert's own report (`report_env_config`, `own_terrain_start`,
    `first_column_start`);
  - `choice_report`: a selector's chosen speeds per terrain type (choices.md, choices.png).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import shlex
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

import go1_env
import terrain as terrain_lib
from dual_layer.policy import (DECISION_STEPS, SELECTOR_VARIANTS, Experts, SelectorNet,
                               checked_selector, dual_layer_action, dual_layer_step,
                               greedy_command, load_experts, same_experts)
from dual_layer.run import CheckpointError, file_sha256, git_commit, machine, pyplot
from go1_env import EnvConfig, EnvError
from terrain import TERRAIN_TYPES, TIERS, TerrainConfig, TerrainError

PAPER_TABLE4 = {1: 4.8, 2: 13.8, 3: 21.1, 4: 20.5, 5: 24.2, 6: 25.5}
"""The paper's Table 4 (m walked in 10 s) per method."""
METHODS = {
    1: "0.5 m/s constant command, 0.5 m/s expert",
    2: "1.5 m/s constant command, 1.5 m/s expert",
    3: "2.5 m/s constant command, 2.5 m/s expert",
    4: "3.5 m/s constant command, 3.5 m/s expert",
    5: "2.5 m/s expert, command from the selector",
    6: "dual layer: selector picks command and expert",
}
METHOD5_EXPERT = 2.5
"""The one expert of method 5 and of its selector (m/s)."""
EXPERT_DIR = "assets/experts"
"""The shipped experts, <speed>/policy.msgpack."""
SELECTOR_DIR = "assets/selectors"
"""The shipped selectors, <name>/selector.msgpack."""
SELECTOR_FOUR = f"{SELECTOR_DIR}/four/selector.msgpack"
"""The shipped selector over the four experts (method 6)."""
SELECTOR_SINGLE = f"{SELECTOR_DIR}/single/selector.msgpack"
"""The shipped selector over the 2.5 m/s expert (method 5)."""
CHECKPOINT_ERRORS = (CheckpointError, EnvError, TerrainError)
"""Bad files or settings: reported as one line, never a traceback."""


# ----------------------------------------------------------------------------------------------
# The evaluation env and maps
# ----------------------------------------------------------------------------------------------

def eval_env_config(noise_level: float = 1.0,
                    difficulty: tuple[float, float] = (0.0, 1.0)) -> EnvConfig:
    """The evaluation env: eval layout, the nominal robot (no domain randomisation, no pushes),
    the training sensor noise and tile difficulty drawn over [0, 1] by default, no auto-reset,
    facing +x at the tile centre."""
    terrain = TerrainConfig(layout="eval", seed=terrain_lib.EVAL_SEEDS[0],
                            eval_difficulty=tuple(difficulty))
    return EnvConfig(tier=3.5, terrain=terrain, noise_level=noise_level, auto_reset=False,
                     random_heading=False, spawn_jitter=0.0, curriculum=False,
                     command_curriculum=False, randomize="off")


def check_difficulty(difficulty: tuple[float, float]) -> None:
    """Refuses a --difficulty range whose low end exceeds its high end (EnvError); the bounds
    themselves are checked with the other flags' RANGES."""
    lo, hi = difficulty
    if lo > hi:
        raise EnvError(f"--difficulty {lo:g} {hi:g}: low must not exceed high")


def check_chunks(chunks: int) -> None:
    """Refuses a --chunks that does not divide an episode's decisions (EnvError)."""
    decisions = decisions_per_episode(eval_env_config())
    if decisions % chunks:
        raise EnvError(f"--chunks {chunks} must divide the {decisions} decisions")


def check_variants(variants: Sequence[str]) -> None:
    """Refuses --variants names that are not folders of a selector of their own, or given twice
    (EnvError)."""
    for name in variants:
        if name in ("four", "single") or not name.replace("_", "").replace("-", "").isalnum():
            raise EnvError(f"--variants {name!r}: a folder name of --selector-dir other than "
                           "'four' and 'single' (methods 6 and 5), e.g. "
                           + " ".join(SELECTOR_VARIANTS))
    if len(set(variants)) < len(variants):
        raise EnvError(f"--variants {' '.join(variants)}: each name once")


def decisions_per_episode(cfg: EnvConfig) -> int:
    """Decisions of the paper's selector in one episode (10 s / 0.4 s = 25)."""
    return cfg.max_steps // DECISION_STEPS


def stack_params(params_list):
    """EnvParams of several maps of one layout, stacked on a leading map axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)


def over_maps(fn, robot_axes, map_axes=None):
    """vmap over the robots of a map (robot_axes), then over maps (map_axes, default all 0)."""
    return jax.vmap(jax.vmap(fn, robot_axes),
                    map_axes if map_axes is not None else (0,) * len(robot_axes))


def stacked_maps(cfg: EnvConfig, seeds) -> tuple[go1_env.Go1Env, go1_env.EnvParams, list]:
    """The env, the params of the maps of `seeds` (cfg's layout) stacked on a leading map axis,
    and their Terrain objects (host side: their tiles' types, rows and difficulties)."""
    terrains = [terrain_lib.make_terrain(dataclasses.replace(cfg.terrain, seed=s)) for s in seeds]
    env = go1_env.Go1Env(cfg, terrains[0])
    return env, stack_params([env.make_params(t) for t in terrains]), terrains


# ----------------------------------------------------------------------------------------------
# The batched rollout of Table 4
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Plan:
    """Per-robot roles of one map's batch (numpy, static): len(methods) x episodes robots.

    The rollout runs in ticks of `tick` policy steps (the largest that every decision period in
    the batch is a multiple of); a robot decides at every `every`-th tick."""

    method: np.ndarray  # [R] method number
    route: np.ndarray  # [R] tile row of the start
    fixed: np.ndarray  # [R] tier index of a constant command, -1 = from a selector
    selector: np.ndarray  # [R] index into `selectors` of the robot's selector, -1 = none
    expert: np.ndarray  # [R] tier index of the expert, -1 = the chosen command's
    every: np.ndarray  # [R] ticks per decision
    selectors: tuple[str, ...] = ()  # the batch's selectors: "single", "four", variants' names
    tick: int = DECISION_STEPS  # policy steps per tick


def method_selector(method: int, variants: Sequence[str] = ()) -> Optional[str]:
    """The selector a method's robots follow: "single" (5), "four" (6), the variant of method
    7, 8, ... (the order of --variants), None for a fixed command."""
    if method >= 7:
        return variants[method - 7]
    return {5: "single", 6: "four"}.get(method)


def method_description(method: int, variants: Sequence[str]) -> str:
    return METHODS[method] if method <= 6 else f"dual layer, selector '{variants[method - 7]}'"


def make_plan(methods, episodes, variants: Sequence[str] = (),
              decision_steps: Optional[dict] = None) -> Plan:
    """The robots of `methods` (7, 8, ... = `variants`), `episodes` routes each; decision_steps:
    {selector: policy steps per decision}, DECISION_STEPS for any not given."""
    decision_steps = decision_steps or {}
    rows = [(m, r) for m in methods for r in range(episodes)]
    method = np.array([m for m, _ in rows])
    names = tuple(dict.fromkeys(n for m in methods if (n := method_selector(m, variants))))
    period = {n: decision_steps.get(n, DECISION_STEPS) for n in names}
    tick = int(np.gcd.reduce([DECISION_STEPS, *period.values()]))
    which = [method_selector(m, variants) for m in method]
    fixed = np.where(method <= 4, method - 1, -1)
    expert = np.where(method <= 4, method - 1,
                      np.where(method == 5, TIERS.index(METHOD5_EXPERT), -1))
    every = np.array([period.get(n, DECISION_STEPS) // tick for n in which])
    return Plan(method=method, route=np.array([r for _, r in rows]), fixed=fixed,
                selector=np.array([names.index(n) if n else -1 for n in which]), expert=expert,
                every=every, selectors=names, tick=tick)


@struct.dataclass
class Walk:
    """The robots of a rollout between chunks, [maps, R] each."""

    state: go1_env.State
    alive: jax.Array  # still walking: no fall, no time limit, on the map
    fell: jax.Array
    by_type: jax.Array  # [maps, R, types]: metres walked along +x on each terrain type
    choice: jax.Array  # [maps, R] tier index of the command of the last decision
    ticks: jax.Array  # [] ticks so far


def make_rollout(env: go1_env.Go1Env, plan: Plan, chunk_ticks: int,
                 command_rule: Optional[Callable] = None,
                 engine: Optional[MujocoEngine] = None, start_speed: float = 0.0):
    """(start, chunk): start(params, noise_seed) -> Walk places the robots (at the centre of
    their route's tile of the first column facing +x, the trunk moving at start_speed m/s),
    their observation noise drawn from noise_seed; chunk(params, experts, sels, walk) -> (walk,
    trace) runs `chunk_ticks` ticks of plan.tick policy steps. Both compile once and serve every
    map set of the env's shapes and every noise seed.

    sels: {name: SelectorNet} of each of plan.selectors. command_rule(params, state) -> [maps, R]
    tier index, optional: where it is >= 0 it replaces the robot's command at each decision
    (`scripts/rule_commands.py` drives robots by tile class). engine: None = MJX, the whole
    chunk one compiled function; a MujocoEngine = plain MuJoCo, a host loop over the policy
    steps. Both run the same decisions (`decide`), the dual layer's hand-over and actions
    (`dual_layer_action`) and bookkeeping (`record`)."""
    fixed, sel, exp, every = (jnp.asarray(x) for x in (plan.fixed, plan.selector, plan.expert,
                                                       plan.every))

    def choose(sels, p, state):  # one map: p its EnvParams, state [R] -> [R] tier index
        choice = fixed
        for code, name in enumerate(plan.selectors):
            choice = jnp.where(sel == code, greedy_command(env, sels[name], p, state), choice)
        return choice

    def init(params, noise_seed):
        def one(p, route, key):
            return env.reset_to(p, key, jnp.array([0, route]), 0.0, 0.0, v0=start_speed)
        # the only randomness is the observation noise: robot (map, route) gets the same key under
        # every method, so that the methods meet the same noise as long as their states agree
        base = jax.random.PRNGKey(noise_seed)
        n_maps = params.heights.shape[0]
        routes = jnp.asarray(plan.route)
        key_of = lambda m, r: jax.random.fold_in(jax.random.fold_in(base, m), r)  # noqa: E731
        keys = jax.vmap(lambda m: jax.vmap(lambda r: key_of(m, r))(routes))(jnp.arange(n_maps))
        return jax.vmap(lambda p, k: jax.vmap(one, (None, 0, 0))(p, routes, k))(params, keys)

    type_under = over_maps(env.tile_type_under, (None, 0))

    def decide(params, sels, walk: Walk) -> tuple[Walk, jax.Array, jax.Array]:
        """A tick's decisions: the robots whose decision is due ([R]) take a command (fixed, the
        selector's or the rule's), the others keep theirs (walk.choice). Returns the walk, the
        expert that runs each robot until the next tick ([maps, R] tier index) and who is due."""
        choice = jax.vmap(partial(choose, sels))(params, walk.state)  # [M, R]
        if command_rule is not None:
            ruled = command_rule(params, walk.state)
            choice = jnp.where(ruled >= 0, ruled, choice)
        due = walk.ticks % every == 0
        choice = jnp.where(due, choice, walk.choice)
        walk = walk.replace(choice=choice, ticks=walk.ticks + 1)
        return walk, jnp.where(exp >= 0, exp, choice), due

    def record(params, walk: Walk, new: go1_env.State) -> tuple[Walk, dict]:
        """The bookkeeping of one policy step from walk.state to `new`: metres walked on each
        terrain type, falls, who still walks, and the step's trace."""
        alive = walk.alive
        before = walk.state.data.qpos[..., :2]
        kind = type_under(params, before)
        dx = jnp.where(alive, new.data.qpos[..., 0] - before[..., 0], 0.0)
        by_type = walk.by_type + jax.nn.one_hot(kind, len(TERRAIN_TYPES)) * dx[..., None]
        fell = walk.fell | (alive & new.terminated)
        alive = alive & ~(new.terminated | new.truncated)
        trace = {"qpos": new.data.qpos, "command": new.command[..., 0],
                 "speed": new.metrics["speed/forward"], "alive": alive, "fell": fell}
        return walk.replace(state=new, alive=alive, fell=fell, by_type=by_type), trace

    if engine is None:
        # the maps of a batch, each its robots' dual-layer step: (params, experts, state, command,
        # expert, decide)
        step = jax.vmap(partial(dual_layer_step, env), (0, None, 0, 0, 0, None))

        @jax.jit
        def chunk(params, experts, sels, walk: Walk):
            def tick(walk: Walk, _):
                walk, which, due = decide(params, sels, walk)

                def policy_step(walk: Walk, t):
                    new = step(params, experts, walk.state, walk.choice, which, due & (t == 0))
                    return record(params, walk, new)

                return jax.lax.scan(policy_step, walk, jnp.arange(plan.tick))

            walk, trace = jax.lax.scan(tick, walk, None, length=chunk_ticks)
            # [steps, M, R, ...]
            return walk, jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)
    else:
        # (experts, state, command, expert, decide) -> (state, action), every map
        act = jax.jit(jax.vmap(partial(dual_layer_action, env), (None, 0, 0, 0, None)))
        decide_jit, record_jit = jax.jit(decide), jax.jit(record)

        def chunk(params, experts, sels, walk: Walk):
            traces = []
            for _ in range(chunk_ticks):
                walk, which, due = decide_jit(params, sels, walk)
                for t in range(plan.tick):
                    state, action = act(experts, walk.state, walk.choice, which,
                                        jnp.logical_and(due, t == 0))
                    walk, trace = record_jit(params, walk, engine.step(params, state, action))
                    traces.append(jax.device_get(trace))
            return walk, {k: np.stack([t[k] for t in traces]) for k in traces[0]}

    @jax.jit
    def first_walk(params, noise_seed) -> Walk:
        # compiled whole: every array comes out committed to the device, as chunk's outputs do;
        # a new mix of committed and uncommitted arguments would make chunk compile again
        state = init(params, noise_seed)
        m, r = state.obs.shape[0], plan.route.size
        return Walk(state=state, alive=jnp.ones((m, r), bool), fell=jnp.zeros((m, r), bool),
                    by_type=jnp.zeros((m, r, len(TERRAIN_TYPES))),
                    choice=jnp.zeros((m, r), jnp.int32), ticks=jnp.zeros((), jnp.int32))

    def start(params, noise_seed: int) -> Walk:
        if engine is not None:
            engine.reset()
        return first_walk(params, jnp.asarray(noise_seed, jnp.int32))

    return start, chunk


def run_rollout(env, plan: Plan, params, experts: Experts, sels: dict, chunks: int,
                noise_seeds: Sequence[int] = (0,), command_rule: Optional[Callable] = None,
                engine: Optional[MujocoEngine] = None,
                start_speed: float = 0.0) -> Iterator[tuple[Walk, dict]]:
    """All routes of `plan` for one episode per noise seed, in MJX or (engine) plain MuJoCo,
    compiled once for all seeds; each episode in `chunks` calls with progress between them.
    sels: {name: SelectorNet} of plan.selectors; command_rule, start_speed: as make_rollout's.
    Yields, seed after seed, the final Walk and the trace [T, maps, R, ...] on the host, with the
    spawn points' x as trace["start_x"] [maps, R]."""
    ticks = env.cfg.max_steps // plan.tick
    start, chunk = make_rollout(env, plan, ticks // chunks, command_rule, engine, start_speed)
    for i, noise_seed in enumerate(noise_seeds):
        walk = start(params, noise_seed)
        start_x = np.asarray(walk.state.data.qpos[..., 0])
        traces = []
        for c in range(chunks):
            t = time.time()
            walk, trace = chunk(params, experts, sels, walk)
            traces.append(jax.device_get(trace))
            done = (c + 1) * (ticks // chunks) * plan.tick * env.cfg.ctrl_dt
            print_progress(done, env.cfg.episode_length_s, time.time() - t, first=i == c == 0)
        trace = {k: np.concatenate([tr[k] for tr in traces]) for k in traces[0]}
        yield jax.device_get(walk), {**trace, "start_x": start_x}


def print_progress(done_s: float, total_s: float, wall_s: float, first: bool) -> None:
    """'  simulated 2.0 s of 10 s (3.1 s)': simulated time so far and the wall time of the part
    since the last line."""
    print(f"  simulated {done_s:4.1f} s of {total_s:g} s "
          f"({wall_s:.1f} s{' incl. compile' if first else ''})", flush=True)


# ----------------------------------------------------------------------------------------------
# The plain-MuJoCo engine
# ----------------------------------------------------------------------------------------------

MUJOCO_ITERATIONS = 100
"""Constraint-solver iterations of the plain-MuJoCo engine (MJX, as the experts trained: 1)."""
MUJOCO_LS_ITERATIONS = 50
"""Its line-search iterations (MJX: 5). With these the solver converges, as in a deployment
simulator (deploy/run_onnx.py uses the same): MuJoCo's C collider makes up to 6 contacts per
foot on a heightfield where MJX makes at most 4, and one iteration leaves the contact forces
depending on that set."""


def engine_info(engine: str, model: mujoco.MjModel) -> dict:
    """The physics of a run, for every table's header and json: the engine and its solver
    settings (model: the env's MuJoCo model, whose options MJX runs with)."""
    if engine == "mujoco":
        return {"engine": "mujoco", "physics": f"plain MuJoCo {mujoco.__version__} (mj_step)",
                "solver_iterations": MUJOCO_ITERATIONS, "ls_iterations": MUJOCO_LS_ITERATIONS}
    return {"engine": "mjx", "physics": f"MuJoCo MJX {mujoco.__version__} (impl jax)",
            "solver_iterations": int(model.opt.iterations),
            "ls_iterations": int(model.opt.ls_iterations)}


def physics_text(info: dict) -> str:
    """engine_info in words: '<physics>, 100 solver iterations, 50 line-search iterations'."""
    n, ls = info["solver_iterations"], info["ls_iterations"]
    return (f"{info['physics']}, {n} solver iteration{'s' * (n != 1)}, {ls} line-search "
            f"iteration{'s' * (ls != 1)}")


class MujocoEngine:
    """Plain MuJoCo in place of MJX for a batch of robots [maps, R]: `step` is Go1Env.step with
    mjx.step replaced by mujoco.mj_step, on go1.xml and each map's heightfield
    (`env.mj_model_for`) with a converged solver (MUJOCO_ITERATIONS). One MjData per robot.

    Everything but the physics and the contact test is the env's own JAX code, vmapped over maps
    and robots and jitted, run on host arrays: `motor_targets`, per 0.004 s substep
    `substep_torque` for all robots, then `mj_step` of every robot (`workers` threads over chunks
    of robots: mj_step releases the GIL), and `finish_step` with the MjData's qpos / qvel, the
    last substep's torques and the terrain contacts of MjData.contact. Each step first copies the
    State's qpos / qvel into the MjData, so resets and pushes of finish_step carry over. Domain
    randomisation would need an MjModel per robot, which is not built: the env must have
    randomize='off'."""

    def __init__(self, env: go1_env.Go1Env, terrains, robots: int,
                 workers: Optional[int] = None):
        if env.cfg.randomize != "off":
            raise EnvError("the plain-MuJoCo engine runs the nominal robot only (randomize "
                           f"'off'), not randomize '{env.cfg.randomize}': it has one MjModel per "
                           "map")
        self.env, self.robots = env, robots
        self.models = [env.mj_model_for(t) for t in terrains]
        for m in self.models:
            m.opt.iterations, m.opt.ls_iterations = MUJOCO_ITERATIONS, MUJOCO_LS_ITERATIONS
        self.datas = [mujoco.MjData(m) for m in self.models for _ in range(robots)]
        self.shape = (len(self.models), robots)
        n, threads = len(self.datas), min(workers or os.cpu_count() or 1, len(self.datas))
        edges = np.linspace(0, n, threads + 1).astype(int)
        self.chunks = list(zip(edges[:-1], edges[1:]))  # each thread's robots, flat index
        self.pool = ThreadPoolExecutor(len(self.chunks))  # one pool for every step
        hfield = env.mj_model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD
        self.ground = int(np.flatnonzero(hfield)[0])  # the terrain geom
        self.ngeom = env.mj_model.ngeom
        self.targets = jax.jit(over_maps(env.motor_targets, (0,)))
        self.torque = jax.jit(over_maps(env.substep_torque, (0, 0, None, 0, 0),
                                        (0, 0, None, 0, 0)))
        self.finish = jax.jit(over_maps(self.finish_one, (None, 0, 0, 0, 0, 0, 0)))

    def reset(self) -> None:
        """Every MjData as new (no solver warm start from an earlier episode)."""
        for model, data in zip((m for m in self.models for _ in range(self.robots)), self.datas):
            mujoco.mj_resetData(model, data)

    def finish_one(self, params, state, action, qpos, qvel, tau, touching):
        """finish_step of one robot from MuJoCo's physics state: qpos, qvel after the step, tau
        the torques of its last substep, touching [ngeom] the geoms that touch the terrain."""
        data = state.data.replace(qpos=qpos, qvel=qvel, ctrl=tau)
        return self.env.finish_step(params, state, action, data, self.env.contact_groups(touching))

    def touching(self, data: mujoco.MjData) -> np.ndarray:
        """[ngeom] bool: the geoms in contact with the terrain (penetration < 0), as
        Go1Env.touching_geoms reads MJX's contacts."""
        con = data.contact
        pairs = con.geom[con.dist < 0.0]
        pairs = pairs[(pairs == self.ground).any(axis=1)]
        out = np.zeros(self.ngeom, bool)
        out[np.where(pairs[:, 0] == self.ground, pairs[:, 1], pairs[:, 0])] = True
        return out

    def advance(self, lo: int, hi: int, tau, qpos, qvel, load: bool, touching) -> None:
        """One physics substep of robots lo..hi-1 (flat index; qpos, qvel [N, ...] read and
        written in place): with load, first the State's qpos / qvel into their MjData; with
        touching [N, ngeom], the terrain contacts of this substep."""
        for n in range(lo, hi):
            model, data = self.models[n // self.robots], self.datas[n]
            if load:
                data.qpos[:], data.qvel[:] = qpos[n], qvel[n]
            data.ctrl[:] = tau[n]
            mujoco.mj_step(model, data)
            qpos[n], qvel[n] = data.qpos, data.qvel
            if touching is not None:
                touching[n] = self.touching(data)

    def step(self, params, state: go1_env.State, action) -> go1_env.State:
        """Go1Env.step of every robot (params: the maps' stacked EnvParams; state, action [maps,
        R, ...]) in plain MuJoCo."""
        action, target = self.targets(action)
        qpos = np.array(state.data.qpos, np.float64)  # [maps, R, nq], as finish_step left them
        qvel = np.array(state.data.qvel, np.float64)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  (views: written in place)
        touching = np.zeros(self.shape + (self.ngeom,), bool)
        steps = self.env.cfg.n_substeps
        for i in range(steps):
            tau = np.asarray(self.torque(state, target, np.int32(i), qpos.astype(np.float32),
                                         qvel.astype(np.float32)), np.float64)
            contacts = flat(touching) if i == steps - 1 else None
            jobs = [self.pool.submit(self.advance, lo, hi, flat(tau), flat(qpos), flat(qvel),
                                     i == 0, contacts) for lo, hi in self.chunks]
            for job in jobs:
                job.result()
        return self.finish(params, state, action, qpos.astype(np.float32),
                           qvel.astype(np.float32), tau.astype(np.float32), touching)


# ----------------------------------------------------------------------------------------------
# Statistics of the routes (numpy)
# ----------------------------------------------------------------------------------------------

def route_distance(start_x, x, alive) -> np.ndarray:
    """Displacement along the initial heading (+x), frozen at the step a robot's episode ended.

    start_x [...]; x, alive [T, ...] after each step; alive[t] False from the step of a fall on."""
    return np.take_along_axis(x, last_step(alive)[None], axis=0)[0] - start_x


def last_step(alive) -> np.ndarray:
    """[...]: the step each episode ended in (the first one after which the robot was no longer
    alive), or the last step for a robot that walked all of them. alive [T, ...] after each
    step."""
    return np.where(alive.all(axis=0), alive.shape[0] - 1, np.argmin(alive, axis=0))


def fall_tiles(terrains, xy, alive, fell, dt: float) -> dict:
    """Where each robot fell, [maps, R] each: "kind" and "row" (tier index) of the tile, -1 where
    it did not fall or fell off the tile grid; the tile's "difficulty" and the robot's "x_in_tile"
    (m past the tile's near edge along +x), NaN there; "time_s" of the fall. xy [T, maps, R, 2]
    and alive [T, maps, R] after each step of dt seconds (as in route_distance), fell [maps, R]."""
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


def walking_steps(alive) -> np.ndarray:
    """[T, ...]: whether the robot took step t (it was still walking before it). alive [T, ...]
    after each step."""
    return np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)


def command_use(command, alive) -> tuple[np.ndarray, np.ndarray]:
    """Mean commanded speed of each robot over the steps it walked, [...], and the share of those
    steps at each tier speed, [..., 4]. command, alive [T, ...]: the command of step t, and
    whether the robot was still walking after step t."""
    walking = walking_steps(alive)
    n = np.maximum(walking.sum(axis=0), 1)
    mean = (command * walking).sum(axis=0) / n
    share = np.stack([((np.abs(command - s) < 1e-3) & walking).sum(axis=0) / n for s in TIERS],
                     axis=-1)
    return mean, share


def tiles_entered(terrains, xy, alive) -> np.ndarray:
    """[maps, R, types, tiers]: how many distinct tiles of each type and Table 2 row each robot
    stood on before its episode ended (the step of a fall included). xy [T, maps, R, 2] and alive
    [T, maps, R] after each step, as in fall_tiles."""
    walked = walking_steps(alive)
    _, n_maps, n_robots = alive.shape
    out = np.zeros((n_maps, n_robots, len(TERRAIN_TYPES), len(TIERS)), np.int32)
    for k, t in enumerate(terrains):
        i, j, inside = terrain_lib.tile_of(xy[:, k], t.tile_size, t.tile_types.shape, np)  # [T, R]
        on = walked[:, k] & inside
        for r in range(n_robots):
            for a, b in set(zip(i[on[:, r], r].tolist(), j[on[:, r], r].tolist())):
                out[k, r, t.tile_types[a, b], t.tile_tiers[a, b]] += 1
    return out


def falls_by_tile(kind, row, entered) -> dict:
    """{"<type>, <speed> m/s row": {"falls", "entered"}} for every tile class the robots entered:
    falls on such tiles (fall_tiles' kind, row) and tiles of it entered (tiles_entered's
    counts)."""
    totals = entered.reshape(-1, len(TERRAIN_TYPES), len(TIERS)).sum(axis=0)
    out = {}
    for k, r in zip(*np.nonzero(totals)):
        out[tile_class(k, r)] = {"falls": int(((kind == k) & (row == r)).sum()),
                                 "entered": int(totals[k, r])}
    return dict(sorted(out.items()))


def tile_class(kind: int, row: int) -> str:
    return f"{TERRAIN_TYPES[kind]}, {TIERS[row]} m/s row"


def fall_list(falls: dict, seeds, routes) -> list[dict]:
    """One record per fall on the tile grid; falls: fall_tiles' arrays of one method, [maps, R]."""
    out = []
    for k, r in zip(*np.nonzero(falls["kind"] >= 0)):
        out.append({"map_seed": int(seeds[k]), "route": int(routes[r]),
                    "tile": tile_class(falls["kind"][k, r], falls["row"][k, r]),
                    "difficulty": round(float(falls["difficulty"][k, r]), 3),
                    "x_in_tile_m": round(float(falls["x_in_tile"][k, r]), 2),
                    "time_s": round(float(falls["time_s"][k, r]), 2)})
    return out


def summarise(plan: Plan, dist, fell, by_type, command, alive, falls: dict, entered, seeds,
              descriptions: dict) -> dict:
    """Per-method statistics; dist etc. are [maps, R] and command, alive [T, maps, R];
    falls = fall_tiles(...), entered = tiles_entered(...); descriptions {method: text}."""
    out = {}
    mean_cmd, share = command_use(command, alive)
    # off the tile grid: the flat border
    fall_type = np.where(falls["kind"] >= 0, falls["kind"], terrain_lib.FLAT)
    for m in sorted(set(plan.method.tolist())):
        cols = plan.method == m
        per_map = dist[:, cols].mean(axis=1)  # mean over the routes of each map
        routes = dist[:, cols].ravel()
        types = {}
        for k, name in enumerate(TERRAIN_TYPES):
            types[name] = {"distance_per_route": float(by_type[:, cols, k].mean()),
                           "falls": int((fell[:, cols] & (fall_type[:, cols] == k)).sum())}
        out[m] = {
            "method": m, "description": descriptions[m], "paper_m": PAPER_TABLE4.get(m),
            "mean_m": float(per_map.mean()), "std_over_maps_m": float(per_map.std()),
            "std_over_routes_m": float(routes.std()), "routes": int(routes.size),
            "falls": int(fell[:, cols].sum()), "per_map_m": per_map.tolist(), "per_type": types,
            "falls_by_tile": falls_by_tile(falls["kind"][:, cols], falls["row"][:, cols],
                                           entered[:, cols]),
            "fall_list": fall_list({k: v[:, cols] for k, v in falls.items()}, seeds,
                                   plan.route[cols]),
            "mean_command_mps": float(mean_cmd[:, cols].mean()),
            "command_share": {str(t): float(v)
                              for t, v in zip(TIERS, share[:, cols].mean(axis=(0, 1)))},
        }
    return out


def merge_seeds(per_seed: list[dict], noise_seeds: Sequence[int]) -> dict:
    """One `summarise` result per method from those of several noise seeds (per_seed[i] of
    noise_seeds[i], the same maps and routes): distances averaged (per map over the seeds, so
    that std_over_maps_m is the maps' spread), falls and tiles counted over every episode, each
    fall listed with its noise seed, and the seeds' own means in per_seed_m."""
    out = {}
    for m, first in per_seed[0].items():
        rs = [runs[m] for runs in per_seed]
        per_map = np.mean([r["per_map_m"] for r in rs], axis=0)
        tiles = {k: {"falls": sum(r["falls_by_tile"].get(k, {}).get("falls", 0) for r in rs),
                     "entered": sum(r["falls_by_tile"].get(k, {}).get("entered", 0) for r in rs)}
                 for k in sorted({k for r in rs for k in r["falls_by_tile"]})}
        out[m] = {
            **first, "mean_m": float(per_map.mean()), "std_over_maps_m": float(per_map.std()),
            # each seed's routes have the same mean, so the pooled spread is this root mean square
            "std_over_routes_m": float(np.sqrt(np.mean([r["std_over_routes_m"] ** 2 for r in rs])
                                               + np.var([r["mean_m"] for r in rs]))),
            "routes": sum(r["routes"] for r in rs), "falls": sum(r["falls"] for r in rs),
            "per_map_m": per_map.tolist(), "per_seed_m": [r["mean_m"] for r in rs],
            "per_type": {t: {"distance_per_route": float(np.mean(
                [r["per_type"][t]["distance_per_route"] for r in rs])),
                "falls": sum(r["per_type"][t]["falls"] for r in rs)} for t in first["per_type"]},
            "falls_by_tile": tiles,
            "fall_list": [{"noise_seed": int(s), **f} for s, r in zip(noise_seeds, rs)
                          for f in r["fall_list"]],
            "mean_command_mps": float(np.mean([r["mean_command_mps"] for r in rs])),
            "command_share": {t: float(np.mean([r["command_share"][t] for r in rs]))
                              for t in first["command_share"]},
        }
    return out


def paired_lead(dist, base) -> tuple[float, float, int]:
    """Mean and standard error of the lead of `dist` over `base`, [seeds, maps, routes] each,
    over (map, seed) pairs (each pair's mean over its routes), and the number of pairs."""
    d = (np.asarray(dist) - np.asarray(base)).mean(axis=-1).ravel()
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    return float(d.mean()), se, int(d.size)


def paired_verdict(lead: float, se: float) -> str:
    """'ahead' where the lead's mean minus two standard errors is above 0, 'behind' where its
    mean plus two is below 0, else 'no order' (within two standard errors of 0, or one pair)."""
    if not np.isfinite(se):
        return "no order"
    return "ahead" if lead - 2 * se > 0 else "behind" if lead + 2 * se < 0 else "no order"


def command_by_type(plan: Plan, methods, terrains, xy, command, alive) -> dict:
    """{method: [types, tiers] walking steps}: how long each method's robots were commanded each
    speed on each terrain type (the tile under the trunk; off the grid: flat). xy [T, maps, R,
    2], command and alive [T, maps, R] after each step, as in route_distance."""
    walking = walking_steps(alive)
    tier = np.argmin(np.abs(command[..., None] - np.asarray(TIERS)), axis=-1)  # [T, maps, R]
    out = {m: np.zeros((len(TERRAIN_TYPES), len(TIERS)), np.int64) for m in methods}
    for k, t in enumerate(terrains):
        i, j, inside = terrain_lib.tile_of(xy[:, k], t.tile_size, t.tile_types.shape, np)
        kind = np.where(inside, t.tile_types[np.clip(i, 0, t.tile_types.shape[0] - 1),
                                             np.clip(j, 0, t.tile_types.shape[1] - 1)],
                        terrain_lib.FLAT)  # [T, R]
        for m in methods:
            cols = plan.method == m
            on = walking[:, k][:, cols]
            np.add.at(out[m], (kind[:, cols][on], tier[:, k][:, cols][on]), 1)
    return out


def command_table(counts: np.ndarray) -> list[str]:
    """Markdown rows of command_by_type's counts of one method: per terrain type the share of
    walking time at each commanded speed and the mean command."""
    rows = []
    for k, name in enumerate(TERRAIN_TYPES):
        total = counts[k].sum()
        if total:
            share = counts[k] / total
            rows.append(f"| {name if name != 'flat' else 'flat border'} | " + " | ".join(
                f"{v:.0%}" for v in share) + f" | {np.dot(share, TIERS):.2f} |")
    return rows


def difficulty_text(difficulty) -> str:
    lo, hi = difficulty
    return (f", every tile at difficulty {lo:g}" if lo == hi
            else f", tile difficulty uniform in [{lo:g}, {hi:g}]")


def md_head(*cells: str) -> list[str]:
    """A markdown table's header line and its separator, one '---' per cell."""
    return ["| " + " | ".join(cells) + " |", "|" + "---|" * len(cells)]


def draw_tiles(ax, terrain: terrain_lib.Terrain, route: int, x0: float, far: float,
               label_y: float) -> None:
    """Shade the tiles along `route` (a row of the grid) from distance 0 to `far` (m past the
    start x0) on a matplotlib axis, coloured by terrain type, each labelled with its type and
    Table 2 row at label_y."""
    size = terrain.tile_size
    for col in range(terrain.tile_types.shape[0]):
        lo, hi = max(col * size - x0, 0.0), min((col + 1) * size - x0, far)
        if lo >= hi:
            continue
        kind, row = terrain.tile_types[col, route], terrain.tile_tiers[col, route]
        ax.axvspan(lo, hi, color=f"C{kind}", alpha=0.12, lw=0)
        ax.text((lo + hi) / 2, label_y, f"{TERRAIN_TYPES[kind]}, {TIERS[row]} m/s row",
                ha="center", va="bottom", fontsize=8)


# ----------------------------------------------------------------------------------------------
# The policies of a set of methods, their routes, the provenance of a result
# ----------------------------------------------------------------------------------------------

def selector_source(name: str, selector_four: str = SELECTOR_FOUR,
                    selector_single: str = SELECTOR_SINGLE,
                    selector_dir: str = SELECTOR_DIR) -> tuple[str, tuple[float, ...], str]:
    """(path, the experts it drives, the command that trains it) of selector `name`: "four",
    "single" or a variant's folder name in selector_dir."""
    if name == "single":
        return (selector_single, (METHOD5_EXPERT,),
                f"python ddqn_speed.py --experts single --expert-speed {METHOD5_EXPERT}")
    if name == "four":
        return selector_four, TIERS, "python ddqn_speed.py"
    flags = SELECTOR_VARIANTS.get(name)
    make = "python ddqn_speed.py " + (shlex.join(flags) if flags else "<its flags>")
    return str(Path(selector_dir, name, "selector.msgpack")), TIERS, make


def installed_variants(selector_dir: str | Path = SELECTOR_DIR) -> tuple[str, ...]:
    """The names of SELECTOR_VARIANTS, in its order, that have a selector.msgpack in
    <selector_dir>/<name>/ (what scripts/make_results.sh passes as --variants)."""
    return tuple(n for n in SELECTOR_VARIANTS
                 if Path(selector_dir, n, "selector.msgpack").is_file())


@dataclass
class Policies:
    """The experts and the selectors of a run, loaded and checked."""

    experts: Experts
    sels: dict[str, SelectorNet]
    variants: tuple[str, ...]  # the selectors of methods 7, 8, ...
    checkpoints: dict  # {"expert 0.5" | "selector four" ...: sha256}
    same_experts: dict  # {selector: trained over these very expert files}
    trained_by: dict  # {selector: the command of its first training run}


def load_policies(methods: Sequence[int], expert_dir: str = EXPERT_DIR,
                  selector_four: str = SELECTOR_FOUR, selector_single: str = SELECTOR_SINGLE,
                  selector_dir: str = SELECTOR_DIR, variants: Sequence[str] = ()) -> Policies:
    """The four experts of expert_dir and the selectors `methods` need (methods 7, 8, ...: the
    `variants` in selector_dir), with one-line errors for missing or wrong files."""
    experts, files = load_experts(expert_dir, TIERS)
    pol = Policies(experts=experts, sels={}, variants=tuple(variants),
                   checkpoints={f"expert {f['speed']}": f["sha256"] for f in files},
                   same_experts={}, trained_by={})
    for name in dict.fromkeys(n for m in methods if (n := method_selector(m, variants))):
        path, speeds, make = selector_source(name, selector_four, selector_single, selector_dir)
        s = checked_selector(path, speeds, f"{make} --out-dir {Path(path).parent}")
        pol.sels[name] = s.net
        pol.checkpoints[f"selector {name}"] = file_sha256(path)
        pol.same_experts[name] = same_experts(s.trained_over, files)
        pol.trained_by[name] = s.meta["runs"][0]["command"]
    for name, same in pol.same_experts.items():
        if not same:
            print(f"note: the '{name}' selector was trained over other expert files than those in "
                  f"{expert_dir} (sha256 differ); it drives these experts as they are")
    return pol


def run_methods(pol: Policies, methods: Sequence[int], noise_seeds: Sequence[int], difficulty,
                seeds: Sequence[int], episodes: int, noise_level: float = 1.0,
                engine: str = "mjx", workers: Optional[int] = None,
                chunks: int = 5) -> Iterator[dict]:
    """One episode of every route (`episodes` per map) of `methods` on the evaluation maps of
    `seeds` per noise seed (the maps, the engine and the compiled rollout built once),
    summarised; yields per seed {"results" (per method, `summarise`), "plan", "walk", "trace",
    "dist", "terrains", "cfg", "physics", "threads"}."""
    cfg = eval_env_config(noise_level, difficulty)
    env, params, terrains = stacked_maps(cfg, seeds)
    plan = make_plan(methods, episodes, pol.variants,
                     {n: s.decision_steps for n, s in pol.sels.items()})
    sim = MujocoEngine(env, terrains, plan.route.size, workers) if engine == "mujoco" else None
    physics = engine_info(engine, env.mj_model)
    threads = len(sim.chunks) if sim is not None else None
    rollouts = run_rollout(env, plan, params, pol.experts, pol.sels, chunks, noise_seeds,
                           engine=sim)
    for noise_seed in noise_seeds:
        print(f"methods {list(methods)} x {len(seeds)} maps x {episodes} routes"
              f" = {plan.route.size * len(seeds)} robots, noise seed {noise_seed}"
              f"{difficulty_text(difficulty)}, {jax.devices()[0].platform}; "
              + physics_text(physics) + (f", {threads} threads" if sim is not None else ""),
              flush=True)
        walk, trace = next(rollouts)  # the seed's episode runs here
        fell = walk.fell
        dist = route_distance(trace["start_x"], trace["qpos"][..., 0], trace["alive"])
        xy, walking = trace["qpos"][..., :2], trace["alive"]
        results = summarise(plan, dist, fell, walk.by_type, trace["command"], walking,
                            fall_tiles(terrains, xy, walking, fell, cfg.ctrl_dt),
                            tiles_entered(terrains, xy, walking), seeds,
                            {m: method_description(m, pol.variants) for m in methods})
        yield {"results": results, "plan": plan, "walk": walk, "trace": trace, "dist": dist,
               "terrains": terrains, "cfg": cfg, "physics": physics, "threads": threads}


def run_meta(pol: Policies, methods, physics: dict, threads, t0: float, seeds: Sequence[int],
             episodes: int, noise_level: float, command: str) -> dict:
    """The provenance of a result of run_methods: its maps, routes, methods, noise, physics,
    device, the sha256 of every policy file, the selectors' training commands, the command that
    made it (`command`), the commit, the date and the wall time since t0."""
    meta = {"seeds": list(seeds), "maps": len(seeds), "routes_per_map": episodes,
            "methods": list(methods), "variants": list(pol.variants),
            "noise_level": noise_level, "engine": physics,
            "device": jax.devices()[0].device_kind, "machine": machine(),
            "checkpoints": pol.checkpoints,
            "selector_trained_over_these_experts": pol.same_experts,
            "selectors_trained_by": pol.trained_by, "command": command,
            "commit": git_commit(), "date": datetime.date.today().isoformat(),
            "wall_time_s": round(time.time() - t0, 1)}
    if threads is not None:  # the wall time's threads
        meta["threads"] = threads
    return meta


# ----------------------------------------------------------------------------------------------
# Tile-class speed rules: what slowing down on some terrain could gain with these experts
# ----------------------------------------------------------------------------------------------

RULE_COLUMNS = [TERRAIN_TYPES[terrain_lib.FLAT]] + [
    tile_class(k, r) for k in terrain_lib.PAPER_TYPES for r in range(len(TIERS))]
"""What a rule sees: the flat border, or a tile class (its type x the Table 2 row it came from)."""
_HARD_ROWS = (TIERS.index(0.5), TIERS.index(1.5))  # the rows where the 3.5 m/s expert falls most
_PYRAMIDS_STONES = (terrain_lib.CONCAVE, terrain_lib.CONVEX, terrain_lib.STEPPING)


def _rule(tier, flat: int = TIERS.index(3.5)) -> dict:
    """A rule's tier index per column: tier(type, row index) on each tile class, `flat` on the
    border."""
    return {RULE_COLUMNS[0]: flat, **{tile_class(k, r): int(tier(k, r))
                                      for k in terrain_lib.PAPER_TYPES for r in range(len(TIERS))}}


RULE_METHOD5 = "the 2.5 m/s expert commanded 3.5 m/s everywhere (method 5's expert, no selector)"
RULES = {
    "3.5 m/s everywhere (method 4's commands)": _rule(lambda k, r: 3),
    RULE_METHOD5: _rule(lambda k, r: 3),
    "2.5 m/s on stepping stones": _rule(lambda k, r: 2 if k == terrain_lib.STEPPING else 3),
    "1.5 m/s on stepping stones": _rule(lambda k, r: 1 if k == terrain_lib.STEPPING else 3),
    "1.5 m/s on the 0.5 m/s row's stepping stones only":
        _rule(lambda k, r: 1 if (k, r) == (terrain_lib.STEPPING, 0) else 3),
    "2.5 m/s on stepping stones and pyramids":
        _rule(lambda k, r: 2 if k in _PYRAMIDS_STONES else 3),
    "2.5 m/s on the 0.5 and 1.5 m/s rows' stepping stones and pyramids":
        _rule(lambda k, r: 2 if k in _PYRAMIDS_STONES and r in _HARD_ROWS else 3),
    "2.5 m/s on the 0.5 and 1.5 m/s rows' tiles": _rule(lambda k, r: 2 if r in _HARD_ROWS else 3),
    "each tile at its own Table 2 row's speed (the ground each expert trained on)":
        _rule(lambda k, r: r),
    "2.5 m/s everywhere (method 3's commands)": _rule(lambda k, r: 2, flat=2),
}
"""Speed rules: the tier index (into TIERS) of each rule column. Every 0.4 s a robot looks up the
column under it and `ahead` metres in front and takes the slower tier of the two; the tier's
expert drives it, as in method 6, except in RULE_ONE_EXPERT's rules. The rules see the map's tile
classes, which a selector does not: they bound what slowing down on a terrain could gain."""
RULE_ONE_EXPERT = {RULE_METHOD5: TIERS.index(METHOD5_EXPERT)}
"""Rules whose robots keep one expert whatever the command, as method 5 does."""


def uniform_rule(name: str) -> bool:
    """A rule of one tier everywhere, with that tier's expert: a fixed command."""
    return name not in RULE_ONE_EXPERT and len(set(RULES[name].values())) == 1


def rule_columns(env, terrains):
    """column_under(params, xy [maps, R, 2]) -> [maps, R]: the rule column (RULE_COLUMNS) of the
    tile under each point of map k = terrains[k]: its tile class; the border counts as flat. It
    is Go1Env.tile_type_under on a copy of the params whose tile types are these columns."""
    kinds = np.stack([t.tile_types for t in terrains])  # [maps, tx, ty]
    rows = np.stack([t.tile_tiers for t in terrains])
    index = {(k, r): RULE_COLUMNS.index(tile_class(k, r))
             for k in terrain_lib.PAPER_TYPES for r in range(len(TIERS))}
    columns = np.vectorize(lambda k, r: index.get((k, r), 0))(kinds, rows)  # 0: flat
    type_under = over_maps(env.tile_type_under, (None, 0))
    return lambda params, xy: type_under(params.replace(tile_types=jnp.asarray(columns)), xy)


def run_rules(experts: Experts, seeds: Sequence[int], episodes: int, noise_seeds: Sequence[int],
              ahead: float = 0.5, noise_level: float = 1.0, difficulty=(0.0, 1.0),
              engine: str = "mjx", workers: Optional[int] = None,
              chunks: int = 5) -> Iterator[dict]:
    """Each of RULES drives the four experts over Table 4's routes (`episodes` per map of
    `seeds`), one episode per noise seed, with Table 4's maps, noise, rollout and distance;
    yields per seed {rule: {"dist" [maps, routes], "falls"}}."""
    cfg = eval_env_config(noise_level, difficulty)
    env, params, terrains = stacked_maps(cfg, seeds)
    rule = np.repeat(np.arange(len(RULES)), episodes)  # one robot per (rule, route)
    plan = Plan(method=rule, route=np.tile(np.arange(episodes), len(RULES)),
                fixed=np.full(rule.size, -1), selector=np.full(rule.size, -1),
                expert=np.array([RULE_ONE_EXPERT.get(name, -1) for name in RULES])[rule],
                every=np.ones_like(rule))
    table = jnp.asarray([[r[name] for name in RULE_COLUMNS] for r in RULES.values()])
    column_under = rule_columns(env, terrains)

    def command_rule(params, state):
        xy = state.data.qpos[..., :2]
        here = column_under(params, xy)
        there = column_under(params, xy + jnp.array([ahead, 0.0]))
        return jnp.minimum(table[rule, here], table[rule, there])  # the slower tier of the two

    sim = MujocoEngine(env, terrains, plan.route.size, workers) if engine == "mujoco" else None
    print(f"{len(RULES)} rules x {len(seeds)} maps x {episodes} routes, noise seeds "
          f"{', '.join(map(str, noise_seeds))}{difficulty_text(difficulty)}, "
          f"{jax.devices()[0].platform}; {physics_text(engine_info(engine, env.mj_model))}",
          flush=True)
    for walk, trace in run_rollout(env, plan, params, experts, {}, chunks, noise_seeds,
                                   command_rule, sim):
        dist = route_distance(trace["start_x"], trace["qpos"][..., 0], trace["alive"])
        yield {name: {"dist": dist[:, rule == i], "falls": int(walk.fell[:, rule == i].sum())}
               for i, name in enumerate(RULES)}


def rule_bound(runs: list[dict]) -> dict:
    """Every rule's statistics and the bound, from run_rules' seeds, paired over (map, noise
    seed): {"rules": {rule: {"mean_m", "std_over_maps_m", "falls", "routes", "lead_m",
    "lead_se_m", "pairs"}} (lead over the first rule, 3.5 m/s everywhere), and the furthest rule
    whose tier changes with the terrain against the furthest fixed command (`uniform_rule`):
    "best", "best_fixed", "lead_m", "se_m", "pairs", "verdict"."""
    dist = {name: np.stack([r[name]["dist"] for r in runs]) for name in RULES}  # [seeds, maps, R]
    fast = dist[next(iter(RULES))]
    rules = {}
    for name, d in dist.items():
        lead, se, pairs = paired_lead(d, fast)
        rules[name] = {"mean_m": float(d.mean()), "std_over_maps_m": float(d.mean((0, 2)).std()),
                       "falls": sum(r[name]["falls"] for r in runs), "routes": int(d.size),
                       "lead_m": lead, "lead_se_m": se, "pairs": pairs}
    fixed = max((n for n in RULES if uniform_rule(n)), key=lambda n: rules[n]["mean_m"])
    best = max((n for n in RULES if len(set(RULES[n].values())) > 1),
               key=lambda n: rules[n]["mean_m"])
    lead, se, pairs = paired_lead(dist[best], dist[fixed])
    return {"rules": rules, "best": best, "best_fixed": fixed, "lead_m": lead, "se_m": se,
            "pairs": pairs, "verdict": paired_verdict(lead, se)}


def bound_text(bound: dict) -> str:
    """rule_bound's verdict as one sentence: the furthest tile-class rule against the furthest
    fixed command, paired."""
    rules = bound["rules"]
    return (f"the furthest tile-class rule, '{bound['best']}', walks "
            f"{rules[bound['best']]['mean_m']:.1f} m, the furthest fixed command, "
            f"'{bound['best_fixed']}', {rules[bound['best_fixed']]['mean_m']:.1f} m: "
            f"{bound['lead_m']:+.2f} +- {bound['se_m']:.2f} m over {bound['pairs']} (map, noise "
            f"seed) pairs, {bound['verdict']}.")


# ----------------------------------------------------------------------------------------------
# The ground of an expert's own report
# ----------------------------------------------------------------------------------------------

def env_config_from_dict(saved: dict) -> EnvConfig:
    """The EnvConfig of a saved (JSON) config, its nested dataclasses rebuilt."""
    kwargs = dict(saved)
    kwargs["terrain"] = TerrainConfig(**{k: tuple(v) if isinstance(v, list) else v
                                         for k, v in saved["terrain"].items()})
    if saved.get("rewards") is not None:
        kwargs["rewards"] = go1_env.RewardScales(**saved["rewards"])
    if saved.get("command_range") is not None:
        kwargs["command_range"] = tuple(saved["command_range"])
    unknown = sorted(set(kwargs) - {f.name for f in dataclasses.fields(EnvConfig)})
    if unknown:
        raise CheckpointError(f"the expert's saved env config has settings this code does not "
                              f"know: {', '.join(unknown)}")
    return EnvConfig(**kwargs)


def report_env_config(saved_env: dict, tier: float, layout: str, seed: int,
                      randomize: str = "off") -> EnvConfig:
    """The env of an expert's report: the expert's own training settings (its terrain_tier too),
    on `layout`, without noise, resets or curricula, every level open, the nominal robot unless
    `randomize` asks for another (EnvConfig.randomize)."""
    own = env_config_from_dict(saved_env)
    cfg = dataclasses.replace(own, tier=tier, noise_level=0.0, noise_level_min=None,
                              auto_reset=False, random_heading=False, curriculum=False,
                              command_curriculum=False, randomize=randomize,
                              # EnvConfig sets the train layout's Table 2 row
                              terrain=TerrainConfig(layout=layout, seed=seed))
    if layout == "train":
        cfg = dataclasses.replace(cfg, max_init_level=cfg.terrain.train_levels - 1)
    return cfg


def own_terrain_start(env: go1_env.Go1Env, params, key) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A start (tile, heading, command) for the own-terrain report: a random level, column and
    command as in training, but facing along the level's row of tiles towards its far end
    (backwards for a negative command), so that 10 s of walking stay on that level and on the
    map. With training's random headings a fast robot leaves the map within 10 s on a quarter."""
    tile, _, vx, _ = env.sample_start(params, key)
    row = params.tile_centers[tile[0]]  # [columns, 2]: the tiles of this level
    axis = (row[-1] - row[0]) / jnp.linalg.norm(row[-1] - row[0])
    near_start = jnp.dot(row[tile[1]] - row.mean(axis=0), axis) < 0
    walk = jnp.where(near_start, 1.0, -1.0) * jnp.where(vx < 0, -1.0, 1.0) * axis
    return tile, jnp.arctan2(walk[1], walk[0]), vx


def first_column_start(env: go1_env.Go1Env, params, key) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A start on a random tile of the grid's first column, facing +x, as Table 4's routes start:
    35 m (10 s at 3.5 m/s) ahead stay on the map."""
    k_start, k_row = jax.random.split(key)
    _, _, vx, _ = env.sample_start(params, k_start)
    row = jax.random.randint(k_row, (), 0, env.tiles_shape[1])
    tile = jnp.stack([jnp.zeros((), jnp.int32), row])
    return tile, jnp.zeros(()), vx


# ----------------------------------------------------------------------------------------------
# A selector's choices per terrain type
# ----------------------------------------------------------------------------------------------

def choice_report(choices: np.ndarray, out: Path, title: str) -> str:
    """choices.md (a table) and choices.png (stacked bars) of the chosen speeds per terrain type,
    choices [types, tiers] counts of decisions, into the folder `out`; returns the table."""
    plt = pyplot()
    lines = ["| terrain type | decisions | " + " | ".join(f"{s} m/s" for s in TIERS)
             + " | mean command (m/s) |", "|---|---|" + "---|" * len(TIERS) + "---|"]
    rows = []
    for k, name in enumerate(TERRAIN_TYPES):
        total = choices[k].sum()
        if total == 0:
            continue
        frac = choices[k] / total
        name = name if name != "flat" else "flat border"
        rows.append((name, frac))
        lines.append(f"| {name} | {int(total)} | " + " | ".join(f"{f:.1%}" for f in frac)
                     + f" | {np.dot(frac, TIERS):.2f} |")
    table = "\n".join(lines)
    (Path(out) / "choices.md").write_text(f"{title}\n\n{table}\n")
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    left = np.zeros(len(rows))
    colors = plt.cm.viridis(np.linspace(0.15, 0.9, len(TIERS)))
    for t, speed in enumerate(TIERS):
        vals = np.array([frac[t] for _, frac in rows])
        ax.barh([name for name, _ in rows], vals, left=left, color=colors[t], label=f"{speed} m/s")
        left += vals
    ax.set(xlabel="fraction of decisions", xlim=(0, 1))
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    ax.legend(ncol=4, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(Path(out) / "choices.png")
    plt.close(fig)
    return table
