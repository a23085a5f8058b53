"""Double-DQN speed selector: every 0.4 s it picks the Go1's speed command, and so its expert.

    python ddqn_speed.py                    # method 6, into runs/ddqn_four
    python ddqn_speed.py --experts single   # method 5 (the 2.5 m/s expert), into runs/ddqn_single

The upper layer of Zhang et al., "Dual-Layer Reinforcement Learning for Quadruped Robot Locomotion
and Speed Control in Complex Environments", Appl. Sci. 14(19):8697, 2024 (§2.3, §2.5, Eq. 4): a
Q-network maps the 235-dim observation to the values of four speed commands, 0.5 / 1.5 / 2.5 /
3.5 m/s. Every 20 policy steps (2.5 Hz) each robot takes the greedy (while exploring, a random)
command, and the frozen PPO expert of that speed drives it until the next decision (with
`--experts single`, one expert runs every command). A decision's reward is Eq. 4,
R = exp(-sum_i (3.5 - v_i)^2 / sigma), v_1, v_2 the forward speeds over the window's two halves.
Double DQN (van Hasselt et al. 2016): the online network's argmax, the target network's value.

Beyond the paper, which gives neither DQN settings nor widths: a fall ends an episode without
bootstrap, the 10 s limit truncates; Huber loss, a Polyak target, linear epsilon; the experts'
widths (512, 256, 128, ELU) on normalised inputs; each episode's observation noise drawn between
none and the training noise (SELECTOR_RECIPES); four 7x7 maps of the paper's mixed layout; and
--look-ahead-m, --decision-steps, --fall-penalty (dual_layer.policy.SELECTOR_VARIANTS). Outputs:
checkpoint.msgpack + envstate.msgpack (for --resume), selector.msgpack, log.csv, curve.png,
choices.md / .png (the greedy choice per terrain type).

Layout: Args -> containers -> DQN maths -> the decision window -> make_train (one jitted
iteration: episodes, replay, updates) -> checkpoints -> train (the host loop) -> main.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import go1_env
import terrain as terrain_lib
from dual_layer import run as run_lib
from dual_layer.policy import (DECISION_STEPS, MLP, Experts, Normalizer, dual_layer_step,
                               load_experts, look_ahead_points, normalizer_init, normalizer_update,
                               q_values, same_experts, save_selector, selector_description,
                               selector_obs)
from dual_layer.routes import choice_report, stacked_maps
from dual_layer.run import CheckpointError
from go1_env import EnvConfig, EnvError, OBS_SIZE
from terrain import TERRAIN_TYPES, TIERS, TerrainConfig

LOOK_AHEAD = (0.1, (-0.15, 0.0, 0.15))
"""--look-ahead-m's scan: a point every 0.1 m along the heading on three lines, the feet's tracks
and the centre (m to the left of the trunk's centre line)."""

SELECTOR_RECIPES = {
    "four": {"noise_level_min": 0.0},  # method 6: noise over [0, 1] x the training noise
    "single": {"noise_level_min": None},  # method 5: the experts' training noise throughout
}
"""Each selector kind's env settings: `python ddqn_speed.py --experts <kind>` trains its recipe,
that of the shipped selector of that kind."""


@dataclass(frozen=True)
class Args:
    """Train the speed selector with Double DQN over frozen PPO experts. The defaults are the
    recipe of the --experts kind: `--experts single --help` shows the single-expert selector's."""

    experts: Literal["four", "single"] = "four"
    """four: each command runs its expert (method 6); single: --expert-speed's runs all (5)."""
    expert_speed: float = 2.5
    """The expert of --experts single (m/s); 2.5 is method 5's."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/policy.msgpack for each expert (ppo_expert.py's --out-dir)."""
    iterations: int = 40
    """Training iterations: one 10 s episode (25 decisions) of every robot, then the updates."""
    num_envs: int = 4096
    """Parallel robots; must divide by --num-maps."""
    num_maps: int = 4
    """Training maps, num_envs / num_maps robots each; map k has seed --env.terrain.seed + k."""
    updates_per_iteration: int = 250
    """Gradient steps after each iteration's rollout."""
    batch_size: int = 4096
    """Transitions per gradient step."""
    buffer_size: int = 400_000
    """Replay capacity (transitions, 1.9 KB each); the oldest are overwritten."""
    learning_starts: int = 2
    """Iterations of exploration only before the first update."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.95
    """Discount per 0.4 s decision (an effective horizon of about 8 s of a 10 s episode)."""
    tau: float = 0.005
    """Polyak rate of the target network per update."""
    epsilon_start: float = 1.0
    """Initial exploration rate."""
    epsilon_end: float = 0.05
    """Final exploration rate."""
    exploration_fraction: float = 0.5
    """Fraction of --iterations over which epsilon decays linearly."""
    sigma: float = 8.0
    """sigma of Eq. 4 (m^2/s^2): steady 3.5 / 2.5 / 1.5 / 0.5 m/s earn 1 / 0.78 / 0.37 / 0.11."""
    decision_steps: int = DECISION_STEPS
    """Policy steps (0.02 s) per decision: 20 = the paper's 2.5 Hz; --gamma discounts one."""
    look_ahead_m: float = 0.0
    """Reach of the selector's own height scan along the heading (m), appended to its 235
    observations (LOOK_AHEAD); 0 = the paper's observation, whose scan reaches 0.8 m ahead."""
    fall_penalty: float = 0.0
    """Subtracted from the reward of the decision in which the robot falls; 0 = Eq. 4 alone."""
    huber_delta: float = 1.0
    """Huber-loss threshold on the TD error."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip."""
    q_hidden: tuple[int, ...] = (512, 256, 128)
    """Q-network widths (ELU)."""
    seed: int = 1
    """Seed of the networks, the robots and exploration."""
    out_dir: Optional[str] = None
    """Output folder; None = runs/ddqn_<experts>, or with --resume the checkpoint's folder."""
    resume: Optional[str] = None
    """checkpoint.msgpack to continue, with the flags it trained with; --iterations may grow."""
    overwrite: bool = False
    """Replace the run that --out-dir already holds."""
    allow_cpu: bool = False
    """Train even without a GPU or TPU (slow: use a small --num-envs)."""
    checkpoint_every_s: float = 120.0
    """Wall-clock seconds between checkpoints (s); the last iteration is always checkpointed."""
    report_episodes: int = 512
    """Robots of the greedy choice report after training (on the training maps); 0 = none."""
    dry_run: bool = False
    """Check the flags and the run folder, print 'start', 'resume' or 'done' and exit."""
    env: EnvConfig = field(default_factory=lambda: recipe("four").env)
    """The environment: the paper's 7x7 mixed layout; each episode's observation noise drawn
    between --env.noise-level-min and --env.noise-level x the experts' training noise."""

    RANGES: ClassVar[dict[str, tuple[float, float]]] = dict(
        expert_speed=(min(TIERS), max(TIERS)), iterations=(1, 100_000), num_envs=(1, 1_048_576),
        num_maps=(1, 64), updates_per_iteration=(1, 100_000), batch_size=(1, 1_048_576),
        buffer_size=(1, 10_000_000), learning_starts=(0, 100_000), learning_rate=(1e-7, 1.0),
        gamma=(0.0, 1.0), tau=(0.0, 1.0), epsilon_start=(0.0, 1.0), epsilon_end=(0.0, 1.0),
        exploration_fraction=(0.0, 1.0), sigma=(1e-3, 1e3), decision_steps=(2, 500),
        look_ahead_m=(0.0, 10.0), fall_penalty=(0.0, 1000.0), huber_delta=(1e-6, 1e6),
        max_grad_norm=(1e-6, 1e6),
        q_hidden=(1, 8192), seed=(0, 2**31 - 1), checkpoint_every_s=(0.0, 604_800.0),
        report_episodes=(0, 1_048_576))

    @property
    def speeds(self) -> tuple[float, ...]:
        """The experts the selector hands the robot to."""
        return TIERS if self.experts == "four" else (terrain_lib.tier_row(self.expert_speed).speed,)

    @property
    def map_seeds(self) -> tuple[int, ...]:
        return tuple(self.env.terrain.seed + k for k in range(self.num_maps))

    @property
    def decisions_per_iteration(self) -> int:
        return self.env.max_steps // self.decision_steps

    @property
    def look_ahead_points(self) -> np.ndarray:
        """[K, 2] points of the look-ahead scan, trunk yaw frame (x ahead); K = 0 without."""
        return look_ahead_points(self.look_ahead_m, *LOOK_AHEAD)

    @property
    def obs_size(self) -> int:
        """The selector's observation: the experts' 235 values, then the look-ahead scan."""
        return OBS_SIZE + len(self.look_ahead_points)

    @property
    def report_due(self) -> bool:
        """The greedy choice report is still to write."""
        return self.report_episodes > 0 and not (self.run_dir / "choices.md").is_file()

    @property
    def run_dir(self) -> Path:
        if self.out_dir is not None:
            return Path(self.out_dir)
        return Path(self.resume).parent if self.resume else Path(f"runs/ddqn_{self.experts}")


def recipe(experts: str) -> Args:
    """The defaults of a selector kind, the Args of `python ddqn_speed.py --experts <experts>`:
    the paper's 7x7 mixed layout, no auto-reset and no command curriculum (the selector resets
    the robots and sets their commands itself), and the kind's SELECTOR_RECIPES."""
    return Args(experts=experts, env=EnvConfig(
        tier=3.5, terrain=TerrainConfig(layout="eval"), auto_reset=False,
        command_curriculum=False, **SELECTOR_RECIPES[experts]))


# ----------------------------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------------------------

@struct.dataclass
class Replay:
    """Fixed-size ring buffer of transitions on the device."""

    obs: jax.Array  # [B, 235 + K] selector observations
    action: jax.Array  # [B] int
    reward: jax.Array  # [B]
    next_obs: jax.Array  # [B, 235 + K]
    terminal: jax.Array  # [B] 1.0 where the episode ended in a fall (no bootstrap)
    ptr: jax.Array  # [] next slot to write
    size: jax.Array  # [] filled slots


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


def replay_init(capacity: int, obs_size: int = OBS_SIZE) -> Replay:
    return Replay(obs=jnp.zeros((capacity, obs_size)), action=jnp.zeros(capacity, jnp.int32),
                  reward=jnp.zeros(capacity), next_obs=jnp.zeros((capacity, obs_size)),
                  terminal=jnp.zeros(capacity), ptr=jnp.zeros((), jnp.int32),
                  size=jnp.zeros((), jnp.int32))


def replay_add(buf: Replay, obs, action, reward, next_obs, terminal) -> Replay:
    """Write a batch of n transitions at ptr, wrapping around; n must not exceed the capacity."""
    cap = buf.obs.shape[0]
    n = obs.shape[0]
    idx = (buf.ptr + jnp.arange(n)) % cap
    return Replay(obs=buf.obs.at[idx].set(obs), action=buf.action.at[idx].set(action),
                  reward=buf.reward.at[idx].set(reward),
                  next_obs=buf.next_obs.at[idx].set(next_obs),
                  terminal=buf.terminal.at[idx].set(terminal), ptr=(buf.ptr + n) % cap,
                  size=jnp.minimum(buf.size + n, cap))


def replay_sample(buf: Replay, key, batch: int) -> dict:
    idx = jax.random.randint(key, (batch,), 0, jnp.maximum(buf.size, 1))
    return {"obs": buf.obs[idx], "action": buf.action[idx], "reward": buf.reward[idx],
            "next_obs": buf.next_obs[idx], "terminal": buf.terminal[idx]}


@jax.jit
def all_finite(tree) -> jax.Array:
    return jnp.all(jnp.array([jnp.isfinite(x).all() for x in jax.tree.leaves(tree)]))


# ----------------------------------------------------------------------------------------------
# One decision window: the robots of a map under their chosen commands
# ----------------------------------------------------------------------------------------------

def decision_window(env: go1_env.Go1Env, params, experts: Experts, state: go1_env.State, action,
                    expert, args: Args):
    """The robots of one map [N] run one decision's window (args.decision_steps policy steps of
    `dual_layer_step`) after they chose `action` [N] (a TIERS index), driven by `expert` [N].

    Returns the new state and (reward, next_obs, terminal, ended, speed), each [N]: reward is
    Eq. 4 less args.fall_penalty if the robot fell; next_obs the selector observation where the
    window (or the episode, if it ended inside it) ended. A robot's position is frozen at the end
    of its episode, so a fall stops its distance where it fell."""
    steps = args.decision_steps
    yaw = jax.vmap(go1_env.yaw_of)(state.data.qpos[:, 3:7])
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)  # [N, 2]
    start = state.data.qpos[:, :2]

    def body(carry, t):
        state, ended, fell, final_qpos, final_obs, half = carry
        state = dual_layer_step(env, params, experts, state, action, expert, decide=t == 0)
        now_ended = ~ended & (state.terminated | state.truncated)
        final_qpos = jnp.where(ended[:, None], final_qpos, state.data.qpos)
        final_obs = jnp.where(ended[:, None], final_obs, state.obs)
        fell = fell | (now_ended & state.terminated)
        ended = ended | now_ended
        half = jnp.where(t == steps // 2 - 1, final_qpos[:, :2], half)
        return (state, ended, fell, final_qpos, final_obs, half), None

    no = jnp.zeros(start.shape[:1], bool)
    init = (state, no, no, state.data.qpos, state.obs, start)
    (state, ended, fell, final_qpos, final_obs, half), _ = jax.lax.scan(body, init,
                                                                        jnp.arange(steps))
    dt_half = steps // 2 * env.cfg.ctrl_dt
    v1 = jnp.sum((half - start) * heading, -1) / dt_half
    v2 = jnp.sum((final_qpos[:, :2] - half) * heading, -1) / dt_half
    reward = eq4_reward(v1, v2, args.sigma) - args.fall_penalty * fell
    next_obs = jax.vmap(partial(selector_obs, env, args.look_ahead_points, params))(final_obs,
                                                                                 final_qpos)
    return state, (reward, next_obs, fell.astype(jnp.float32), ended, 0.5 * (v1 + v2))


# ----------------------------------------------------------------------------------------------
# Training: one jitted iteration
# ----------------------------------------------------------------------------------------------

def over_maps(fn, robot_axes, map_axes=None):
    """vmap over the robots of a map (robot_axes), then over maps (map_axes, default all 0)."""
    return jax.vmap(jax.vmap(fn, robot_axes),
                    map_axes if map_axes is not None else (0,) * len(robot_axes))


def make_train(args: Args, env: go1_env.Go1Env):
    """(init, train_iteration, greedy_choices), jitted.

    init(key, env_params) -> TrainState; train_iteration(ts, env_params, experts) -> (ts, metrics):
    one 10 s episode of every robot, then the updates; greedy_choices(q_params, normalizer,
    env_params, experts, key) -> [types, tiers] counts of the greedy choices of report_episodes
    robots over one episode's decisions (a small program of its own, no learning)."""
    optimizer = optax.chain(optax.clip_by_global_norm(args.max_grad_norm),
                            optax.adam(args.learning_rate))
    q_net = MLP(tuple(args.q_hidden), len(TIERS))
    m, n = args.num_maps, args.num_envs // args.num_maps
    reset = over_maps(env.reset, (None, 0))
    reset_where = over_maps(env.reset_where, (None, 0, 0))
    # every map shares the experts; --experts single loads one expert, row 0 of the stack
    window = jax.vmap(lambda p, ex, s, a: decision_window(
        env, p, ex, s, a, a if args.experts == "four" else jnp.zeros_like(a), args),
        (0, None, 0, 0))
    observe = over_maps(lambda p, o, q: selector_obs(env, args.look_ahead_points, p, o, q),
                        (None, 0, 0))
    type_under = over_maps(env.tile_type_under, (None, 0))
    q_of = partial(q_values, args.q_hidden)

    def start_robots(env_params, key, per_map):
        return reset(env_params, jax.random.split(key, m * per_map).reshape(m, per_map, -1))

    def init(key, env_params) -> TrainState:
        key, k_q, k_env = jax.random.split(key, 3)
        q_params = q_net.init(k_q, jnp.zeros((1, args.obs_size)))["params"]
        return TrainState(q_params=q_params, target_params=q_params,
                          opt_state=optimizer.init(q_params),
                          normalizer=normalizer_init(args.obs_size),
                          replay=replay_init(args.buffer_size, args.obs_size),
                          env_state=start_robots(env_params, k_env, n), ep_return=jnp.zeros((m, n)),
                          key=key, iteration=jnp.zeros((), jnp.int32),
                          updates=jnp.zeros((), jnp.int32))

    def decide(q_params, normalizer, env_params, experts, env_state, eps, key):
        """One decision of every robot: choose, run the window; ended robots are not reset yet."""
        k_explore, k_rand = jax.random.split(key)
        obs = observe(env_params, env_state.obs, env_state.data.qpos)  # [M, N, 235 + K]
        greedy = jnp.argmax(q_of(q_params, normalizer, obs), axis=-1)
        random = jax.random.randint(k_rand, greedy.shape, 0, len(TIERS))
        action = jnp.where(jax.random.uniform(k_explore, greedy.shape) < eps, random, greedy)
        kind = type_under(env_params, env_state.data.qpos[..., :2])
        env_state, out = window(env_params, experts, env_state, action)
        choices = (jax.nn.one_hot(kind, len(TERRAIN_TYPES)).reshape(-1, len(TERRAIN_TYPES)).T
                   @ jax.nn.one_hot(action, len(TIERS)).reshape(-1, len(TIERS)))  # [types, tiers]
        return env_state, obs, action, out, choices

    def rollout(ts: TrainState, env_params, experts: Experts, eps):
        def step(carry, key):
            env_state, ep_return, replay = carry
            env_state, obs, action, (reward, next_obs, terminal, ended, speed), choices = decide(
                ts.q_params, ts.normalizer, env_params, experts, env_state, eps, key)
            rows = lambda x: x.reshape((m * n,) + x.shape[2:])  # noqa: E731  [M, N] -> [M N]
            replay = replay_add(replay, rows(obs), rows(action), rows(reward), rows(next_obs),
                                rows(terminal))
            ep_return = ep_return + reward
            finished = jnp.where(ended, ep_return, 0.0)
            env_state = reset_where(env_params, env_state, ended)
            ep_return = jnp.where(ended, 0.0, ep_return)
            info = {"reward": reward.mean(), "speed": speed.mean(), "ended": ended.sum(),
                    "falls": terminal.sum(), "finished_return": finished.sum(), "choices": choices}
            return (env_state, ep_return, replay), (obs, info)

        key, k_roll = jax.random.split(ts.key)
        (env_state, ep_return, replay), (obs, info) = jax.lax.scan(
            step, (ts.env_state, ts.ep_return, ts.replay),
            jax.random.split(k_roll, args.decisions_per_iteration))
        ts = ts.replace(env_state=env_state, ep_return=ep_return, replay=replay, key=key)
        return ts, obs, info

    def td_loss(params, target_params, norm, batch):
        q = q_of(params, norm, batch["obs"])
        q_a = jnp.take_along_axis(q, batch["action"][:, None], axis=-1)[:, 0]
        target = double_q_target(batch["reward"], batch["terminal"],
                                 q_of(params, norm, batch["next_obs"]),
                                 q_of(target_params, norm, batch["next_obs"]), args.gamma)
        td = q_a - jax.lax.stop_gradient(target)
        return huber(td, args.huber_delta).mean(), q_a.mean()

    def learn(ts: TrainState):
        def one(carry, key):
            params, target, opt_state = carry
            batch = replay_sample(ts.replay, key, args.batch_size)
            (loss, q_mean), grads = jax.value_and_grad(td_loss, has_aux=True)(
                params, target, ts.normalizer, batch)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            target = optax.incremental_update(params, target, args.tau)
            return (params, target, opt_state), (loss, q_mean)

        key, k_upd = jax.random.split(ts.key)
        (params, target, opt_state), (loss, q_mean) = jax.lax.scan(
            one, (ts.q_params, ts.target_params, ts.opt_state),
            jax.random.split(k_upd, args.updates_per_iteration))
        ts = ts.replace(q_params=params, target_params=target, opt_state=opt_state, key=key,
                        updates=ts.updates + args.updates_per_iteration)
        return ts, loss.mean(), q_mean.mean()

    def train_iteration(ts: TrainState, env_params, experts: Experts):
        eps = epsilon_at(ts.iteration, args.iterations, args.epsilon_start, args.epsilon_end,
                         args.exploration_fraction)
        ts, obs, info = rollout(ts, env_params, experts, eps)
        nan = jnp.full((), jnp.nan)
        ts, loss, q_mean = jax.lax.cond(ts.iteration >= args.learning_starts, learn,
                                        lambda ts: (ts, nan, nan), ts)
        # the statistics follow the data but change slowly once they hold many samples
        ts = ts.replace(normalizer=normalizer_update(ts.normalizer, obs),
                        iteration=ts.iteration + 1)
        ended = info["ended"].sum()
        metrics = {
            "charts/episodic_return": info["finished_return"].sum() / jnp.maximum(ended, 1),
            "charts/episodes": ended,
            "charts/epsilon": eps,
            "charts/decision_reward": info["reward"].mean(),
            "episode/fall_rate": info["falls"].sum() / jnp.maximum(ended, 1),
            "speed/forward": info["speed"].mean(),
            "losses/td_loss": loss,
            "losses/q_values": q_mean,
        }
        choices = info["choices"].sum(0)  # [types, tiers]: the share of each speed per type
        share = choices / jnp.maximum(choices.sum(1, keepdims=True), 1)
        metrics.update({f"choice/{name}/{s}": share[k, j] for k, name in enumerate(TERRAIN_TYPES)
                        for j, s in enumerate(TIERS)})
        return ts, metrics

    def greedy_choices(q_params, normalizer, env_params, experts, key):
        k_env, k_roll = jax.random.split(key)
        per_map = max(1, args.report_episodes // m)

        def step(env_state, key):
            env_state, _, _, (*_, ended, _), choices = decide(
                q_params, normalizer, env_params, experts, env_state, 0.0, key)
            return reset_where(env_params, env_state, ended), choices

        _, choices = jax.lax.scan(step, start_robots(env_params, k_env, per_map),
                                  jax.random.split(k_roll, args.decisions_per_iteration))
        return choices.sum(0)

    return jax.jit(init), jax.jit(train_iteration), jax.jit(greedy_choices)


# ----------------------------------------------------------------------------------------------
# Checkpoints (checkpoint.msgpack + envstate.msgpack for --resume) and the selector file
# ----------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = "dual-layer-go1/ddqn-checkpoint/1"
SAVED = ("q_params", "target_params", "opt_state", "normalizer", "key", "iteration", "updates")
"""The TrainState fields every checkpoint holds, and the replay buffer up to REPLAY_SAVE_LIMIT
bytes (the default one, 750 MB, would take longer to write than a stop may; a resume refills it)."""
REPLAY_SAVE_LIMIT = 256 * 2**20
OUTPUTS = ("checkpoint.msgpack", "envstate.msgpack", "selector.msgpack", "log.csv", "curve.png",
           "choices.md", "choices.png")  # what a run writes (and --overwrite deletes)
HOST_FIELDS = ("iterations", "expert_dir", "out_dir", "resume", "overwrite", "allow_cpu",
               "checkpoint_every_s", "report_episodes", "dry_run")
"""Args a resumed run may change; all others must be those the checkpoint was trained with."""


def save_checkpoint(path: Path, args: Args, ts: TrainState, trained_over: list[dict],
                    meta: dict) -> None:
    """checkpoint.msgpack and envstate.msgpack for --resume, then selector.msgpack beside them."""
    ts = jax.device_get(ts)
    small = sum(x.nbytes for x in jax.tree.leaves(ts.replay)) <= REPLAY_SAVE_LIMIT
    state = {k: getattr(ts, k) for k in SAVED + (("replay",) if small else ())}
    run_lib.save_checkpoint(path, CHECKPOINT_FORMAT, args, meta, state,
                            {"state": go1_env.compact_state(ts.env_state),  # [M, N/M, ...] each
                             "ep_return": np.asarray(ts.ep_return)},
                            trained_over=json.dumps(trained_over))
    net = selector_description(args.obs_size, args.look_ahead_points, args.decision_steps,
                               args.q_hidden)
    save_selector(path.with_name("selector.msgpack"), net, args.speeds, ts.q_params,
                  ts.normalizer, trained_over, json.dumps(dataclasses.asdict(args)), meta)


def read_checkpoint(path, args: Args, trained_over: list[dict]) -> dict:
    """The payload of a checkpoint this run can continue, else a one-line refusal."""
    payload = run_lib.read_checkpoint(path, CHECKPOINT_FORMAT)
    run_lib.refuse_other_settings(path, payload, args, HOST_FIELDS)
    if not same_experts(json.loads(payload["trained_over"]), trained_over):
        raise CheckpointError(f"cannot resume {path}: the experts in {args.expert_dir} are not the "
                              "files it was trained over (sha256 differs)")
    return payload


def restore(payload: dict, envstate: Path, init_ts: TrainState, env_params) -> TrainState:
    """init_ts (a fresh init of the same run) with the checkpoint's state put in. The robots and
    their episode returns are envstate's when it holds this iteration's, else init_ts's: every
    iteration ends every episode, so they only lose their reset draws."""
    if "replay" not in payload:
        print("note: the checkpoint holds no replay buffer (too large to save); it refills")
    expand = jax.vmap(go1_env.expand_state)  # [M, N/M, ...] robots of M maps
    return run_lib.restore(init_ts, payload, SAVED + ("replay",), envstate,
                           lambda c: expand(env_params, jax.tree.map(jnp.asarray, c)))[0]


# ----------------------------------------------------------------------------------------------
# The host loop
# ----------------------------------------------------------------------------------------------

PROGRESS = {"eps": ("charts/epsilon", ".2f"), "return": ("charts/episodic_return", "6.2f"),
            "R/decision": ("charts/decision_reward", ".3f"), "speed": ("speed/forward", ".2f"),
            "falls": ("episode/fall_rate", ".3f"), "td": ("losses/td_loss", ".4f"),
            "SPS": ("charts/SPS", ",.0f")}
"""The columns of a progress line: label -> (log.csv column, format)."""


def command_line(args: Args) -> str:
    """The command that runs `args`: --experts and the flags that differ from its recipe."""
    return run_lib.command_line("ddqn_speed.py", args, recipe(args.experts),
                                first=() if args.experts == "four" else ("--experts", args.experts))


def train(args: Args) -> Path:
    """Train (or continue) a selector into args.run_dir; returns its checkpoint's path. A stop
    signal checkpoints the last completed iteration and ends the run early."""
    out, ckpt = args.run_dir, args.run_dir / "checkpoint.msgpack"
    experts, files = load_experts(args.expert_dir, args.speeds)
    trained_over = [{"speed": f["speed"], "sha256": f["sha256"]} for f in files]
    payload = read_checkpoint(args.resume, args, trained_over) if args.resume else None
    steps_per_iter = args.num_envs * args.decisions_per_iteration * args.decision_steps
    resume = dataclasses.replace(args, resume=str(ckpt), out_dir=None, overwrite=False)
    save = lambda ts, meta: save_checkpoint(  # noqa: E731
        ckpt, args, ts, trained_over, {**meta, "map_seeds": list(args.map_seeds)})
    with run_lib.Run(out, command_line(args), OUTPUTS, end=args.iterations, save=save,
                     checkpoint_every_s=args.checkpoint_every_s, progress=PROGRESS,
                     curve=(f"DDQN selector ({args.experts}): mean selector episode return "
                            "(Eq. 4)", 10),
                     resume=command_line(resume),
                     then=f"evaluate: python evaluate.py --selector-{args.experts} "
                          f"{out / 'selector.msgpack'}") as run:
        print(f"DDQN selector over the experts of {args.speeds} m/s: {args.num_envs} robots on "
              f"maps {list(args.map_seeds)}, {args.iterations} iterations of {steps_per_iter:,} "
              f"env steps and {args.updates_per_iteration} updates of {args.batch_size} "
              f"({run_lib.machine()})", flush=True)
        env, env_params, _ = run.call(stacked_maps, args.env, args.map_seeds)
        init, train_iteration, greedy_choices = make_train(args, env)
        ts = run.call(init, jax.random.PRNGKey(args.seed), env_params)
        if payload:
            ts = restore(payload, Path(args.resume).with_name("envstate.msgpack"), ts, env_params)
            run.resume(Path(args.resume), json.loads(payload["meta"]), int(ts.iteration))
        elif args.overwrite:
            run.clear()
        run.begin(ts, int(ts.iteration))
        if run.iteration < args.iterations:
            compiled = run.compile(train_iteration, ts, env_params, experts)
        while run.iteration < args.iterations and not run.stopping:
            ts, metrics = jax.device_get(run.call(compiled, ts, env_params, experts))
            if run.iteration >= args.learning_starts and not np.isfinite(metrics["losses/td_loss"]):
                run.nan_stop("losses/td_loss")
            if not all_finite(ts.q_params):
                run.nan_stop("the Q-network")
            run.step(ts, {"env_steps": run.env_steps + steps_per_iter,
                          "charts/SPS": steps_per_iter / run.call_s,
                          **{k: float(v) for k, v in metrics.items()}})
        if not run.stopping and args.report_episodes > 0:
            run.checkpoint()  # the selector is safe on disk before its report
            counts = run.call(greedy_choices, ts.q_params, ts.normalizer, env_params, experts,
                              jax.random.PRNGKey(args.seed + 1))
            robots = args.num_maps * max(1, args.report_episodes // args.num_maps)
            print(choice_report(np.asarray(counts), out, f"Chosen speed per terrain type: greedy "
                                f"selector ({args.experts}), {args.decisions_per_iteration} "
                                f"decisions of each of {robots} robots on the training maps"))
    return ckpt


def check_args(args: Args) -> None:
    try:
        terrain_lib.tier_row(args.expert_speed)
    except terrain_lib.TerrainError as e:
        raise EnvError(f"--expert-speed: {e}") from None
    if args.num_envs % args.num_maps:
        raise EnvError(f"--num-envs {args.num_envs} must divide by --num-maps {args.num_maps}")
    last = args.map_seeds[-1]
    if last >= min(terrain_lib.EVAL_SEEDS):
        raise EnvError(f"--env.terrain.seed {args.env.terrain.seed}: the training maps' seeds "
                       f"{args.map_seeds[0]}..{last} must lie below the evaluation seeds "
                       f"({min(terrain_lib.EVAL_SEEDS)})")
    if args.buffer_size < args.num_envs:
        raise EnvError(f"--buffer-size {args.buffer_size} must hold one decision of every robot "
                       f"(--num-envs {args.num_envs})")
    if args.env.terrain.layout != "eval":
        raise EnvError("--env.terrain.layout must be eval: the selector trains on the paper's "
                       "mixed layout")
    if args.env.auto_reset:
        raise EnvError("--env.auto-reset must stay off: the selector resets its robots itself")
    if args.decision_steps % 2 or args.env.max_steps % args.decision_steps:
        raise EnvError(f"--decision-steps {args.decision_steps} must be even (Eq. 4 takes the "
                       f"window's halves) and divide the episode's {args.env.max_steps} policy "
                       "steps")
    if 0 < args.look_ahead_m < LOOK_AHEAD[0]:
        raise EnvError(f"--look-ahead-m {args.look_ahead_m:g} is shorter than the scan's spacing "
                       f"({LOOK_AHEAD[0]:g} m)")
    run_lib.check_run(args.run_dir / "selector.msgpack", args.resume, args.iterations,
                      args.overwrite, args.dry_run, args.report_due)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse (from the --experts kind's recipe), then every range and consistency check; a
    bad flag prints one line `error: ...` to stderr and exits 2, before any work or file."""
    argv = sys.argv[1:] if argv is None else list(argv)
    kind = run_lib.last_value(argv, "--experts", "four")  # an unknown kind is tyro's to refuse
    default = recipe(kind if kind in SELECTOR_RECIPES else "four")
    return run_lib.parse_flags(Args, argv, check_args, default=default)


def main(args: Args) -> None:
    run_lib.main(args, train, args.run_dir / "selector.msgpack", args.iterations,
                 small="--num-envs 16 --num-maps 1 --iterations 4 --updates-per-iteration 10 "
                 "--batch-size 256", extra_due=args.report_due)


if __name__ == "__main__":
    main(parse_args())
