"""Table 4 of the paper from the shipped experts and selectors, with its breakdown and Figures 4-5,
and the report of one expert.

    python evaluate.py                                   # Table 4 on 10 unseen maps x 7 routes
    python evaluate.py --expert assets/experts/3.5/policy.msgpack   # one expert's report
    python evaluate.py --ablation --variants look fast fall hard all   # against the fixed commands

The paper (Zhang et al., Appl. Sci. 14(19):8697, 2024, §3, Table 4) compares the distance the Go1
walks forward in 10 s under six control methods:
  1-4  a fixed 0.5 / 1.5 / 2.5 / 3.5 m/s command, each with its own expert;
  5    the 2.5 m/s expert, its command chosen every 0.4 s by a selector trained over it;
  6    the dual layer: the selector picks the command and the matching expert.
Every method walks the same routes: on each evaluation map (the 7x7 mixed layout, seeds
terrain.EVAL_SEEDS, disjoint from every training seed) a robot starts at the centre of each tile of
the grid's first column facing +x (10 s at 3.5 m/s stays on the map). Distance = displacement
along the initial heading; a fall stops the distance where the robot fell. All routes of all
methods run as one batch through one compiled rollout, in a few chunks so that progress shows.

An expert's report (`--expert`, and `--track-speed` for all four): speed tracking, knee range and
joint speeds on flat ground, falls on its own training terrain by curriculum level, falls after a
handover start (the trunk already moving at 3.5 m/s) and falls of the hardest randomised robot
('edges'), all with exact observations and the deterministic policy.

Selectors beyond the paper's (ddqn_speed.py's look-ahead scan, decision period and fall penalty)
join as methods 7, 8, ... with --variants, each a dual layer over the four experts. --ablation runs
the selectors and the fixed 1.5 / 2.5 / 3.5 m/s commands over several noise seeds at the default
and at full difficulty: each selector's lead over the fixed 3.5 m/s command, with its standard
error over (map, seed) pairs, its falls, its command per terrain type, and the command along one
route (commands.png).

Two physics engines run every number: MJX (`--engine mjx`, the default), the experts' training
physics with its single solver iteration, and plain MuJoCo (`--engine mujoco`, `MujocoEngine`):
`mujoco.mj_step` in C on the same model and maps with a converged solver, as a deployment
simulator runs it. Both share the control law, observation, rewards, ends and every statistic.

How it differs from the paper: 70 routes per method (10 maps x 7) instead of 10 runs; the robots
observe with the experts' training sensor noise; Figure 5 shows the table's own route where the two
methods part, not a step obstacle (docs/implementation.md, "Evaluation").

Outputs under --out (by default results/, and results/mujoco/ for the plain-MuJoCo engine):
table4.md, table4.json, table4.png (ours beside the paper), breakdown.md (distance and falls per
terrain type and per tile class), figure4.png (training curves from the log.csv files beside the
checkpoints), figure5.png (rendered frames when an offscreen OpenGL is available, and speed and
command along that route), speed_tracking.md/.json (--track-speed); ablation/ablation.md,
ablation.json and commands.png (--ablation). Each table's header and json name the engine and its
solver settings.

A run repeats bit for bit on one machine, on a GPU too: this module turns on XLA's deterministic
GPU ops (`--xla_gpu_deterministic_ops`, added to XLA_FLAGS before JAX starts, unless XLA_FLAGS
already sets it), which sum MJX's scatter-adds in a fixed order instead of with atomic additions.
They cost an evaluation no measurable time and cost training 38% of its env throughput
(docs/gpu.md), so the training scripts leave them off. A program that starts JAX before it
imports this module runs without them.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import os
import shlex
import subprocess
import sys
import tempfile
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, ClassVar, Iterator, Literal, Optional, Sequence

if "xla_gpu_deterministic_ops" not in os.environ.get("XLA_FLAGS", ""):  # before JAX starts
    os.environ["XLA_FLAGS"] = " ".join(filter(None, (os.environ.get("XLA_FLAGS"),
                                                     "--xla_gpu_deterministic_ops=true")))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from flax import struct  # noqa: E402

import ddqn_speed  # noqa: E402
import go1_env  # noqa: E402
import ppo_expert  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from go1_env import EnvConfig, EnvError  # noqa: E402
from terrain import TERRAIN_TYPES, TIERS, TerrainConfig, TerrainError  # noqa: E402

PAPER_TABLE4 = {1: 4.8, 2: 13.8, 3: 21.1, 4: 20.5, 5: 24.2, 6: 25.5}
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
HANDOVER_SPEED = TIERS[-1]
"""Start speed of the handover report (m/s): the selector hands over robots running this fast."""
CHECKPOINT_ERRORS = (ppo_expert.CheckpointError, ddqn_speed.CheckpointError, EnvError,
                     TerrainError)
"""Bad files or settings: reported as one line, never a traceback."""


@dataclass(frozen=True)
class Args:
    """Evaluate the shipped checkpoints: Table 4, its breakdown, Figures 4 and 5; or one expert."""

    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); 1000 and up, the seeds no training run uses."""
    methods: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    """Methods of Table 4 to run (1-6)."""
    episodes: int = 7
    """Routes per map: a robot starts on each of the first `episodes` tiles of the grid's first
    column."""
    out: Optional[str] = None
    """Folder for the tables and figures (made when they are written); None = results/ for the MJX
    engine, results/mujoco/ for the plain-MuJoCo one."""
    engine: Literal["mjx", "mujoco"] = "mjx"
    """Physics of every rollout (Table 4 and the expert report): 'mjx', the experts' training
    physics (1 solver iteration); 'mujoco', plain MuJoCo's mj_step with a converged solver (100
    iterations, 50 line-search iterations), as a deployment simulator runs it."""
    workers: Optional[int] = None
    """Threads that step the plain-MuJoCo engine's robots; None = one per CPU core."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/policy.msgpack for the four experts (and their log.csv for Figure 4)."""
    selector_four: str = "assets/selectors/four/selector.msgpack"
    """Selector over the four experts (method 6)."""
    selector_single: str = "assets/selectors/single/selector.msgpack"
    """Selector over the 2.5 m/s expert (method 5)."""
    variants: tuple[str, ...] = ()
    """More dual-layer rows, methods 7, 8, ...: the selectors <selector-dir>/<name>/selector.msgpack
    over the four experts (ddqn_speed.SELECTOR_VARIANTS names those scripts/train_all.sh trains,
    e.g. --variants look fast fall hard all)."""
    selector_dir: str = "assets/selectors"
    """Folder of the --variants selectors."""
    ablation: bool = False
    """Instead of Table 4: the selectors (method 6 and --variants) against the fixed commands
    (methods 2-4) over --ablation-seeds noise seeds at the default and at full difficulty, into
    <out>/ablation/ (ablation.md / .json, commands.png); --methods, --noise-seed and
    --difficulty do not apply."""
    ablation_seeds: tuple[int, ...] = (0, 1, 2)
    """Noise seeds of --ablation."""
    figures: bool = True
    """Write the figures: table4.png, Figure 5 (needs methods 4 and 6) and Figure 4."""
    figure4: bool = True
    """With --figures, also Figure 4: the training curves from the log.csv beside each checkpoint,
    the same under every evaluation setting."""
    expert: Optional[str] = None
    """Report this one expert (a policy.msgpack) instead of running Table 4."""
    track_speed: bool = False
    """Also report each of the four experts, as --expert does, into speed_tracking.md."""
    expert_episodes: int = 256
    """Episodes of 10 s per part of an expert's report."""
    chunks: int = 5
    """An episode (25 of the paper's 0.4 s decisions) runs in this many compiled calls, with
    progress between them; must divide 25."""
    noise_level: float = 1.0
    """Observation noise, in units of the training noise (legged_gym's noise scales): 1 = the
    sensor model every expert trained with; 0 = exact observations."""
    noise_seed: int = 0
    """Seed of the observation noise; robot (map, route) draws the same noise key under every
    method."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the evaluation tiles' difficulty, uniform per tile: (0, 1) = the range the experts'
    curricula span (the paper's test tiles); (1, 1) = every tile at its Table 2 row's full
    heights. The maps' tile types and rows stay the same."""

    RANGES: ClassVar[dict] = dict(
        seeds=(min(terrain_lib.EVAL_SEEDS), 2**31 - 1), methods=(1, 6), episodes=(1, 7),
        ablation_seeds=(0, 2**31 - 1),
        expert_episodes=(1, 65536), chunks=(1, 25), noise_level=(0.0, 10.0),
        noise_seed=(0, 2**31 - 1), difficulty=(0.0, 1.0), workers=(1, 1024))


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


def decisions_per_episode(cfg: EnvConfig) -> int:
    """Selector decisions in one episode (10 s / 0.4 s = 25)."""
    return cfg.max_steps // ddqn_speed.DECISION_STEPS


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
    tick: int = ddqn_speed.DECISION_STEPS  # policy steps per tick


def method_selector(method: int, variants: Sequence[str] = ()) -> Optional[str]:
    """The selector a method's robots follow: "single" (5), "four" (6), the variant of method
    7, 8, ... (the order of --variants), None for a fixed command."""
    if method >= 7:
        return variants[method - 7]
    return {5: "single", 6: "four"}.get(method)


