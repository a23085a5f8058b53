"""Double-DQN speed selector: picks the Go1's speed command (and expert) every 0.4 s from its observation.

    python ddqn_speed.py                                   # method 6: four experts
    python ddqn_speed.py --experts single --expert-speed 2.5   # method 5: one expert runs every command

The upper layer of the paper (Zhang et al. 2024, §2.3, §2.5, Eq. 4): a Q-network maps the 235-dim
observation to the values of four speed commands, 0.5 / 1.5 / 2.5 / 3.5 m/s. Every 20 policy steps
(2.5 Hz) each robot takes the greedy (or, while exploring, a random) command; with `--experts four`
the frozen PPO expert of that tier drives the robot until the next decision, with `--experts single`
one expert executes whichever command was chosen. The reward of a decision is Eq. 4,
    R = exp(-sum_{i=1,2} (3.5 - v_i)^2 / sigma),
read as: v_1, v_2 are the robot's forward speeds along its heading over the two 0.2 s halves of
the 0.4 s window (README, "Reading Eq. 4"). A fall ends the episode without bootstrap; the 10 s
limit and leaving the map truncate (bootstrap). Double DQN (van Hasselt et al. 2016): the target
takes the online network's argmax and the target network's value of it.

Layout: Args -> containers -> Q-network -> DQN maths (epsilon, Double-DQN target, Huber, replay)
-> experts -> selector episodes -> make_train (jitted chunk) -> checkpoints -> main (host loop).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import sys
import textwrap
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

import go1_env
import ppo_expert
import terrain as terrain_lib
from go1_env import EnvConfig, EnvError, OBS_SIZE
from ppo_expert import MLP, CheckpointError, Normalizer, normalize, normalizer_init, normalizer_update
from terrain import TIERS, TERRAIN_TYPES, TerrainConfig, TerrainError

def training_map_seeds(terrain_seed: int, num_maps: int) -> tuple[int, ...]:
    """Map k of a selector run uses seed terrain_seed * num_maps + k."""
    return tuple(terrain_seed * num_maps + k for k in range(num_maps))


DECISION_STEPS = 20
"""Policy steps (0.02 s) per selector decision: 2.5 Hz, as in the paper."""


@dataclass(frozen=True)
class Args:
    """Train the speed selector with Double DQN over frozen PPO experts."""

    experts: Literal["four", "single"] = "four"
    """four: each command runs its own expert (method 6); single: --expert-speed's expert runs every
    command (method 5)."""
    expert_speed: float = 2.5
    """The expert of --experts single (m/s)."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/checkpoint.msgpack for each tier (ppo_expert.py --out-dir)."""
    iterations: int = 120
    """Training iterations; each is one 10 s episode (25 decisions) of every robot, then updates."""
    num_envs: int = 2048
    """Parallel robots; must divide by --num-maps."""
    num_maps: int = 4
    """Different 7x7 training maps, num_envs / num_maps robots on each."""
    terrain_seed: int = 0
    """Map k uses seed terrain_seed * num_maps + k; must stay below the evaluation seeds (1000)."""
    updates_per_iteration: int = 100
    """Gradient steps after each iteration's rollout."""
    batch_size: int = 4096
    """Transitions per gradient step."""
    buffer_size: int = 400_000
    """Replay capacity (transitions); oldest overwritten."""
    learning_starts: int = 2
    """Iterations of pure exploration before the first update."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.95
    """Discount per 0.4 s decision (an effective horizon of ~8 s of a 10 s episode)."""
    tau: float = 0.005
    """Polyak rate of the target network per update."""
    epsilon_start: float = 1.0
    """Initial exploration rate."""
    epsilon_end: float = 0.05
    """Final exploration rate."""
    exploration_fraction: float = 0.5
    """Fraction of the iterations over which epsilon decays linearly."""
    sigma: float = 8.0
    """sigma_tracking of Eq. 4 (m^2/s^2): rewards 1 / 0.78 / 0.37 / 0.11 for steady 3.5 / 2.5 / 1.5 / 0.5 m/s."""
    huber_delta: float = 1.0
    """Huber-loss threshold on the TD error."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    q_hidden: tuple[int, ...] = (512, 256, 128)
    """Q-network widths (ELU); the paper's Figure 2 is not legible, we mirror the experts."""
    seed: int = 1
    """Seed of the networks, the robots and exploration."""
    out_dir: Optional[str] = None
    """Where checkpoint.msgpack, log.csv, curve.png and the choice report go; default runs/ddqn_<experts>."""
    resume: Optional[str] = None
    """Selector checkpoint to continue from (same experts and network)."""
    iterations_per_chunk: int = 2
    """Iterations per jitted call."""
    checkpoint_every_s: float = 120.0
    """Wall-clock seconds between checkpoints."""
    report_episodes: int = 512
    """Greedy episodes on the training maps after training, for the chosen-speed report."""
    env: EnvConfig = field(default_factory=lambda: EnvConfig(
        tier=3.5, terrain=TerrainConfig(layout="eval"), auto_reset=False, command_curriculum=False,
        noise_level_min=0.0))
    """The environment: the paper's 7x7 mixed layout (its seed comes from --terrain-seed). Each
    episode's observation noise is drawn between none and the experts' training noise
    (--env.noise-level-min 0), so that the selector's choices hold from exact observations up;
    --env.noise-level-min None trains at the training noise only, as the selectors before the
    twelfth session did."""

    def __post_init__(self):
        terrain_lib.tier_row(self.expert_speed)
        if self.num_envs % self.num_maps:
            raise EnvError(f"--num-envs {self.num_envs} must divide by --num-maps {self.num_maps}")
        last_seed = self.terrain_seed * self.num_maps + self.num_maps - 1
        if self.terrain_seed < 0 or last_seed >= min(terrain_lib.EVAL_SEEDS):
            raise EnvError(f"training map seeds {self.terrain_seed * self.num_maps}..{last_seed} must lie in "
                           f"0..{min(terrain_lib.EVAL_SEEDS) - 1}, below the evaluation seeds")
        if self.buffer_size < self.num_envs:
            raise EnvError(f"--buffer-size {self.buffer_size} must hold at least one decision of every robot "
                           f"(--num-envs {self.num_envs})")
        if self.env.terrain.layout != "eval":
            raise EnvError("the selector trains on the paper's mixed layout: --env.terrain.layout eval")
        object.__setattr__(self, "env", dataclasses.replace(self.env, auto_reset=False))

    @property
    def map_seeds(self) -> tuple[int, ...]:
        return training_map_seeds(self.terrain_seed, self.num_maps)

    @property
    def decisions_per_iteration(self) -> int:
        return self.env.max_steps // DECISION_STEPS