def make_plan(methods, episodes, variants: Sequence[str] = (),
              decision_steps: Optional[dict] = None) -> Plan:
    """The robots of `methods` (7, 8, ... = `variants`), `episodes` routes each; decision_steps:
    {selector: policy steps per decision}, ddqn_speed.DECISION_STEPS for any not given."""
    decision_steps = decision_steps or {}
    rows = [(m, r) for m in methods for r in range(episodes)]
    method = np.array([m for m, _ in rows])
    names = tuple(dict.fromkeys(n for m in methods if (n := method_selector(m, variants))))
    period = {n: decision_steps.get(n, ddqn_speed.DECISION_STEPS) for n in names}
    tick = int(np.gcd.reduce([ddqn_speed.DECISION_STEPS, *period.values()]))
    which = [method_selector(m, variants) for m in method]
    fixed = np.where(method <= 4, method - 1, -1)
    expert = np.where(method <= 4, method - 1,
                      np.where(method == 5, TIERS.index(METHOD5_EXPERT), -1))
    every = np.array([period.get(n, ddqn_speed.DECISION_STEPS) // tick for n in which])
    return Plan(method=method, route=np.array([r for _, r in rows]), fixed=fixed,
                selector=np.array([names.index(n) if n else -1 for n in which]), expert=expert,
                every=every, selectors=names, tick=tick)


@dataclass(frozen=True)
class SelectorSpec:
    """What the rollout needs of a selector beside its arrays: its widths, its look-ahead scan's
    points (ddqn_speed.selector_obs) and its decision period."""

    q_hidden: tuple[int, ...]
    look_ahead: np.ndarray  # [K, 2]
    decision_steps: int


def selector_spec(sel: ddqn_speed.Selector) -> SelectorSpec:
    return SelectorSpec(q_hidden=sel.q_hidden, look_ahead=sel.look_ahead,
                        decision_steps=sel.decision_steps)


@struct.dataclass
class Walk:
    """The robots of a rollout between chunks, [maps, R] each."""

    state: go1_env.State
    alive: jax.Array  # still walking: no fall, no time limit, on the map
    fell: jax.Array
    by_type: jax.Array  # [maps, R, types]: metres walked along +x on each terrain type
    choice: jax.Array  # [maps, R] tier index of the command of the last decision
    ticks: jax.Array  # [] ticks so far


def make_rollout(env: go1_env.Go1Env, plan: Plan, actor_hidden, specs: dict,
                 chunk_ticks: int, command_rule: Optional[Callable] = None,
                 engine: Optional[MujocoEngine] = None):
    """(start, chunk): start(params, noise_seed) -> Walk places the robots, their observation
    noise drawn from noise_seed; chunk(params, experts, sels, walk) -> (walk, trace) runs
    `chunk_ticks` ticks of plan.tick policy steps. Both compile once and serve every map set of
    the env's shapes and every noise seed.

    specs: {name: SelectorSpec} of each of plan.selectors, whose arrays come in `sels` ({name:
    {"params", "normalizer"}}). command_rule(params, state) -> [maps, R] tier index, optional:
    where it is >= 0 it replaces the robot's command at each decision
    (`scripts/rule_commands.py` drives robots by terrain type). engine: None = MJX, the whole
    chunk one compiled function; a MujocoEngine = plain MuJoCo, a host loop over the policy
    steps. Both run the same decisions (`decide`), actions (`act`) and bookkeeping (`record`)."""
    speeds = jnp.asarray(TIERS)
    fixed, sel, exp, every = (jnp.asarray(x) for x in (plan.fixed, plan.selector, plan.expert,
                                                       plan.every))

    def choose(sels, p, state):  # one map: p its EnvParams, state [R] -> [R] tier index
        choice = fixed
        for code, name in enumerate(plan.selectors):
            spec, s = specs[name], sels[name]
            obs = jax.vmap(partial(ddqn_speed.selector_obs, env, spec.look_ahead, p))(
                state.obs, state.data.qpos)
            q = ddqn_speed.q_values(spec.q_hidden, s["params"], s["normalizer"], obs)
            choice = jnp.where(sel == code, jnp.argmax(q, axis=-1), choice)
        return choice

    def init(params, noise_seed):
        def one(p, route, key):
            return env.reset_to(p, key, jnp.array([0, route]), 0.0, 0.0)
        # the only randomness is the observation noise: robot (map, route) gets the same key under
        # every method, so that the methods meet the same noise as long as their states agree
        base = jax.random.PRNGKey(noise_seed)
        n_maps = params.heights.shape[0]
        routes = jnp.asarray(plan.route)
        key_of = lambda m, r: jax.random.fold_in(jax.random.fold_in(base, m), r)  # noqa: E731
        keys = jax.vmap(lambda m: jax.vmap(lambda r: key_of(m, r))(routes))(jnp.arange(n_maps))
        return jax.vmap(lambda p, k: jax.vmap(one, (None, 0, 0))(p, routes, k))(params, keys)

    type_under = ddqn_speed.over_maps(env.tile_type_under, (None, 0))
    set_command = ddqn_speed.over_maps(env.set_command, (0, 0), (0, 0))

    def decide(params, sels, walk: Walk) -> tuple[Walk, jax.Array]:
        """A tick: the robots whose decision is due take their command (fixed, the selector's or
        the rule's), the others keep theirs; returns the expert that runs each robot until the
        next tick, [maps, R] tier index."""
        choice = jax.vmap(partial(choose, sels))(params, walk.state)  # [M, R]
        if command_rule is not None:
            ruled = command_rule(params, walk.state)
            choice = jnp.where(ruled >= 0, ruled, choice)
        choice = jnp.where(walk.ticks % every == 0, choice, walk.choice)
        walk = walk.replace(state=set_command(walk.state, speeds[choice]), choice=choice,
                            ticks=walk.ticks + 1)
        return walk, jnp.where(exp >= 0, exp, choice)

    def act(experts, which, obs):  # [M, R, 235] -> [M, R, 12], each robot by its expert
        return jax.vmap(partial(ddqn_speed.stacked_action, actor_hidden, experts))(which, obs)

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
        step = ddqn_speed.over_maps(env.step, (None, 0, 0))

        @jax.jit
        def chunk(params, experts, sels, walk: Walk):
            def tick(walk: Walk, _):
                walk, which = decide(params, sels, walk)

                def policy_step(walk: Walk, _):
                    new = step(params, walk.state, act(experts, which, walk.state.obs))
                    return record(params, walk, new)

                return jax.lax.scan(policy_step, walk, None, length=plan.tick)

            walk, trace = jax.lax.scan(tick, walk, None, length=chunk_ticks)
            # [steps, M, R, ...]
            return walk, jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)
    else:
        decide_jit, act_jit, record_jit = jax.jit(decide), jax.jit(act), jax.jit(record)

        def chunk(params, experts, sels, walk: Walk):
            traces = []
            for _ in range(chunk_ticks):
                walk, which = decide_jit(params, sels, walk)
                for _ in range(plan.tick):
                    new = engine.step(params, walk.state, act_jit(experts, which, walk.state.obs))
                    walk, trace = record_jit(params, walk, new)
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


def stack_params(params_list):
    """EnvParams of several maps of one layout, stacked on a leading map axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)


def eval_maps(cfg: EnvConfig, seeds) -> tuple[go1_env.Go1Env, go1_env.EnvParams, list]:
    """The env, the stacked params of the evaluation maps of `seeds`, and their Terrain objects
    (host side: their tiles' types, rows and difficulties)."""
    terrains = [terrain_lib.make_terrain(dataclasses.replace(cfg.terrain, seed=s)) for s in seeds]
    env = go1_env.Go1Env(cfg, terrains[0])
    return env, stack_params([env.make_params(t) for t in terrains]), terrains


def run_rollout(env, plan: Plan, params, experts, actor_hidden, sels: dict, specs: dict,
                chunks: int, noise_seeds: Sequence[int] = (0,),
                command_rule: Optional[Callable] = None,
                engine: Optional[MujocoEngine] = None) -> Iterator[tuple[Walk, dict]]:
    """All routes of `plan` for one episode per noise seed, in MJX or (engine) plain MuJoCo,
    compiled once for all seeds; each episode in `chunks` calls with progress between them.
    Yields, seed after seed, the final Walk and the trace [T, maps, R, ...] on the host, with the
    spawn points' x as trace["start_x"] [maps, R]."""
    ticks = env.cfg.max_steps // plan.tick
    start, chunk = make_rollout(env, plan, actor_hidden, specs, ticks // chunks, command_rule,
                                engine)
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
            raise EnvError(f"the plain-MuJoCo engine runs the nominal robot only (randomize 'off'),"
                           f" not randomize '{env.cfg.randomize}': it has one MjModel per map")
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
        self.targets = jax.jit(ddqn_speed.over_maps(env.motor_targets, (0,)))
        self.torque = jax.jit(ddqn_speed.over_maps(env.substep_torque, (0, 0, None, 0, 0),
                                                   (0, 0, None, 0, 0)))
        self.finish = jax.jit(ddqn_speed.over_maps(self.finish_one, (None, 0, 0, 0, 0, 0, 0)))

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
    alive), or the last step for a robot that walked all of them. alive [T, ...] after each step."""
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


def command_use(command, alive) -> tuple[np.ndarray, np.ndarray]:
    """Mean commanded speed of each robot over the steps it walked, [...], and the share of those
    steps at each tier speed, [..., 4]. command, alive [T, ...]: the command of step t, and
    whether the robot was still walking after step t."""
    walking = np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)  # before step t
    n = np.maximum(walking.sum(axis=0), 1)
    mean = (command * walking).sum(axis=0) / n
    share = np.stack([((np.abs(command - s) < 1e-3) & walking).sum(axis=0) / n for s in TIERS],
                     axis=-1)
    return mean, share


def tiles_entered(terrains, xy, alive) -> np.ndarray:
    """[maps, R, types, tiers]: how many distinct tiles of each type and Table 2 row each robot
    stood on before its episode ended (the step of a fall included). xy [T, maps, R, 2] and alive
    [T, maps, R] after each step, as in fall_tiles."""
    walked = np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)  # the robot took step t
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
    falls on such tiles (fall_tiles' kind, row) and tiles of it entered (tiles_entered's counts)."""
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


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------

def difficulty_text(difficulty) -> str:
    lo, hi = difficulty
    return (f", every tile at difficulty {lo:g}" if lo == hi
            else f", tile difficulty uniform in [{lo:g}, {hi:g}]")


def md_head(*cells: str) -> list[str]:
    """A markdown table's header line and its separator, one '---' per cell."""
    return ["| " + " | ".join(cells) + " |", "|" + "---|" * len(cells)]


def write_table(results: dict, out: Path, meta: dict) -> str:
    """table4.md, table4.json and breakdown.md into `out`; returns table4.md's text."""
    lines = [f"Table 4: distance walked forward in 10 s, mean +- std over {meta['maps']} "
             f"evaluation maps (seeds {meta['seeds'][0]}..{meta['seeds'][-1]}), "
             f"{meta['routes_per_map']} routes per map, observation noise "
             f"{meta['noise_level']:g} x training noise"
             + difficulty_text(meta["difficulty"]) + ". Physics: "
             + physics_text(meta["engine"]) + ".",
             "", *md_head("Method", "Control method", "Paper (m)", "Ours (m)", "Ours - paper (m)",
                          "Falls", "Mean command (m/s)")]
    for m, r in results.items():
        paper = (("-", "-") if r["paper_m"] is None else
                 (f"{r['paper_m']:.1f}", f"{r['mean_m'] - r['paper_m']:+.1f}"))
        lines.append(f"| {m} | {r['description']} | {paper[0]} | {r['mean_m']:.1f} +- "
                     f"{r['std_over_maps_m']:.1f} | {paper[1]} | "
                     f"{r['falls']} / {r['routes']} | {r['mean_command_mps']:.2f} |")
    best = max(results.values(), key=lambda r: r["mean_m"])
    lines += ["", f"Best: method {best['method']} ({best['mean_m']:.1f} m). Checkpoints: " +
              ", ".join(f"{k} {v[:12]}" for k, v in meta["checkpoints"].items())]
    variants = {m: meta["variants"][m - 7] for m in results if m >= 7}
    if variants:
        lines += ["", "Selectors of the methods beyond the paper's, trained by: " + "; ".join(
            f"{m} '{name}': `{meta['selectors_trained_by'][name]}`"
            for m, name in variants.items())]
    other = [k for k, same in meta["selector_trained_over_these_experts"].items() if not same]
    if other:
        lines += ["", "Note: the " + " and ".join(f"'{k}'" for k in other) + " selector(s) were "
                  "trained over other expert files than these (their sha256 differ)."]
    text = "\n".join(lines) + "\n"
    (out / "table4.md").write_text(text)
    (out / "table4.json").write_text(json.dumps({"meta": meta, "methods": results}, indent=1))

    breakdown = ["Distance walked on each terrain type per route (m) and falls that happened on "
                 f"it. Physics: {physics_text(meta['engine'])}.", "",
                 *md_head("Method", *TERRAIN_TYPES)]
    for m, r in results.items():
        cells = [f"{r['per_type'][t]['distance_per_route']:.1f} m, "
                 f"{r['per_type'][t]['falls']} falls" for t in TERRAIN_TYPES]
        breakdown.append(f"| {m} | " + " | ".join(cells) + " |")
    breakdown += ["", "'flat' is the border and the flat parts of no tile type: routes that run "
                  "past the grid's last column.", "",
                  "Falls by the tile they happened on, its type and the Table 2 row its parameters "
                  "were drawn from (the 0.5 m/s tier's row is the hardest ground): falls / tiles "
                  "of that class the method's robots entered. Classes no method fell on are left "
                  "out.",
                  ""]
    kinds = sorted({k for r in results.values() for k, v in r["falls_by_tile"].items()
                    if v["falls"]})
    if kinds:
        breakdown += md_head("Method", *kinds, "All falls")
        for m, r in results.items():
            cells = [r["falls_by_tile"].get(k, {"falls": 0, "entered": 0}) for k in kinds]
            counts = " | ".join(f"{c['falls']} / {c['entered']}" for c in cells)
            breakdown.append(f"| {m} | {counts} | {r['falls']} |")
    else:
        breakdown.append("No method fell.")
    (out / "breakdown.md").write_text("\n".join(breakdown) + "\n")
    return text


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------

def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_quantized(fig, path: Path) -> None:
    """Save a figure with rendered frames as a 256-colour PNG: a quarter of the bytes of a
    full-colour one, no difference a reader sees."""
    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    image = Image.open(buffer).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, optimize=True)


def plot_table(results: dict, path: Path, engine: dict) -> None:
    plt = pyplot()
    ms = list(results)
    x = np.arange(len(ms))
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.bar(x - 0.2, [PAPER_TABLE4.get(m, np.nan) for m in ms], 0.4, color="0.7",
           label="paper (Isaac Gym)")
    ax.bar(x + 0.2, [results[m]["mean_m"] for m in ms], 0.4,
           yerr=[results[m]["std_over_maps_m"] for m in ms], color="tab:blue", capsize=3,
           label=f"ours ({'MJX' if engine['engine'] == 'mjx' else 'plain MuJoCo'})")
    ax.set_xticks(x, [f"{m}" for m in ms])
    ax.set(xlabel="method", ylabel="distance in 10 s (m)", title="Table 4: distance walked in 10 s")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def read_curve(csv_path: Path, column: str = "charts/episodic_return") -> tuple[np.ndarray, ...]:
    """(iteration, value) of a training log's column, rows without a value left out."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["iteration"]) for r in rows])
    y = np.array([float(r[column]) if r.get(column) not in (None, "", "nan") else np.nan
                  for r in rows])
    ok = np.isfinite(y)
    return x[ok], y[ok]


def running_mean(x: np.ndarray, y: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of each `window` consecutive values, placed at the window's last x (window 1: y)."""
    w = max(1, min(window, len(y)))
    return x[w - 1:], np.convolve(y, np.ones(w) / w, mode="valid")


EXPERT_WINDOW = 20
"""Figure 4: iterations per running mean of an expert's curve (its episodes end unevenly)."""


def figure4(args: Args, path: Path) -> None:
    """The paper's Figure 4 from the log.csv beside each checkpoint: mean episode return against
    the training iteration (the paper's 'episode'), the four PPO experts (lower layer) and the
    two DDQN selectors (upper layer)."""
    plt = pyplot()
    fig, (ax_ppo, ax_sel) = plt.subplots(1, 2, figsize=(12, 4.2), dpi=110)
    colors = dict(zip(TIERS, ("tab:green", "tab:olive", "tab:orange", "tab:red")))
    missing = []
    for s in TIERS:
        log = Path(args.expert_dir) / f"{s}" / "log.csv"
        if not log.is_file():
            missing.append(str(log))
            continue
        x, y = running_mean(*read_curve(log), EXPERT_WINDOW)
        ax_ppo.plot(x, y, color=colors[s], lw=1.6, label=f"{s} m/s expert")
    ax_ppo.text(0.01, 0.99, "drops: a resumed run's robots start fresh episodes",
                transform=ax_ppo.transAxes, ha="left", va="top", fontsize=8, color="0.35")
    ax_ppo.set(title=f"PPO speed experts (running mean of {EXPERT_WINDOW} iterations)",
               xlabel="training iteration (the paper's 'episode')",
               ylabel="mean episode return (Table 1 rewards)")
    for path_, label, color in ((args.selector_four, "method 6: over the four experts", "tab:blue"),
                                (args.selector_single, "method 5: over the 2.5 m/s expert",
                                 "tab:purple")):
        log = Path(path_).with_name("log.csv")
        if not log.is_file():
            missing.append(str(log))
            continue
        ax_sel.plot(*read_curve(log), color=color, lw=1.8, marker="o", ms=3, label=label)
    ax_sel.set(title="DDQN speed selectors", xlabel="training iteration (the paper's 'episode')",
               ylabel="mean episode return (Eq. 4, 25 decisions)")
    for ax in (ax_ppo, ax_sel):
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8, loc="lower right")
    if missing:
        fig.text(0.5, 0.01, "no log at " + ", ".join(missing), ha="center", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


SKY = ([0.45, 0.64, 0.88], [0.88, 0.92, 0.97])
"""Figure 5: the sky's gradient, zenith to horizon (RGB); far ground fades into the horizon's."""
GROUND = ([0.74, 0.70, 0.62], [0.58, 0.54, 0.47])
"""Figure 5: the ground's two checker colours (RGB)."""


def render_model(terrain: terrain_lib.Terrain):
    """go1.xml on `terrain`, dressed for pictures only: a gradient sky, a checkered ground lit by
    a low sun that casts shadows, fog towards the horizon. The physics model the rollouts used is
    not touched."""
    spec = mujoco.MjSpec.from_file(str(go1_env.ASSET))
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=SKY[0], rgb2=SKY[1],
                     width=512, height=3072)
    spec.add_texture(name="ground", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=GROUND[0], rgb2=GROUND[1],
                     width=256, height=256)
    material = spec.add_material(name="ground", texrepeat=[1, 1], texuniform=True)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "ground"
    for light in spec.lights:  # the model's own overhead light would wash the slopes out
        light.diffuse = [0.25, 0.25, 0.25]
    spec.worldbody.add_light(name="low_sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             dir=[0.5, 0.8, -0.6], diffuse=[0.55, 0.53, 0.5], castshadow=True)
    terrain_lib.add_heightfield(spec, terrain)
    ground = spec.geom("terrain")
    ground.material, ground.rgba = "ground", [1.0, 1.0, 1.0, 1.0]
    model = spec.compile()
    terrain_lib.write_heights(model, terrain)
    model.vis.headlight.ambient[:] = [0.38, 0.38, 0.38]
    model.vis.headlight.diffuse[:] = [0.2, 0.2, 0.2]
    model.vis.quality.shadowsize = 4096
    model.vis.rgba.fog[:] = [*SKY[1], 1.0]
    model.vis.map.fogstart, model.vis.map.fogend = (d / model.stat.extent for d in (6.0, 20.0))
    return model


def render_frames(terrain: terrain_lib.Terrain, qpos_list, size=(300, 400)) -> Optional[list]:
    """Offscreen frames of the robot at each qpos on `terrain`, or None when no OpenGL context can
    be made.

    MuJoCo picks its OpenGL backend once, at import, and a missing one can abort the process, so
    the frames are rendered in a child process: MUJOCO_GL if set, else OSMesa, then EGL."""
    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["osmesa", "egl"]
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveModel(render_model(terrain), os.path.join(tmp, "model.mjb"), None)
        np.save(os.path.join(tmp, "qpos.npy"), np.asarray(qpos_list))
        for backend in backends:
            env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
            env["MUJOCO_GL"] = backend
            code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); "
                    f"from evaluate import render_worker; "
                    f"render_worker({tmp!r}, {size[0]}, {size[1]})")
            run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 timeout=300)
            frames = os.path.join(tmp, "frames.npy")
            if run.returncode == 0 and os.path.isfile(frames):
                return list(np.load(frames))
    return None