# ----------------------------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------------------------

@struct.dataclass
class Replay:
    """Fixed-size ring buffer of transitions on the device."""

    obs: jax.Array  # [B, 235]
    action: jax.Array  # [B] int
    reward: jax.Array  # [B]
    next_obs: jax.Array  # [B, 235]
    terminal: jax.Array  # [B] 1.0 where the episode ended in a fall (no bootstrap)
    ptr: jax.Array  # [] next slot to write
    size: jax.Array  # [] filled slots


@struct.dataclass
class Experts:
    """Frozen PPO experts stacked on a leading tier axis (an argument of the jitted code)."""

    params: dict  # actor params, each leaf [K, ...]
    normalizer: Normalizer  # each leaf [K, ...]


@struct.dataclass
class TrainState:
    q_params: dict
    target_params: dict
    opt_state: optax.OptState
    normalizer: Normalizer
    replay: Replay
    env_state: go1_env.State  # [M, N/M] robots on M maps
    ep_return: jax.Array  # [M, N/M] selector return of the running episode
    key: jax.Array
    iteration: jax.Array  # []
    updates: jax.Array  # []


# ----------------------------------------------------------------------------------------------
# DQN maths: small named functions, each unit-tested
# ----------------------------------------------------------------------------------------------

def epsilon_at(iteration, total, start, end, fraction):
    """Linear decay from start to end over the first `fraction` of the iterations, then flat."""
    span = jnp.maximum(fraction * total, 1.0)
    return jnp.maximum(end, start + (end - start) * iteration / span)


def double_q_target(reward, terminal, q_next_online, q_next_target, gamma):
    """r + gamma (1 - terminal) Q_target(s', argmax_a Q_online(s', a)): Double DQN's target."""
    a_star = jnp.argmax(q_next_online, axis=-1)
    q_star = jnp.take_along_axis(q_next_target, a_star[..., None], axis=-1)[..., 0]
    return reward + gamma * (1.0 - terminal) * q_star


def huber(x, delta):
    a = jnp.abs(x)
    return jnp.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def eq4_reward(v1, v2, sigma, target=TIERS[-1]):
    """The paper's Eq. 4 over the two halves of a decision window."""
    return jnp.exp(-(jnp.square(target - v1) + jnp.square(target - v2)) / sigma)


def replay_init(capacity: int) -> Replay:
    return Replay(obs=jnp.zeros((capacity, OBS_SIZE)), action=jnp.zeros(capacity, jnp.int32),
                  reward=jnp.zeros(capacity), next_obs=jnp.zeros((capacity, OBS_SIZE)),
                  terminal=jnp.zeros(capacity), ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(buf: Replay, obs, action, reward, next_obs, terminal) -> Replay:
    """Write a batch of n transitions at ptr, wrapping around; n must not exceed the capacity."""
    cap = buf.obs.shape[0]
    n = obs.shape[0]
    idx = (buf.ptr + jnp.arange(n)) % cap
    return Replay(obs=buf.obs.at[idx].set(obs), action=buf.action.at[idx].set(action),
                  reward=buf.reward.at[idx].set(reward), next_obs=buf.next_obs.at[idx].set(next_obs),
                  terminal=buf.terminal.at[idx].set(terminal), ptr=(buf.ptr + n) % cap,
                  size=jnp.minimum(buf.size + n, cap))


def replay_sample(buf: Replay, key, batch: int) -> dict:
    idx = jax.random.randint(key, (batch,), 0, jnp.maximum(buf.size, 1))
    return {"obs": buf.obs[idx], "action": buf.action[idx], "reward": buf.reward[idx],
            "next_obs": buf.next_obs[idx], "terminal": buf.terminal[idx]}


# ----------------------------------------------------------------------------------------------
# Experts: loaded with the PPO loader, stacked, applied per robot
# ----------------------------------------------------------------------------------------------

def file_sha256(path) -> str:
    """Hex sha256 of a whole file: names the exact checkpoint a selector or a table came from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def expert_path(expert_dir, speed) -> Path:
    return Path(expert_dir) / f"{speed}" / "checkpoint.msgpack"


def same_experts(trained_over: list[dict], files: list[dict]) -> bool:
    """Whether `files` (as `load_experts` lists them) hold, for each expert speed a selector was
    trained over, the very checkpoint file it was trained over (same sha256)."""
    sha = {float(f["speed"]): f["sha256"] for f in files}
    return all(sha.get(float(f["speed"])) == f["sha256"] for f in trained_over)


def load_experts(expert_dir, speeds) -> tuple[Experts, tuple[int, ...], list[dict]]:
    """Load the experts of `speeds` (checking each file's tier and shapes) and stack them."""
    policies, files = [], []
    for speed in speeds:
        path = expert_path(expert_dir, speed)
        if not path.is_file():
            raise CheckpointError(f"missing expert {path}: train it with "
                                  f"`python ppo_expert.py --speed {speed} --out-dir {path.parent}`")
        policies.append(ppo_expert.load_policy(path, expect_tier=speed))
        files.append({"speed": speed, "path": str(path),
                      "sha256": file_sha256(path)})
    hidden = {p.actor_hidden for p in policies}
    if len(hidden) != 1:
        raise CheckpointError(f"experts have different network widths {sorted(hidden)}; they must match to be stacked")
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    experts = Experts(params=jax.tree.map(stack, *[p.params for p in policies]),
                      normalizer=jax.tree.map(stack, *[p.normalizer for p in policies]))
    return experts, policies[0].actor_hidden, files


def stacked_action(actor_hidden, experts: Experts, which, obs):
    """Each robot's action from its own expert: obs [N, 235], which [N] int -> [N, 12].

    Every expert runs on every robot and the chosen row is kept: K small MLPs cost less than
    gathering a parameter set per robot."""
    act = partial(ppo_expert.policy_action, actor_hidden)
    all_actions = jax.vmap(act, (0, 0, None))(experts.params, experts.normalizer, obs)  # [K, N, 12]
    return jnp.take_along_axis(all_actions, which[None, :, None], axis=0)[0]


# ----------------------------------------------------------------------------------------------
# Selector episodes on several maps
# ----------------------------------------------------------------------------------------------

def stack_params(params_list):
    """EnvParams of several maps of one layout, stacked on a leading map axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)


def over_maps(fn, robot_axes, map_axes=None):
    """vmap over the robots of a map (robot_axes), then over maps (map_axes, default all 0)."""
    return jax.vmap(jax.vmap(fn, robot_axes), map_axes if map_axes is not None else (0,) * len(robot_axes))


def tile_type_under(env: go1_env.Go1Env, params: go1_env.EnvParams, xy) -> jax.Array:
    """Terrain type index of the tile under xy; the border counts as flat."""
    i, j, inside = terrain_lib.tile_of(xy, env.cfg.terrain.tile_size, env.tiles_shape)
    return jnp.where(inside, params.tile_types[i, j], terrain_lib.FLAT)


def decision_window(env: go1_env.Go1Env, actor_hidden, params, experts: Experts, state: go1_env.State,
                    action, single_tier: Optional[int], sigma: float):
    """Run one 0.4 s window for one robot after it chose `action` (a tier index).

    Returns the new state and (reward, next_obs, terminal, ended): the robot's position is frozen at
    the end of its episode, so a fall stops its distance where it fell."""
    speeds = jnp.asarray(TIERS)
    state = env.set_command(state, speeds[action])
    which = action if single_tier is None else jnp.asarray(single_tier)
    yaw = go1_env.yaw_of(state.data.qpos[3:7])
    heading = jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
    start = state.data.qpos[:2]

    def body(carry, t):
        state, ended, fell, pos, final_obs, half = carry
        a = stacked_action(actor_hidden, experts, which[None], state.obs[None])[0]
        state = env.step(params, state, a)
        now_ended = ~ended & (state.terminated | state.truncated)
        pos = jnp.where(ended, pos, state.data.qpos[:2])
        final_obs = jnp.where(ended, final_obs, state.obs)
        fell = fell | (now_ended & state.terminated)
        ended = ended | now_ended
        half = jnp.where(t == DECISION_STEPS // 2 - 1, pos, half)
        return (state, ended, fell, pos, final_obs, half), None

    init = (state, jnp.zeros((), bool), jnp.zeros((), bool), start, state.obs, start)
    (state, ended, fell, pos, final_obs, half), _ = jax.lax.scan(body, init, jnp.arange(DECISION_STEPS))
    dt_half = DECISION_STEPS // 2 * env.cfg.ctrl_dt
    v1 = jnp.dot(half - start, heading) / dt_half
    v2 = jnp.dot(pos - half, heading) / dt_half
    reward = eq4_reward(v1, v2, sigma)
    return state, (reward, final_obs, fell.astype(jnp.float32), ended, 0.5 * (v1 + v2))


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------

def make_train(args: Args, env: go1_env.Go1Env, actor_hidden):
    q_net = MLP(tuple(args.q_hidden), len(TIERS))
    optimizer = optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.adam(args.learning_rate))
    m, n = args.num_maps, args.num_envs // args.num_maps
    # --experts single loads one expert: its row in the stack is 0, whatever its tier
    single = None if args.experts == "four" else 0
    reset = over_maps(env.reset, (None, 0))
    reset_where = over_maps(env.reset_where, (None, 0, 0))
    # the experts are shared by every robot of every map
    window = over_maps(lambda p, ex, s, a: decision_window(env, actor_hidden, p, ex, s, a, single, args.sigma),
                       (None, None, 0, 0), (0, None, 0, 0))
    type_under = over_maps(lambda p, xy: tile_type_under(env, p, xy), (None, 0))

    def q_values(params, norm, obs):
        return q_net.apply({"params": params}, normalize(norm, obs))

    def init(key, env_params) -> TrainState:
        key, k_q, k_env = jax.random.split(key, 3)
        q_params = q_net.init(k_q, jnp.zeros((1, OBS_SIZE)))["params"]
        env_state = reset(env_params, jax.random.split(k_env, m * n).reshape(m, n, -1))
        return TrainState(q_params=q_params, target_params=q_params, opt_state=optimizer.init(q_params),
                          normalizer=normalizer_init(), replay=replay_init(args.buffer_size),
                          env_state=env_state, ep_return=jnp.zeros((m, n)), key=key,
                          iteration=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32))

    def rollout(ts: TrainState, env_params, experts: Experts, eps):
        def decide(carry, key):
            env_state, ep_return, replay = carry
            k_explore, k_rand = jax.random.split(key)
            obs = env_state.obs  # [M, N, 235]
            greedy = jnp.argmax(q_values(ts.q_params, ts.normalizer, obs), axis=-1)
            random = jax.random.randint(k_rand, greedy.shape, 0, len(TIERS))
            action = jnp.where(jax.random.uniform(k_explore, greedy.shape) < eps, random, greedy)
            kind = type_under(env_params, env_state.data.qpos[..., :2])
            env_state, (reward, next_obs, terminal, ended, speed) = window(env_params, experts, env_state, action)
            flat = lambda x: x.reshape((m * n,) + x.shape[2:])  # noqa: E731
            replay = replay_add(replay, flat(obs), flat(action), flat(reward), flat(next_obs), flat(terminal))
            ep_return = ep_return + reward
            finished = jnp.where(ended, ep_return, 0.0)
            env_state = reset_where(env_params, env_state, ended)
            ep_return = jnp.where(ended, 0.0, ep_return)
            info = {"reward": reward.mean(), "speed": speed.mean(), "ended": ended.sum(),
                    "falls": terminal.sum(), "finished_return": finished.sum(),
                    "choices": jax.nn.one_hot(kind, len(TERRAIN_TYPES)).reshape(-1, len(TERRAIN_TYPES)).T
                    @ jax.nn.one_hot(action, len(TIERS)).reshape(-1, len(TIERS))}
            return (env_state, ep_return, replay), (obs, info)

        key, k_roll = jax.random.split(ts.key)
        (env_state, ep_return, replay), (obs, info) = jax.lax.scan(
            decide, (ts.env_state, ts.ep_return, ts.replay), jax.random.split(k_roll, args.decisions_per_iteration))
        ts = ts.replace(env_state=env_state, ep_return=ep_return, replay=replay, key=key)
        return ts, obs, info

    def td_loss(params, target_params, norm, batch):
        q = q_values(params, norm, batch["obs"])
        q_a = jnp.take_along_axis(q, batch["action"][:, None], axis=-1)[:, 0]
        target = double_q_target(batch["reward"], batch["terminal"], q_values(params, norm, batch["next_obs"]),
                                 q_values(target_params, norm, batch["next_obs"]), args.gamma)
        td = q_a - jax.lax.stop_gradient(target)
        return huber(td, args.huber_delta).mean(), q_a.mean()

    def learn(ts: TrainState):
        def one(carry, key):
            params, target, opt_state = carry
            batch = replay_sample(ts.replay, key, args.batch_size)
            (loss, q_mean), grads = jax.value_and_grad(td_loss, has_aux=True)(params, target, ts.normalizer, batch)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            target = optax.incremental_update(params, target, args.tau)
            return (params, target, opt_state), (loss, q_mean)

        key, k_upd = jax.random.split(ts.key)
        (params, target, opt_state), (loss, q_mean) = jax.lax.scan(
            one, (ts.q_params, ts.target_params, ts.opt_state), jax.random.split(k_upd, args.updates_per_iteration))
        ts = ts.replace(q_params=params, target_params=target, opt_state=opt_state, key=key,
                        updates=ts.updates + args.updates_per_iteration)
        return ts, loss.mean(), q_mean.mean()

    def iteration(ts: TrainState, env_params, experts: Experts):
        eps = epsilon_at(ts.iteration, args.iterations, args.epsilon_start, args.epsilon_end, args.exploration_fraction)
        ts, obs, info = rollout(ts, env_params, experts, eps)
        learning = ts.iteration >= args.learning_starts
        nan = jnp.full((), jnp.nan)
        ts, loss, q_mean = jax.lax.cond(learning, learn, lambda ts: (ts, nan, nan), ts)
        # the normaliser's statistics follow the data but change slowly once it holds many samples
        ts = ts.replace(normalizer=normalizer_update(ts.normalizer, obs), iteration=ts.iteration + 1)
        ended = info["ended"].sum()
        choices = info["choices"].sum(0)  # [types, tiers]
        metrics = {
            "charts/episodic_return": info["finished_return"].sum() / jnp.maximum(ended, 1),
            "charts/episodes": ended,
            "charts/epsilon": eps,
            "charts/decision_reward": info["reward"].mean(),
            "episode/fall_rate": info["falls"].sum() / jnp.maximum(ended, 1),
            "speed/forward": info["speed"].mean(),
            "losses/td_loss": loss,
            "losses/q_values": q_mean,
            "choices": choices,
        }
        return ts, metrics

    @partial(jax.jit, donate_argnums=0)
    def train_chunk(ts: TrainState, env_params, experts: Experts):
        return jax.lax.scan(lambda ts, _: iteration(ts, env_params, experts), ts, None,
                            length=args.iterations_per_chunk)

    return jax.jit(init), train_chunk


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------

FORMAT = "dual-layer-go1/ddqn-selector/1"
REPLAY_SAVE_LIMIT = 256 * 2**20  # bytes; a larger replay buffer is not saved (resume refills it)


def save_checkpoint(path, args: Args, ts: TrainState, files: list[dict], env_steps: int, wall: float) -> None:
    to_np = ppo_expert.to_numpy
    ppo_expert.write_blob(path, {
        "format": FORMAT,
        "experts": args.experts,
        "expert_speed": float(args.expert_speed),
        "expert_files": json.dumps(files),
        "net": json.dumps({"obs_size": OBS_SIZE, "actions": list(TIERS), "q_hidden": list(args.q_hidden),
                           "activation": "elu"}),
        "args": json.dumps(dataclasses.asdict(args)),
        "iteration": int(ts.iteration), "updates": int(ts.updates),
        "env_steps": int(env_steps), "wall_time": float(wall),
        "q_params": serialization.to_state_dict(to_np(ts.q_params)),
        "target_params": serialization.to_state_dict(to_np(ts.target_params)),
        "opt_state": serialization.to_state_dict(to_np(ts.opt_state)),
        "normalizer": serialization.to_state_dict(to_np(ts.normalizer)),
        "key": np.asarray(ts.key),
    })
    extra = {"format": FORMAT + "/state", "iteration": int(ts.iteration),
             "env_state": to_np(go1_env.compact_state(ts.env_state)), "ep_return": np.asarray(ts.ep_return)}
    replay_bytes = sum(x.nbytes for x in jax.tree.leaves(ts.replay))
    if replay_bytes <= REPLAY_SAVE_LIMIT:
        extra["replay"] = serialization.to_state_dict(to_np(ts.replay))
    ppo_expert.write_blob(Path(path).with_name("trainstate.msgpack"), extra)


@dataclass(frozen=True)
class Selector:
    """A trained selector, rebuilt from its checkpoint alone."""

    params: dict
    normalizer: Normalizer
    q_hidden: tuple[int, ...]
    experts: str
    expert_speed: float
    expert_files: list
    map_seeds: tuple[int, ...]  # terrain seeds it trained on

    def q_values(self, obs):
        return MLP(self.q_hidden, len(TIERS)).apply({"params": self.params}, normalize(self.normalizer, obs))


def read_selector_blob(path) -> dict:
    """The checkpoint's payload, refused unless it is a selector checkpoint."""
    payload = ppo_expert.read_blob(path)
    if payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {payload.get('format')!r}, expected {FORMAT!r}")
    return payload


def load_selector(path) -> Selector:
    payload = read_selector_blob(path)
    net = json.loads(payload["net"])
    if net["obs_size"] != OBS_SIZE or tuple(net["actions"]) != TIERS:
        raise CheckpointError(f"{path} maps {net['obs_size']} observations to speeds {net['actions']}; "
                              f"this code uses {OBS_SIZE} -> {list(TIERS)}")
    norm = payload["normalizer"]
    saved = json.loads(payload["args"])
    return Selector(params=jax.tree.map(jnp.asarray, payload["q_params"]),
                    normalizer=Normalizer(mean=jnp.asarray(norm["mean"]), var=jnp.asarray(norm["var"]),
                                          count=jnp.asarray(norm["count"])),
                    q_hidden=tuple(net["q_hidden"]), experts=payload["experts"],
                    expert_speed=float(payload["expert_speed"]), expert_files=json.loads(payload["expert_files"]),
                    map_seeds=training_map_seeds(saved["terrain_seed"], saved["num_maps"]))


def restore(path, args: Args, ts: TrainState, files: list[dict], env_params) -> tuple[TrainState, dict]:
    payload = read_selector_blob(path)
    saved_args = json.loads(payload["args"])
    diff = [f"{k}: {saved_args.get(k)} vs {v}" for k, v in
            (("experts", args.experts), ("q_hidden", list(args.q_hidden)), ("num_envs", args.num_envs),
             ("num_maps", args.num_maps)) if saved_args.get(k) != v]
    if args.experts == "single" and float(payload["expert_speed"]) != args.expert_speed:
        diff.append(f"expert_speed: {payload['expert_speed']} vs {args.expert_speed}")
    if not same_experts(json.loads(payload["expert_files"]), files):
        diff.append("the expert checkpoints are not the ones it was trained over")
    if diff:
        raise CheckpointError(f"cannot resume {path}: it differs from this run in " + "; ".join(diff))
    fs = serialization.from_state_dict
    ts = ts.replace(q_params=jax.tree.map(jnp.asarray, fs(ts.q_params, payload["q_params"])),
                    target_params=jax.tree.map(jnp.asarray, fs(ts.target_params, payload["target_params"])),
                    opt_state=jax.tree.map(jnp.asarray, fs(ts.opt_state, payload["opt_state"])),
                    normalizer=jax.tree.map(jnp.asarray, fs(ts.normalizer, payload["normalizer"])),
                    key=jnp.asarray(payload["key"], ts.key.dtype),
                    iteration=jnp.asarray(payload["iteration"], jnp.int32),
                    updates=jnp.asarray(payload["updates"], jnp.int32))
    extra_path = Path(path).with_name("trainstate.msgpack")
    if extra_path.is_file():
        extra = ppo_expert.read_blob(extra_path)
        if extra.get("iteration") == payload["iteration"] and not go1_env.missing_state_fields(extra["env_state"]):
            m, n = args.num_maps, args.num_envs // args.num_maps
            compact = {k: np.asarray(v).reshape((m * n,) + np.asarray(v).shape[2:])
                       for k, v in extra["env_state"].items()}
            states = [go1_env.expand_state(jax.tree.map(lambda x: x[k], env_params),
                                           {kk: v[k * n:(k + 1) * n] for kk, v in compact.items()})
                      for k in range(m)]
            ts = ts.replace(env_state=jax.tree.map(lambda *xs: jnp.stack(xs), *states),
                            ep_return=jnp.asarray(extra["ep_return"]))
            if "replay" in extra:
                ts = ts.replace(replay=jax.tree.map(jnp.asarray, fs(ts.replay, extra["replay"])))
            else:
                print("note: the replay buffer was too large to save; it refills from now on")
    return ts, payload


# ----------------------------------------------------------------------------------------------
# Host loop
# ----------------------------------------------------------------------------------------------

def choice_report(choices: np.ndarray, out: Path, title: str) -> str:
    """Table (markdown) and stacked-bar PNG of the chosen speeds per terrain type; returns the table."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = ["| terrain type | decisions | " + " | ".join(f"{s} m/s" for s in TIERS) + " | mean command (m/s) |",
             "|---|---|" + "---|" * len(TIERS) + "---|"]
    rows = []
    for k, name in enumerate(TERRAIN_TYPES):
        total = choices[k].sum()
        if total == 0:
            continue
        frac = choices[k] / total
        rows.append((name, frac))
        lines.append(f"| {name if name != 'flat' else 'flat border'} | {int(total)} | "
                     + " | ".join(f"{f:.1%}" for f in frac) + f" | {np.dot(frac, TIERS):.2f} |")
    table = "\n".join(lines)
    (out / "choices.md").write_text(f"{title}\n\n{table}\n")
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    left = np.zeros(len(rows))
    colors = plt.cm.viridis(np.linspace(0.15, 0.9, len(TIERS)))
    for t, speed in enumerate(TIERS):
        vals = np.array([frac[t] for _, frac in rows])
        ax.barh([name if name != "flat" else "flat border" for name, _ in rows], vals, left=left,
                color=colors[t], label=f"{speed} m/s")
        left += vals
    ax.set(xlabel="fraction of decisions", xlim=(0, 1))
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    ax.legend(ncol=4, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(out / "choices.png")
    plt.close(fig)
    return table


def make_maps(args: Args):
    env, first = go1_env.make_env(args.env, seed=args.map_seeds[0])
    params = [first] + [env.make_params(terrain_lib.make_terrain(
        dataclasses.replace(args.env.terrain, seed=s))) for s in args.map_seeds[1:]]
    return env, stack_params(params)


def train(args: Args) -> Path:
    out = Path(args.out_dir or f"runs/ddqn_{args.experts}")
    out.mkdir(parents=True, exist_ok=True)
    ckpt, csv_path = out / "checkpoint.msgpack", out / "log.csv"
    speeds = TIERS if args.experts == "four" else (terrain_lib.tier_row(args.expert_speed).speed,)
    experts, actor_hidden, files = load_experts(args.expert_dir, speeds)
    env, env_params = make_maps(args)
    init, train_chunk = make_train(args, env, actor_hidden)
    t0 = time.time()
    ts = init(jax.random.PRNGKey(args.seed), env_params)
    env_steps, wall_before = 0, 0.0
    if args.resume:
        ts, payload = restore(args.resume, args, ts, files, env_params)
        env_steps, wall_before = payload["env_steps"], payload["wall_time"]
        print(f"resumed {args.resume} at iteration {int(ts.iteration)}")
    n_iters = math.ceil(args.iterations / args.iterations_per_chunk) * args.iterations_per_chunk
    rows = []
    start = int(ts.iteration)
    if args.resume and csv_path.is_file():
        rows = [r for r in csv.DictReader(open(csv_path)) if int(r["iteration"]) < start]
    steps_per_iter = args.num_envs * args.decisions_per_iteration * DECISION_STEPS
    print(f"DDQN selector ({args.experts} expert{'s' if args.experts == 'four' else ' ' + str(args.expert_speed)}): "
          f"{args.num_envs} robots on {args.num_maps} maps (seeds {list(args.map_seeds)}), {n_iters} iterations of "
          f"{args.decisions_per_iteration} decisions ({steps_per_iter:,} env steps each), "
          f"{args.updates_per_iteration} updates of {args.batch_size} per iteration")
    last_ckpt, first = time.time(), True
    saved = f"{args.resume} (iteration {start})" if args.resume else None  # last checkpoint of this run
    it = start
    stop = ppo_expert.install_stop_handler()
    while it < n_iters and not stop:
        t = time.time()
        new_ts, metrics = train_chunk(ts, env_params, experts)
        metrics = jax.device_get(metrics)
        dt = time.time() - t
        if first:
            print(f"first chunk (compile + run): {dt:.1f} s")
            first = False
        learned = np.arange(it, it + args.iterations_per_chunk) >= args.learning_starts
        if not bool(ppo_expert.all_finite(new_ts.q_params)) or not np.isfinite(metrics["losses/td_loss"][learned]).all():
            sys.exit(f"error: NaN in the TD loss or Q-network during iterations {it}..{it + args.iterations_per_chunk - 1}; "
                     f"training stopped, last good checkpoint: {saved or 'none written yet'}")
        ts = new_ts
        sps = steps_per_iter * args.iterations_per_chunk / dt
        for i in range(args.iterations_per_chunk):
            env_steps += steps_per_iter
            row = {"iteration": it + i, "env_steps": env_steps, "charts/SPS": sps}
            row.update({k: float(v[i]) for k, v in metrics.items() if k != "choices"})
            for k, name in enumerate(TERRAIN_TYPES):
                tot = max(metrics["choices"][i][k].sum(), 1)
                for j, s in enumerate(TIERS):
                    row[f"choice/{name}/{s}"] = float(metrics["choices"][i][k][j] / tot)
            rows.append(row)
        it += args.iterations_per_chunk
        ppo_expert.write_csv(csv_path, rows)
        r = rows[-1]
        eta = (n_iters - it) * steps_per_iter / sps
        td = f"{r['losses/td_loss']:.4f}" if np.isfinite(r["losses/td_loss"]) else "- (learning starts later)"
        print(f"it {it:4d}/{n_iters} | eps {r['charts/epsilon']:.2f} | return {r['charts/episodic_return']:6.2f} | "
              f"R/decision {r['charts/decision_reward']:.3f} | speed {r['speed/forward']:.2f} m/s | "
              f"falls {r['episode/fall_rate']:.3f} | td {td} | SPS {sps:,.0f} | "
              f"ETA {ppo_expert._fmt_eta(eta)}", flush=True)
        wall = wall_before + time.time() - t0
        if time.time() - last_ckpt > args.checkpoint_every_s or it >= n_iters or stop:
            save_checkpoint(ckpt, args, ts, files, env_steps, wall)
            saved = f"{ckpt} (iteration {it})"
            last_ckpt = time.time()
    ppo_expert.plot_curve(csv_path, out / "curve.png",
                          f"DDQN selector ({args.experts}): mean selector episode return (Eq. 4)")
    if args.report_episodes > 0:
        choices = greedy_choices(args, env, env_params, experts, actor_hidden, ts)
        table = choice_report(choices, out, f"Chosen speed per terrain type, greedy selector ({args.experts}), "
                                            f"{args.report_episodes} episodes on the training maps")
        print(table)
    print(f"done: {env_steps:,} env steps in {wall_before + time.time() - t0:.0f} s, checkpoint {saved or 'none written'}")
    return ckpt


def greedy_choices(args: Args, env, env_params, experts, actor_hidden, ts: TrainState) -> np.ndarray:
    """Counts [types, tiers] of greedy choices over report_episodes fresh episodes (no exploration)."""
    n = args.num_maps * max(1, args.report_episodes // args.num_maps)
    report = dataclasses.replace(args, num_envs=n, buffer_size=n, iterations=1, learning_starts=10**9,
                                 iterations_per_chunk=1, epsilon_start=0.0, epsilon_end=0.0)
    init, chunk = make_train(report, env, actor_hidden)
    rts = init(jax.random.PRNGKey(args.seed + 12345), env_params)
    copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731  (the chunk donates its input)
    rts = rts.replace(q_params=copy(ts.q_params), target_params=copy(ts.q_params), normalizer=copy(ts.normalizer))
    _, metrics = chunk(rts, env_params, experts)
    return np.asarray(jax.device_get(metrics["choices"]))[0]


if __name__ == "__main__":
    import tyro

    try:
        train(tyro.cli(Args))
    except (EnvError, TerrainError, CheckpointError) as e:
        sys.exit(f"error: {e}")