def render_worker(folder: str, height: int, width: int) -> None:
    """Child process of render_frames: model.mjb + qpos.npy in `folder` -> frames.npy."""
    model = mujoco.MjModel.from_binary_path(os.path.join(folder, "model.mjb"))
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    # from the robot's left, a little ahead and above: the ground it is about to cross shows
    cam.distance, cam.azimuth, cam.elevation = 2.4, 125.0, -22.0
    frames = []
    for q in np.load(os.path.join(folder, "qpos.npy")):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        cam.lookat[:] = [q[0] + 0.3, q[1], q[2] - 0.15]
        renderer.update_scene(data, cam)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = True
        frames.append(renderer.render().copy())
    renderer.close()
    np.save(os.path.join(folder, "frames.npy"), np.stack(frames))


PART_WINDOW = 3.0
"""Figure 5 (m): the selector's first slower command must come at most this far before the place
where the fixed 3.5 m/s robot falls, and after as much walking at 3.5 m/s."""


def contrast_route(plan: Plan, x, command, alive, fell) -> Optional[tuple[int, int]]:
    """Figure 5's route, (map index, route), where the dual layer (method 6) and the fixed 3.5 m/s
    command (method 4) part: method 4 falls, method 6 does not, and the selector first commands a
    slower speed shortly before that place (PART_WINDOW), having walked at 3.5 m/s until then; of
    those routes the one where method 6 walks furthest past the fall. Without one: the route of
    the largest gain where only method 4 fell, else of the largest distance difference.
    x (distance along the route), command, alive [T, maps, R]; fell [maps, R]. None without
    both methods."""
    if not {4, 6} <= set(plan.method.tolist()):
        return None
    r4, r6 = (np.flatnonzero(plan.method == m) for m in (4, 6))  # same route order (make_plan)
    end = last_step(alive)  # [maps, R]
    reach = np.take_along_axis(x, end[None], axis=0)[0]  # [maps, R]
    gain = reach[:, r6] - reach[:, r4]
    saved = fell[:, r4] & ~fell[:, r6]
    slower = command[:, :, r6] < TIERS[-1] - 1e-3  # [T, maps, routes]
    first = np.where(slower.any(axis=0), np.argmax(slower, axis=0), -1)
    where = np.take_along_axis(x[:, :, r6], np.maximum(first, 0)[None], axis=0)[0]
    near = (where >= reach[:, r4] - PART_WINDOW) & (where <= reach[:, r4])
    parts = saved & (first >= 0) & (where >= PART_WINDOW) & near
    for pick in (parts, saved):
        if pick.any():
            score = np.where(pick, gain, -np.inf)
            break
    else:
        score = np.abs(gain)
    k, r = np.unravel_index(np.argmax(score), score.shape)
    return int(k), int(plan.route[r4][r])


def draw_tiles(ax, terrain: terrain_lib.Terrain, route: int, x0: float, far: float,
               label_y: float) -> None:
    """Shade the tiles along `route` (a row of the grid) from distance 0 to `far` (m past the
    start x0), coloured by terrain type, each labelled with its type and Table 2 row at label_y."""
    size = terrain.tile_size
    for col in range(terrain.tile_types.shape[0]):
        lo, hi = max(col * size - x0, 0.0), min((col + 1) * size - x0, far)
        if lo >= hi:
            continue
        kind, row = terrain.tile_types[col, route], terrain.tile_tiers[col, route]
        ax.axvspan(lo, hi, color=f"C{kind}", alpha=0.12, lw=0)
        ax.text((lo + hi) / 2, label_y, f"{TERRAIN_TYPES[kind]}, {TIERS[row]} m/s row",
                ha="center", va="bottom", fontsize=8)


def first_at(x: np.ndarray, target: float) -> int:
    """First step at which x [T] reaches target, or the last step if it never does."""
    hit = np.flatnonzero(x >= target)
    return int(hit[0]) if hit.size else len(x) - 1


def figure5(plan: Plan, trace: dict, fell, terrains, seeds, dt: float, path: Path) -> str:
    """Method 6 (A) beside method 4 (B) on the route where they part (contrast_route): frames
    where the selector slows down, where the fixed command falls and after, then speed and command
    along the route over its tiles. Returns the caption, which the figure carries too."""
    x = trace["qpos"][..., 0] - trace["start_x"]  # [T, maps, R]: distance along the route
    picked = contrast_route(plan, x, trace["command"], trace["alive"], fell)
    if picked is None:
        return "Figure 5 needs methods 4 and 6"
    k, route = picked
    terrain = terrains[k]
    robot = {m: int(np.flatnonzero((plan.method == m) & (plan.route == route))[0]) for m in (4, 6)}
    xs = {m: x[:, k, r] for m, r in robot.items()}
    qpos = {m: trace["qpos"][:, k, r] for m, r in robot.items()}  # [T, 19]
    cmd = {m: trace["command"][:, k, r] for m, r in robot.items()}
    end = {m: int(last_step(trace["alive"][:, k, r])) for m, r in robot.items()}
    fallen = {m: bool(fell[k, r]) for m, r in robot.items()}
    slower = np.flatnonzero(cmd[6][:end[6] + 1] < TIERS[-1] - 1e-3)
    # the place where they part: where method 4 fell, else where the selector first slowed down
    if fallen[4]:
        place = xs[4][end[4]]
    else:
        place = xs[6][slower[0]] if slower.size else xs[6][end[6]] / 2
    start = xs[6][slower[0]] if slower.size and xs[6][slower[0]] < place else place - 1.0
    picks = {}
    for m in (4, 6):
        at = min(first_at(xs[m], place), end[m])
        after = (min(end[m] + int(0.6 / dt), len(xs[m]) - 1) if fallen[m] and end[m] <= at + 1
                 else first_at(xs[m], place + 2.0))
        picks[m] = [min(first_at(xs[m], start), end[m]), at, after]
    frames = {m: render_frames(terrain, [qpos[m][i] for i in picks[m]]) for m in (4, 6)}
    have_frames = all(f is not None for f in frames.values())

    x0 = trace["start_x"][k, robot[4]]
    there = 4 if fallen[4] else 6  # the robot whose position at that place names its tile
    i, j, _ = terrain_lib.tile_of(qpos[there][picks[there][1], :2], terrain.tile_size,
                                  terrain.tile_types.shape, np)
    ground = (f"a {TERRAIN_TYPES[terrain.tile_types[i, j]]} tile of the "
              f"{TIERS[terrain.tile_tiers[i, j]]} m/s row")
    if not slower.size:
        story = ["The selector commands 3.5 m/s throughout, as the fixed command does"]
    elif xs[6][slower[0]] < 0.5:
        story = [f"The selector commands {cmd[6][slower[0]]:g} m/s from the start"]
    else:
        story = [f"Both robots are commanded 3.5 m/s until, at {xs[6][slower[0]]:.1f} m, the "
                 f"selector commands {cmd[6][slower[0]]:g} m/s"]
    if fallen[4]:
        story.append(f"at {place:.1f} m, on {ground}, the robot with the fixed 3.5 m/s command (B) "
                     "falls")
    else:
        story.append(f"the robot with the fixed 3.5 m/s command (B) walks {xs[4][end[4]]:.1f} m")
    if fallen[6]:
        story.append(f"the dual layer (A) falls at {xs[6][end[6]]:.1f} m")
    elif fallen[4] and xs[6][end[6]] > place:
        story.append(f"the dual layer (A) crosses that place at {cmd[6][picks[6][1]]:g} m/s and "
                     f"walks {xs[6][end[6]]:.1f} m in 10 s")
    else:
        story.append(f"the dual layer (A) walks {xs[6][end[6]]:.1f} m in 10 s")
    caption = f"Map {seeds[k]}, route {route}. " + "; ".join(story) + "."

    plt = pyplot()
    fig = plt.figure(figsize=(12, 10.5 if have_frames else 4.6), dpi=110)
    grid = fig.add_gridspec(3 if have_frames else 1, 3,
                            height_ratios=[1, 1, 1.0] if have_frames else [1])
    if have_frames:
        for row, (m, label) in enumerate(((6, "A: dual layer"), (4, "B: fixed 3.5 m/s"))):
            for col in range(3):
                ax = fig.add_subplot(grid[row, col])
                ax.imshow(frames[m][col])
                ax.set_axis_off()
                s = picks[m][col]
                ax.set_title(f"{label[0]}{col + 1}: {xs[m][s]:.1f} m, t = {(s + 1) * dt:.2f} s, "
                             f"command {cmd[m][s]:g} m/s", fontsize=9)
            fig.axes[-3].text(-0.04, 0.5, label, transform=fig.axes[-3].transAxes, rotation=90,
                              ha="right", va="center", fontsize=10)
    ax = fig.add_subplot(grid[-1, :])
    far = max(xs[4][end[4]], xs[6][end[6]]) + 0.5
    draw_tiles(ax, terrain, route, x0, far, 4.1)
    for m, color, label in ((4, "tab:red", "B: fixed 3.5 m/s"), (6, "tab:blue", "A: dual layer")):
        n = end[m] + 1
        speed = trace["speed"][:n, k, robot[m]]
        ax.plot(xs[m][:n], speed, color=color, lw=1.3, label=f"{label}: speed")
        ax.plot(xs[m][:n], cmd[m][:n], color=color, lw=1.3, ls="--", label=f"{label}: command")
        if fallen[m]:
            ax.plot(xs[m][end[m]], speed[-1], "x", color=color, ms=10, mew=2,
                    label=f"{label}: fall")
    lowest = min(trace["speed"][:end[m] + 1, k, robot[m]].min() for m in (4, 6))
    ax.set(xlim=(0, far), ylim=(min(-0.6, lowest - 0.2), 4.6),
           xlabel="distance walked along the route (m)", ylabel="forward speed (m/s)")
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda n: labels[n])  # A's lines, then B's
    ax.legend([handles[n] for n in order], [labels[n] for n in order], fontsize=8, ncol=3,
              loc="lower left", bbox_to_anchor=(0.03, 0.0))
    ax.grid(alpha=0.3)
    fig.suptitle(textwrap.fill("Figure 5. " + caption, 140), fontsize=10)
    fig.tight_layout()
    save_quantized(fig, path)
    plt.close(fig)
    if not have_frames:
        caption += " (no offscreen OpenGL: frames left out; setup.sh installs OSMesa)"
    return caption


# ----------------------------------------------------------------------------------------------
# The selector ablation
# ----------------------------------------------------------------------------------------------

ABLATION_FIXED = (2, 3, 4)
"""The fixed commands the selectors are measured against (1.5 / 2.5 / 3.5 m/s)."""
ABLATION_DIFFICULTIES = {"default": (0.0, 1.0), "full": (1.0, 1.0)}
"""The two settings of --difficulty the ablation runs: the paper's test tiles and every tile at
its Table 2 row's full heights."""
ABLATION_TARGETS = {"default": {"lead_m": 2.0, "se_m": 0.5}, "full": {"lead_m": 3.0,
                                                                       "fall_ratio": 0.5}}
"""What a selector is asked to reach over the fixed 3.5 m/s command: at the default difficulty a
lead of 2 m with a standard error under 0.5 m, at full difficulty a lead of 3 m with at most half
its falls."""


def paired_lead(dist, base) -> tuple[float, float, int]:
    """Mean and standard error of the lead of `dist` over `base`, [seeds, maps, routes] each,
    over (map, seed) pairs (each pair's mean over its routes), and the number of pairs."""
    d = (np.asarray(dist) - np.asarray(base)).mean(axis=-1).ravel()
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    return float(d.mean()), se, int(d.size)


def command_by_type(plan: Plan, methods, terrains, xy, command, alive) -> dict:
    """{method: [types, tiers] walking steps}: how long each method's robots were commanded each
    speed on each terrain type (the tile under the trunk; off the grid: flat). xy [T, maps, R,
    2], command and alive [T, maps, R] after each step, as in route_distance."""
    walking = np.concatenate([np.ones_like(alive[:1]), alive[:-1]], axis=0)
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


def plot_commands(routes: dict, terrain: terrain_lib.Terrain, route: int, seed: int,
                  path: Path) -> None:
    """commands.png: the commanded speed along one route under each selector in `routes`
    ({label: {"x", "command", "end", "fell"}}), over its tiles coloured by type."""
    plt = pyplot()
    fig, axes = plt.subplots(len(routes), 1, figsize=(11, 2.6 * len(routes) + 0.6), dpi=110,
                             sharex=True, squeeze=False)
    far = max(r["x"][r["end"]] for r in routes.values()) + 0.5
    x0 = float(routes[next(iter(routes))]["x0"])
    for ax, (label, r) in zip(axes[:, 0], routes.items()):
        draw_tiles(ax, terrain, route, x0, far, 3.9)
        for edge in np.arange(terrain.tile_types.shape[0] + 1) * terrain.tile_size - x0:
            if 0 < edge < far:
                ax.axvline(edge, color="0.5", lw=0.6)
        n = r["end"] + 1
        ax.step(r["x"][:n], r["command"][:n], where="post", color="k", lw=1.4)
        if r["fell"]:
            ax.plot(r["x"][r["end"]], r["command"][r["end"]], "x", color="tab:red", ms=10, mew=2,
                    label="fall")
            ax.legend(fontsize=8, loc="lower right")
        ax.set(ylim=(0, 4.5), yticks=TIERS, ylabel="command (m/s)")
        ax.set_title(f"{label}: {r['x'][r['end']]:.1f} m" + (", fell" if r["fell"] else ""),
                     fontsize=10, loc="left")
        ax.grid(axis="y", alpha=0.3)
    axes[-1, 0].set(xlim=(0, far), xlabel="distance walked along the route (m)")
    fig.suptitle(f"Commanded speed along map {seed}'s route {route}, every tile at full "
                 "difficulty; shading: the tile's terrain type", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def ablation(args: Args) -> dict:
    """The selectors (method 6 and the --variants) against the fixed commands over
    --ablation-seeds at the default and at full difficulty: <out>/ablation/ablation.md, .json
    and commands.png. Returns the json's content."""
    out = out_dir(args) / "ablation"
    t0 = time.time()
    selectors = (6,) + tuple(range(7, 7 + len(args.variants)))
    methods = ABLATION_FIXED + selectors
    pol = load_policies(args, methods)
    label = {m: "the paper's" if m == 6 else f"'{args.variants[m - 7]}'" for m in selectors}
    found, physics, threads, shown = {}, None, None, None
    for setting, difficulty in ABLATION_DIFFICULTIES.items():
        dist = {m: [] for m in methods}
        falls = {m: [] for m in methods}
        commands = {m: np.zeros((len(TERRAIN_TYPES), len(TIERS)), np.int64) for m in selectors}
        print(f"ablation, {setting} difficulty: ", end="")
        for run in run_methods(args, pol, methods, args.ablation_seeds, difficulty):
            plan, trace, fell = run["plan"], run["trace"], run["walk"].fell
            physics, threads = run["physics"], run["threads"]
            for m in methods:
                cols = plan.method == m
                dist[m].append(run["dist"][:, cols])
                falls[m].append(int(fell[:, cols].sum()))
            counts = command_by_type(plan, selectors, run["terrains"], trace["qpos"][..., :2],
                                     trace["command"], trace["alive"])
            for m in selectors:
                commands[m] += counts[m]
            if setting == "full" and shown is None:  # the plot's routes: the first seed's
                x = trace["qpos"][..., 0] - trace["start_x"]
                shown = {"plan": plan, "x": x, "command": trace["command"],
                         "end": last_step(trace["alive"]), "fell": fell, "start_x":
                         trace["start_x"], "terrains": run["terrains"], "dist": run["dist"]}
        rows = {}
        for m in methods:
            d = np.stack(dist[m])  # [seeds, maps, routes]
            row = {"method": m, "description": method_description(m, args.variants),
                   "mean_m": float(d.mean()), "falls_per_seed": float(np.mean(falls[m])),
                   "falls": falls[m]}
            if m in selectors:
                lead, se, pairs = paired_lead(d, np.stack(dist[4]))
                ratio = np.mean(falls[m]) / max(np.mean(falls[4]), 1e-9)
                t = ABLATION_TARGETS[setting]
                met = lead >= t["lead_m"] and (se < t["se_m"] if "se_m" in t
                                               else ratio <= t["fall_ratio"])
                row.update(lead_m=lead, lead_se_m=se, pairs=pairs, fall_ratio=float(ratio),
                           target_met=bool(met),
                           command_by_type={TERRAIN_TYPES[k]: commands[m][k].tolist()
                                            for k in range(len(TERRAIN_TYPES))})
            rows[m] = row
        found[setting] = {"difficulty": list(difficulty), "methods": rows}

    best = max(selectors, key=lambda m: found["full"]["methods"][m]["lead_m"])
    meta = run_meta(args, pol, methods, physics, threads, t0)
    meta.update(noise_seeds=list(args.ablation_seeds), best_selector=best)
    out.mkdir(parents=True, exist_ok=True)
    text = ablation_text(found, meta, label, best)
    (out / "ablation.md").write_text(text)
    (out / "ablation.json").write_text(json.dumps({"meta": meta, "settings": found}, indent=1))
    if args.figures:
        # the route where the best selector gains most over the paper's (over the fixed 3.5 m/s
        # command, if the paper's is the best), among those where it commands a slower speed
        plan = shown["plan"]
        r6, rb = (np.flatnonzero(plan.method == m) for m in (6 if best != 6 else 4, best))
        gain = shown["dist"][:, rb] - shown["dist"][:, r6]  # [maps, routes]
        steps = np.arange(shown["command"].shape[0])[:, None, None]
        walked = steps <= shown["end"][None, :, rb]
        slower = ((shown["command"][:, :, rb] < TIERS[-1] - 1e-3) & walked).any(axis=0)
        gain = np.where(slower, gain, gain - 1e3) if slower.any() else gain
        k, r = np.unravel_index(np.argmax(gain), gain.shape)
        routes = {}
        for m in dict.fromkeys((6, best)):
            robot = int(np.flatnonzero((plan.method == m) & (plan.route == plan.route[r6][r]))[0])
            routes[f"{label[m]} selector"] = {
                "x": shown["x"][:, k, robot], "command": shown["command"][:, k, robot],
                "end": int(shown["end"][k, robot]), "fell": bool(shown["fell"][k, robot]),
                "x0": shown["start_x"][k, robot]}
        plot_commands(routes, shown["terrains"][k], int(plan.route[r6][r]), args.seeds[k],
                      out / "commands.png")
    print()
    print(text)
    print(f"wrote {out}/ in {time.time() - t0:.0f} s")
    return {"meta": meta, "settings": found}


def ablation_text(found: dict, meta: dict, label: dict, best: int) -> str:
    seeds = meta["noise_seeds"]
    lines = [f"Selector ablation: distance walked forward in 10 s on {meta['maps']} evaluation "
             f"maps x {meta['routes_per_map']} routes, observation noise {meta['noise_level']:g} "
             f"x training noise, noise seeds {', '.join(map(str, seeds))}. Lead: over the fixed "
             "3.5 m/s command (method 4), mean +- standard error over the "
             f"{meta['maps'] * len(seeds)} (map, seed) pairs. Physics: "
             + physics_text(meta["engine"]) + "."]
    for setting, res in found.items():
        t = ABLATION_TARGETS[setting]
        want = (f"lead >= {t['lead_m']:g} m, SE < {t['se_m']:g} m" if "se_m" in t
                else f"lead >= {t['lead_m']:g} m, falls <= {t['fall_ratio']:g} x method 4's")
        lines += ["", f"**{setting.capitalize()} difficulty**" + difficulty_text(res["difficulty"])
                  + ".", "", *md_head("Method", "Control", "Distance (m)", "Lead (m)",
                                      "Falls per seed", f"Target ({want})")]
        for m, r in res["methods"].items():
            if "lead_m" in r:
                lead = f"{r['lead_m']:+.2f} +- {r['lead_se_m']:.2f}"
                target = "yes" if r["target_met"] else "no"
                control = f"{label[m]} selector"
            else:
                lead, target, control = "-", "-", f"fixed {TIERS[m - 1]} m/s"
            lines.append(f"| {m} | {control} | {r['mean_m']:.1f} | {lead} | "
                         f"{r['falls_per_seed']:.1f} / {meta['maps'] * meta['routes_per_map']} | "
                         f"{target} |")
    lines += ["", f"Best at full difficulty: {label[best]} selector.", "",
              "Commanded speed per terrain type at full difficulty: share of walking time at "
              "each command, over all seeds (the tile under the trunk; commands.png shows one "
              "route)."]
    for m, r in found["full"]["methods"].items():
        if "command_by_type" in r:
            counts = np.array([r["command_by_type"][name] for name in TERRAIN_TYPES])
            lines += ["", f"{label[m]} selector:", "",
                      *md_head("Terrain type", *(f"{s} m/s" for s in TIERS),
                               "Mean command (m/s)"), *command_table(counts)]
    if meta["variants"]:
        lines += ["", "Variants trained by: " + "; ".join(
            f"'{n}': `{meta['selectors_trained_by'][n]}`" for n in meta["variants"]) + "."]
    lines += ["", f"Command: `{meta['command']}`; commit {meta['commit']}; {meta['device']}; "
              f"{meta['date']}; {meta['wall_time_s']:.0f} s."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# The report of one expert
# ----------------------------------------------------------------------------------------------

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
        raise ddqn_speed.CheckpointError(f"the expert's saved env config has settings this code "
                                         f"does not know: {', '.join(unknown)}")
    return EnvConfig(**kwargs)


def report_env_config(saved_env: dict, tier: float, layout: str, seed: int,
                      randomize: str = "off") -> EnvConfig:
    """The env of `evaluate_expert`: the expert's own training settings (its terrain_tier too),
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


def evaluate_expert(path, episodes: int = 256, seed: int = 0, layout: str = "flat",
                    command: Optional[float] = None, start_speed: float = 0.0,
                    randomize: str = "off", engine: str = "mjx",
                    workers: Optional[int] = None) -> dict:
    """Deterministic rollouts of `episodes` 10 s episodes (one per robot, no noise), in MJX or
    (engine 'mujoco') plain MuJoCo.

    layout 'flat': speed tracking at `command` (default the tier speed) from the first column of
    tiles, facing +x (`first_column_start`); 'train': the expert's own training terrain (its
    tier's Table 2 row, or the row of --env.terrain-tier if it trained with one) at a random level
    and the tier's random commands (or `command`), each robot walking along its level
    (`own_terrain_start`). start_speed > 0: a handover, the trunk already moving forward at that
    speed (m/s) at the start, as when the selector hands a running robot to this expert.
    randomize: the robot's dynamics ('off' the nominal robot, 'edges' the hardest; MJX only).
    Returns mean forward speed (body frame, over the steps before the episode ended), its spread
    over robots, the fall fraction, the fraction that left the map (an end but not a fall, as in
    training; both starts leave room for 10 s), the shares of the steps walked with all four
    knees inside Table 3's range and with every joint within its motor's speed limit, the
    physics (engine_info), and (train layout) the episodes and falls on each terrain level."""
    policy = ppo_expert.load_policy(path)
    cfg = report_env_config(policy.env_config, policy.tier, layout, seed, randomize)
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    env_params = env.make_params(terrain)
    vx = policy.tier if command is None else env.check_command(command)
    knees = np.array([j for j in range(go1_env.NUM_ACTIONS)
                      if env.mj_model.joint(j + 1).name.endswith("calf_joint")])

    def start(key):
        def one(k):
            k_start, k_reset = jax.random.split(k)
            tile, yaw, vx0 = (own_terrain_start(env, env_params, k_start) if layout == "train"
                              else first_column_start(env, env_params, k_start))
            return env.reset_to(env_params, k_reset, tile, yaw, vx0, v0=start_speed)

        state = jax.vmap(one)(jax.random.split(key, episodes))
        if layout == "flat" or command is not None:
            state = jax.vmap(env.set_command, (0, None))(state, vx)
        return state

    def act(actor_params, normalizer, state):
        return ppo_expert.policy_action(policy.actor_hidden, actor_params, normalizer, state.obs)

    def tally(t: dict, state: go1_env.State) -> dict:
        """The counts after a step, of the robots still walking before it (so the step that ended
        an episode counts). An episode ends at a fall or, as in training, where the robot leaves
        the map (past that it would walk off the heightfield's edge and drop: not a fall of the
        policy)."""
        walking = t["walking"]
        knee = state.data.qpos[..., 7:][..., knees]
        in_range = ((knee >= env.lower_limit[knees]) & (knee <= env.upper_limit[knees])).all(-1)
        slow = (jnp.abs(state.data.qvel[..., 6:]) <= env.speed_limit).all(-1)
        speed = jnp.where(walking, state.metrics["speed/forward"], 0.0)
        return {"walking": walking & ~(state.terminated | state.truncated),
                "fell": t["fell"] | (walking & state.terminated),
                "speed_sum": t["speed_sum"] + speed,
                "steps": t["steps"] + walking,
                "knee_steps": t["knee_steps"] + (walking & in_range),
                "slow_steps": t["slow_steps"] + (walking & slow)}

    def tally0(shape) -> dict:
        zeros = jnp.zeros(shape)
        return {"walking": jnp.ones(shape, bool), "fell": jnp.zeros(shape, bool),
                "speed_sum": zeros, "steps": zeros, "knee_steps": zeros, "slow_steps": zeros}

    key = jax.random.PRNGKey(seed)
    if engine == "mjx":
        @jax.jit
        def run(key, actor_params, normalizer):
            def body(carry, _):
                state, t = carry
                state = jax.vmap(env.step, (None, 0, 0))(env_params, state,
                                                         act(actor_params, normalizer, state))
                return (state, tally(t, state)), None

            init = (start(key), tally0(episodes))
            return jax.lax.scan(body, init, None, length=cfg.max_steps)[0]

        state, t = run(key, policy.params, policy.normalizer)
    else:  # the same starts, actions and counts on a batch of one map
        sim = MujocoEngine(env, [terrain], episodes, workers)
        params = stack_params([env_params])
        state = jax.tree.map(lambda x: x[None], jax.jit(start)(key))
        t = tally0((1, episodes))
        act_jit, tally_jit = jax.jit(act), jax.jit(tally)
        every = int(round(2.0 / cfg.ctrl_dt))  # a progress line per 2 s simulated
        print(f"  expert {policy.tier} m/s, {layout} ground"
              f"{', handover' if start_speed > 0 else ''}, plain MuJoCo:", flush=True)
        t0 = time.time()
        for i in range(cfg.max_steps):
            state = sim.step(params, state, act_jit(policy.params, policy.normalizer, state))
            t = tally_jit(t, state)
            if (i + 1) % every == 0:
                print_progress((i + 1) * cfg.ctrl_dt, cfg.episode_length_s, time.time() - t0,
                               first=i + 1 == every)
                t0 = time.time()
        state, t = jax.tree.map(lambda x: x[0], (state, t))

    t, commands, level = jax.device_get((t, state.command[:, 0], state.tile[:, 0]))
    fell, steps, walked = t["fell"], t["steps"], max(float(t["steps"].sum()), 1.0)
    speed = t["speed_sum"] / np.maximum(steps, 1)
    out = {"tier": policy.tier, "layout": layout, "episodes": episodes,
           "start_speed": float(start_speed), "randomize": randomize,
           "command": float(vx) if layout == "flat" else float(np.mean(commands)),
           "mean_speed": float(speed.mean()), "std_speed": float(speed.std()),
           "fall_rate": float(fell.mean()),
           "left_map_rate": float((~fell & (steps < cfg.max_steps)).mean()),
           "knee_in_range": float(t["knee_steps"].sum() / walked),
           "joint_speed_ok": float(t["slow_steps"].sum() / walked),
           "physics": engine_info(engine, env.mj_model)}
    if layout == "train":  # no curriculum and no auto-reset here: each robot stays on its level
        out["terrain_row"] = float(cfg.terrain.tier)  # the Table 2 row it trained on
        levels = range(cfg.terrain.train_levels)
        out["episodes_by_level"] = [int((level == i).sum()) for i in levels]
        out["falls_by_level"] = [int(((level == i) & fell).sum()) for i in levels]
    return out


TARGETS = {"flat_falls": 0.01, "knee_in_range": 0.99, "joint_speed_ok": 0.99, "edges_falls": 0.05}
"""The expert report's targets: falls on flat ground at the tier speed at most 1%, all four knees
inside Table 3's range and every joint within its motor's speed limit on at least 99% of the
steps, falls of the 'edges' robot at most 5% (and the speed: `speed_on_target`)."""


def speed_on_target(tier: float, speed: float) -> bool:
    """Flat-ground speed within 10% of the tier's; for the 3.5 m/s tier, at least 3.0 m/s."""
    return abs(speed - tier) <= 0.1 * tier if tier < TIERS[-1] else speed >= 3.0


def expert_report(path, episodes: int = 256, engine: str = "mjx",
                  workers: Optional[int] = None) -> dict:
    """The report of an expert: 'flat', speed tracking, knee range and joint speeds at the tier
    speed; 'train', falls on its own training terrain from rest; 'handover', the same starts with
    the trunk moving at HANDOVER_SPEED and the command the tier speed; in MJX also 'edges', flat
    ground at the tier speed with every randomised range at its harder end and a push at 5 s
    (the plain-MuJoCo engine has no randomised robots)."""
    run = partial(evaluate_expert, path, episodes, engine=engine, workers=workers)
    flat = run(layout="flat")
    report = {"flat": flat, "train": run(layout="train"),
              "handover": run(layout="train", command=flat["tier"], start_speed=HANDOVER_SPEED)}
    if engine == "mjx":
        report["edges"] = run(layout="flat", randomize="edges")
    return report


def print_expert_report(report: dict, episodes: int) -> None:
    flat, rough, handover = report["flat"], report["train"], report["handover"]
    print(f"expert {flat['tier']} m/s, {episodes} episodes of 10 s, deterministic policy, "
          f"exact observations; {physics_text(flat['physics'])}")
    print(f"  flat ground, command {flat['command']:.2f} m/s: mean forward speed "
          f"{flat['mean_speed']:.3f} +- {flat['std_speed']:.3f} m/s, falls {flat['fall_rate']:.3f}")
    print(f"  flat ground: all four knees inside their Table 3 range on {flat['knee_in_range']:.1%}"
          f" of the steps, every joint within its speed limit on {flat['joint_speed_ok']:.1%}")
    print(f"  own training terrain (Table 2's {rough['terrain_row']} m/s row, all levels): falls "
          f"{rough['fall_rate']:.3f}, mean speed {rough['mean_speed']:.3f} m/s at mean command "
          f"{rough['command']:.2f}")
    print("  falls by terrain level: " + ", ".join(
        f"{i}: {f}/{n}" for i, (f, n) in enumerate(zip(rough["falls_by_level"],
                                                       rough["episodes_by_level"]))))
    print(f"  own training terrain, handover (trunk starting at {HANDOVER_SPEED} m/s, command "
          f"{flat['tier']} m/s): falls {handover['fall_rate']:.3f}", flush=True)
    if "edges" in report:
        print(f"  flat ground, the 'edges' robot: falls {report['edges']['fall_rate']:.3f}",
              flush=True)


def speed_report(args: Args, out: Path) -> None:
    """speed_tracking.md / .json: the report of each of the four experts of --expert-dir, in the
    engine of --engine, with a yes / no per target (TARGETS, speed_on_target)."""
    reports = []
    for s in TIERS:
        report = expert_report(Path(args.expert_dir) / f"{s}" / "policy.msgpack",
                               args.expert_episodes, args.engine, args.workers)
        print_expert_report(report, args.expert_episodes)
        reports.append(report)
    physics = reports[0]["flat"]["physics"]
    yes = lambda ok: "yes" if ok else "no"  # noqa: E731
    levels = " / ".join(str(i) for i in range(len(reports[0]["train"]["falls_by_level"])))
    lines = [f"Speed tracking of the experts: {args.expert_episodes} episodes of 10 s each, "
             f"deterministic policy, exact observations. Physics: {physics_text(physics)}.", "",
             *md_head("Expert", "Flat: commanded (m/s)", "Flat: mean forward speed (m/s)",
                      "within 10%?", "Flat: falls", "<= 1%?", "Flat: knees in range (steps)",
                      ">= 99%?", "Flat: joint speeds within limits (steps)", ">= 99%?",
                      "Edges: falls", "<= 5%?", "Own terrain: Table 2 row (m/s)",
                      "Own terrain: falls", f"falls / episodes on level {levels}",
                      f"Own terrain, handover (starts at {HANDOVER_SPEED} m/s, commanded the tier "
                      "speed): falls")]
    for report in reports:
        flat, rough, handover = report["flat"], report["train"], report["handover"]
        s = flat["tier"]
        if "edges" in report:
            edges = report["edges"]["fall_rate"]
            edge_cells = [f"{edges:.1%}", yes(edges <= TARGETS["edges_falls"])]
        else:
            edge_cells = ["MJX only", "-"]
        by_level = " / ".join(f"{f}/{n}" for f, n in zip(rough["falls_by_level"],
                                                         rough["episodes_by_level"]))
        cells = [f"{s}", f"{s}", f"{flat['mean_speed']:.2f} +- {flat['std_speed']:.2f}",
                 yes(speed_on_target(s, flat["mean_speed"])),
                 f"{flat['fall_rate']:.1%}", yes(flat["fall_rate"] <= TARGETS["flat_falls"]),
                 f"{flat['knee_in_range']:.1%}",
                 yes(flat["knee_in_range"] >= TARGETS["knee_in_range"]),
                 f"{flat['joint_speed_ok']:.1%}",
                 yes(flat["joint_speed_ok"] >= TARGETS["joint_speed_ok"]), *edge_cells,
                 f"{rough['terrain_row']:g}", f"{rough['fall_rate']:.1%}", by_level,
                 f"{handover['fall_rate']:.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Flat: the tier's speed command from the first column of the flat map; knees in "
              "range: the share of the steps walked with all four calf joints inside Table 3's "
              "range; joint speeds: with every joint's speed within its motor's limit. Edges "
              "(MJX only: the plain-MuJoCo engine has one nominal model per map): the same walk "
              "with every randomised range at its harder end (EnvConfig.randomize 'edges': the "
              "lowest ground friction, the heaviest trunk, the weakest motors, the longest "
              "action delay) and one full-strength push at 5 s. Own terrain: the tier's training "
              "map, every level, the tier's random commands, from rest; its ground is the Table 2 "
              "row the expert last trained on (its own tier's, unless --env.terrain-tier). "
              f"Handover: the same starts, but the trunk already moving forward at "
              f"{HANDOVER_SPEED} m/s and the command the tier's speed, as when method 6's "
              "selector slows a running robot down."]
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed_tracking.md").write_text("\n".join(lines) + "\n")
    meta = {"engine": physics, "episodes": args.expert_episodes, "targets": TARGETS,
            "command": command_line(args), "commit": git_commit(),
            "date": datetime.date.today().isoformat()}
    (out / "speed_tracking.json").write_text(json.dumps(
        {"meta": meta, "experts": [{"tier": r["flat"]["tier"], **r} for r in reports]}, indent=1))
    print("\n".join(lines))


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------

def command_line(args: Args) -> str:
    """`python evaluate.py` with the flags whose values differ from the defaults."""
    words = ["python", "evaluate.py"]
    for f in dataclasses.fields(Args):
        value = getattr(args, f.name)
        if value == f.default:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            words.append(flag if value else "--no-" + flag[2:])
        else:
            words += [flag, *(str(v) for v in (value if isinstance(value, tuple) else (value,)))]
    return shlex.join(words)


def git_commit() -> str:
    """The checkout's commit, marked when files differ from it; 'unknown' outside git."""
    root = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + (" with uncommitted changes" if dirty else "")


def checked_selector(path, speeds: tuple[float, ...], command: str):
    """The selector of `path`, refused unless it drives the experts of `speeds`."""
    if not Path(path).is_file():
        raise ddqn_speed.CheckpointError(f"missing selector {path}: make it with `{command}`")
    sel = ddqn_speed.load_selector(path)
    if tuple(sel.speeds) != tuple(speeds):
        raise ddqn_speed.CheckpointError(f"{path} is a selector over the experts {list(sel.speeds)}"
                                         f", expected {list(speeds)}")
    return sel


def selector_source(args: Args, name: str) -> tuple[str, tuple[float, ...], str]:
    """(path, the experts it drives, the command that trains it) of selector `name`."""
    if name == "single":
        return (args.selector_single, (METHOD5_EXPERT,),
                f"python ddqn_speed.py --experts single --expert-speed {METHOD5_EXPERT}")
    if name == "four":
        return args.selector_four, TIERS, "python ddqn_speed.py"
    flags = ddqn_speed.SELECTOR_VARIANTS.get(name)
    make = "python ddqn_speed.py " + (shlex.join(flags) if flags else "<its flags>")
    return str(Path(args.selector_dir, name, "selector.msgpack")), TIERS, make


def installed_variants(selector_dir: str | Path = "assets/selectors") -> tuple[str, ...]:
    """The names of ddqn_speed.SELECTOR_VARIANTS, in its order, that have a selector.msgpack in
    <selector_dir>/<name>/ (what scripts/make_results.sh passes as --variants)."""
    return tuple(n for n in ddqn_speed.SELECTOR_VARIANTS
                 if Path(selector_dir, n, "selector.msgpack").is_file())


def all_methods(args: Args) -> tuple[int, ...]:
    """--methods, then 7, 8, ... for the --variants."""
    return tuple(args.methods) + tuple(range(7, 7 + len(args.variants)))


def method_description(method: int, variants: Sequence[str]) -> str:
    return METHODS[method] if method <= 6 else f"dual layer, selector '{variants[method - 7]}'"


@dataclass
class Policies:
    """The experts and the selectors of a run, loaded and checked."""

    experts: ddqn_speed.Experts
    actor_hidden: tuple[int, ...]
    sels: dict  # {name: {"params", "normalizer"}}
    specs: dict  # {name: SelectorSpec}
    checkpoints: dict  # {"expert 0.5" | "selector four" ...: sha256}
    same_experts: dict  # {selector: trained over these very expert files}
    trained_by: dict  # {selector: the command of its first training run}


def load_policies(args: Args, methods: Sequence[int]) -> Policies:
    """The four experts and the selectors `methods` need (one-line errors for missing or wrong
    files)."""
    experts, actor_hidden, files = ddqn_speed.load_experts(args.expert_dir, TIERS)
    pol = Policies(experts=experts, actor_hidden=actor_hidden, sels={}, specs={},
                   checkpoints={f"expert {f['speed']}": f["sha256"] for f in files},
                   same_experts={}, trained_by={})
    for name in dict.fromkeys(n for m in methods if (n := method_selector(m, args.variants))):
        path, speeds, make = selector_source(args, name)
        s = checked_selector(path, speeds, f"{make} --out-dir {Path(path).parent}")
        pol.sels[name] = {"params": s.params, "normalizer": s.normalizer}
        pol.specs[name] = selector_spec(s)
        pol.checkpoints[f"selector {name}"] = ddqn_speed.file_sha256(path)
        pol.same_experts[name] = ddqn_speed.same_experts(s.trained_over, files)
        pol.trained_by[name] = s.meta["runs"][0]["command"]
    for name, same in pol.same_experts.items():
        if not same:
            print(f"note: the '{name}' selector was trained over other expert files than those in "
                  f"{args.expert_dir} (sha256 differ); it drives these experts as they are")
    return pol


def run_methods(args: Args, pol: Policies, methods: Sequence[int], noise_seeds: Sequence[int],
                difficulty) -> Iterator[dict]:
    """One episode of every route of `methods` on the evaluation maps per noise seed (the maps,
    the engine and the compiled rollout built once), summarised; yields per seed {"results" (per
    method, `summarise`), "plan", "walk", "trace", "dist", "terrains", "cfg", "physics",
    "threads"}."""
    cfg = eval_env_config(args.noise_level, difficulty)
    env, params, terrains = eval_maps(cfg, args.seeds)
    plan = make_plan(methods, args.episodes, args.variants,
                     {n: spec.decision_steps for n, spec in pol.specs.items()})
    engine = (MujocoEngine(env, terrains, plan.route.size, args.workers)
              if args.engine == "mujoco" else None)
    physics = engine_info(args.engine, env.mj_model)
    threads = len(engine.chunks) if engine is not None else None
    episodes = run_rollout(env, plan, params, pol.experts, pol.actor_hidden, pol.sels, pol.specs,
                           args.chunks, noise_seeds, engine=engine)
    for noise_seed in noise_seeds:
        print(f"methods {list(methods)} x {len(args.seeds)} maps x {args.episodes} routes"
              f" = {plan.route.size * len(args.seeds)} robots, noise seed {noise_seed}"
              f"{difficulty_text(difficulty)}, {jax.devices()[0].platform}; "
              + physics_text(physics) + (f", {threads} threads" if engine is not None else ""),
              flush=True)
        walk, trace = next(episodes)  # the seed's episode runs here
        fell = walk.fell
        dist = route_distance(trace["start_x"], trace["qpos"][..., 0], trace["alive"])
        xy, walking = trace["qpos"][..., :2], trace["alive"]
        results = summarise(plan, dist, fell, walk.by_type, trace["command"], walking,
                            fall_tiles(terrains, xy, walking, fell, cfg.ctrl_dt),
                            tiles_entered(terrains, xy, walking), args.seeds,
                            {m: method_description(m, args.variants) for m in methods})
        yield {"results": results, "plan": plan, "walk": walk, "trace": trace, "dist": dist,
               "terrains": terrains, "cfg": cfg, "physics": physics, "threads": threads}


def run_meta(args: Args, pol: Policies, methods, physics: dict, threads, t0: float) -> dict:
    meta = {"seeds": list(args.seeds), "maps": len(args.seeds), "routes_per_map": args.episodes,
            "methods": list(methods), "variants": list(args.variants),
            "noise_level": args.noise_level, "engine": physics,
            "device": jax.devices()[0].device_kind, "checkpoints": pol.checkpoints,
            "selector_trained_over_these_experts": pol.same_experts,
            "selectors_trained_by": pol.trained_by, "command": command_line(args),
            "commit": git_commit(), "date": datetime.date.today().isoformat(),
            "wall_time_s": round(time.time() - t0, 1)}
    if threads is not None:  # the wall time's threads
        meta["threads"] = threads
    return meta


def evaluate(args: Args) -> dict:
    """Table 4 (and its breakdown and figures) into out_dir(args); returns the per-method
    results."""
    out = out_dir(args)
    t0 = time.time()
    methods = all_methods(args)
    pol = load_policies(args, methods)
    print("Table 4: ", end="")
    run, = run_methods(args, pol, methods, (args.noise_seed,), args.difficulty)
    results, plan, trace, fell = run["results"], run["plan"], run["trace"], run["walk"].fell
    meta = run_meta(args, pol, methods, run["physics"], run["threads"], t0)
    meta.update(noise_seed=args.noise_seed, difficulty=list(args.difficulty))
    out.mkdir(parents=True, exist_ok=True)
    text = write_table(results, out, meta)
    print()
    print(text)
    if args.figures:
        plot_table(results, out / "table4.png", run["physics"])
        caption = figure5(plan, trace, fell, run["terrains"], args.seeds, run["cfg"].ctrl_dt,
                          out / "figure5.png")
        print(f"figure 5: {caption}")
    if args.figures and args.figure4:
        figure4(args, out / "figure4.png")
    if args.track_speed:
        speed_report(args, out)
    print(f"wrote {out}/ in {time.time() - t0:.0f} s")
    return results


def out_dir(args: Args) -> Path:
    """--out, by default results/ (MJX) or results/mujoco/ (plain MuJoCo): the two engines'
    numbers never overwrite each other."""
    if args.out is not None:
        return Path(args.out)
    return Path("results", "mujoco") if args.engine == "mujoco" else Path("results")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    try:
        args = terrain_lib.parse_cli(Args, argv)
        go1_env.check_ranges(args)
        if not args.seeds or not (args.methods or args.variants):
            raise EnvError("--seeds and --methods (or --variants) each need at least one value")
        for name in args.variants:
            if name in ("four", "single") or not name.replace("_", "").replace("-", "").isalnum():
                raise EnvError(f"--variants {name!r}: a folder name of --selector-dir other than "
                               "'four' and 'single' (methods 6 and 5), e.g. "
                               + " ".join(ddqn_speed.SELECTOR_VARIANTS))
        if len(set(args.variants)) < len(args.variants):
            raise EnvError(f"--variants {' '.join(args.variants)}: each name once")
        if args.ablation and not args.ablation_seeds:
            raise EnvError("--ablation-seeds needs at least one seed")
        decisions = decisions_per_episode(eval_env_config())
        if decisions % args.chunks:
            raise EnvError(f"--chunks {args.chunks} must divide the {decisions} decisions")
        check_difficulty(args.difficulty)
    except (EnvError, TerrainError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(args: Args) -> None:
    try:
        if args.expert:
            if not Path(args.expert).is_file():
                raise ddqn_speed.CheckpointError(f"missing expert {args.expert}")
            print_expert_report(expert_report(args.expert, args.expert_episodes, args.engine,
                                              args.workers), args.expert_episodes)
        elif args.ablation:
            ablation(args)
        else:
            evaluate(args)
    except CHECKPOINT_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main(parse_args())
