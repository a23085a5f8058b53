"""Double-DQN speed selector: every 0.4 s it picks the Go1's speed command, and so its expert.

    python ddqn_speed.py                    # method 6, into runs/ddqn_four
    python ddqn_speed.py --experts single   # method 5 (the 2.5 m/s expert), into runs/ddqn_single

The upper layer of Zhang et al., "Dual-Layer Reinforcement Learning for Quadruped Robot Locomotion
and Speed Control in Complex Environments", Appl. Sci. 14(19):8697, 2024 (§2.3, §2.5, Eq. 4): a
Q-network maps the 235-dim observation to the values of four speed commands, 0.5 / 1.5 / 2.5 /
3.5 m/s. Every 20 policy steps (2.5 Hz) each robot takes the greedy (while exploring, a random)
command; with `--experts four` the frozen PPO expert of that speed (ppo_expert.py's
policy.msgpack) drives the robot until the next decision, with `--experts single` one expert runs
whichever command was chosen. A decision's reward is Eq. 4,
    R = exp(-sum_{i=1,2} (3.5 - v_i)^2 / sigma),
with v_1, v_2 the robot's forward speeds along its heading over the two 0.2 s halves of the 0.4 s
window. Double DQN (van Hasselt et al. 2016): the target takes the online network's argmax and
the target network's value of it.

Where this differs from the paper, which gives neither its DQN settings nor its network widths:
  - v_1, v_2 of Eq. 4 are read as the two halves of the decision window (the paper does not say).
  - A fall ends the episode without bootstrap; the 10 s limit and leaving the map truncate and
    bootstrap. Huber loss, a Polyak-averaged target network, epsilon decaying linearly.
  - The Q-network mirrors the experts' widths (512, 256, 128, ELU): the paper's Figure 2 is not
    legible. Its input is normalised by running statistics saved with it.
  - The four-expert selector draws each episode's observation-noise scale between none and the
    experts' training noise (SELECTOR_RECIPES), so that its choices hold from exact observations
    up; the single-expert one observes at the training noise throughout.
  - Training runs on four 7x7 maps of the paper's mixed layout, tile difficulty drawn over [0, 1].

Beyond the paper, three flags change what the selector sees, how often it decides and what a fall
costs: --look-ahead-m (its own height scan up to that far along the heading, `selector_obs`),
--decision-steps (10 = 5 Hz) and --fall-penalty. SELECTOR_VARIANTS names the combinations that
scripts/train_all.sh trains and `evaluate.py --ablation` compares with the paper's selector.

Outputs in --out-dir: checkpoint.msgpack (what a --resume needs) and envstate.msgpack (its robots,
for a resume that goes on bit for bit), selector.msgpack (what evaluation loads: `load_selector`,
`selector_obs`, `q_values`), log.csv, curve.png, and choices.md / choices.png (the greedy
selector's speed per terrain type). SIGINT / SIGTERM checkpoint and stop within seconds.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import hashlib
import json
import os
import shlex
import signal
import subprocess
import sys
import textwrap
import threading
import time
import typing
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, ClassVar, Literal, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

import go1_env
import terrain as terrain_lib
from go1_env import EnvConfig, EnvError, OBS_SIZE
from ppo_expert import load_policy, policy_action
from terrain import TERRAIN_TYPES, TIERS, TerrainConfig, TerrainError

DECISION_STEPS = 20
"""Policy steps (0.02 s) per selector decision by default: 2.5 Hz, as in the paper."""

SELECTOR_RECIPES = {
    # method 6: each episode draws its observation-noise scale over [0, 1] x the experts' training
    # noise, so that the choices hold from exact observations up (docs/implementation.md)
    "four": {"noise_level_min": 0.0},
    # method 5 (over the 2.5 m/s expert, --expert-speed's default): every episode observes at the
    # experts' fixed training noise
    "single": {"noise_level_min": None},
}
"""The env settings of each selector kind's defaults, those of the shipped selector of that kind
(assets/selectors/<kind>): `python ddqn_speed.py --experts <kind>` alone trains its recipe."""


SELECTOR_VARIANTS = {
    # its own 3 m height scan (90 points on three lines), so that at 3.5 m/s about two decisions
    # see a hard tile before the robot reaches it; the experts' scan reaches 0.8 m
    "look": ("--look-ahead-m", "3.0"),
    # 5 Hz: half the 1.4 m a 3.5 m/s robot covers between two of the paper's decisions; the same
    # discount per second (0.975^2 = 0.95 per 0.4 s)
    "fast": ("--decision-steps", "10", "--gamma", "0.975"),
    # a fall costs 10 on top of the rewards it ends: about half of a running robot's value
    # (1 / (1 - 0.95) = 20 at Eq. 4's best)
    "fall": ("--fall-penalty", "10"),
    # training tiles drawn over the harder half of their rows' range, [0.5, 1]
    "hard": ("--env.terrain.eval-difficulty", "0.5", "1"),
    "all": ("--look-ahead-m", "3.0", "--decision-steps", "10", "--gamma", "0.975",
            "--fall-penalty", "10", "--env.terrain.eval-difficulty", "0.5", "1"),
}
"""Selectors over the four experts beyond the paper's, by name: the flags each adds to `python
ddqn_speed.py`. scripts/train_all.sh trains each into runs/ddqn_<name> and installs it into
assets/selectors/<name>/; evaluate.py's --variants gives each its row and --ablation compares
them (docs/experiments.md)."""


def recipe_env(experts: str) -> EnvConfig:
    """The selector's environment: the paper's 7x7 mixed layout, no auto-reset and no command
    curriculum (the selector resets the robots and sets their commands itself), and the settings
    of the kind's SELECTOR_RECIPES."""
    return EnvConfig(tier=3.5, terrain=TerrainConfig(layout="eval"), auto_reset=False,
                     command_curriculum=False, **SELECTOR_RECIPES[experts])


@dataclass(frozen=True)
class Args:
    """Train the speed selector with Double DQN over frozen PPO experts. The defaults are the
    recipe of the --experts kind (`recipe`, SELECTOR_RECIPES): `--experts single --help` shows
    the single-expert selector's."""

    experts: Literal["four", "single"] = "four"
    """four: each command runs its own expert (method 6); single: --expert-speed's expert runs
    every command (method 5)."""
    expert_speed: float = 2.5
    """The expert of --experts single (m/s); 2.5 is method 5's."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/policy.msgpack for each expert (ppo_expert.py's --out-dir)."""
    iterations: int = 40
    """Training iterations; each is one 10 s episode (25 decisions) of every robot, then updates."""
    num_envs: int = 4096
    """Parallel robots; must divide by --num-maps."""
    num_maps: int = 4
    """Training maps, num_envs / num_maps robots on each; map k has terrain seed
    --env.terrain.seed + k, all below the evaluation seeds (1000)."""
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
    """sigma_tracking of Eq. 4 (m^2/s^2): rewards 1 / 0.78 / 0.37 / 0.11 for steady 3.5 / 2.5 /
    1.5 / 0.5 m/s."""
    decision_steps: int = DECISION_STEPS
    """Policy steps (0.02 s) per decision: 20 = the paper's 2.5 Hz, 10 = 5 Hz. v_1, v_2 of Eq. 4
    are the window's two halves, and --gamma discounts one decision."""
    look_ahead_m: float = 0.0
    """Reach of the selector's own height scan along the trunk's heading (m): a point every
    --look-ahead-spacing-m from that spacing up to this reach on each of --look-ahead-lines,
    appended to the experts' 235 observations (`selector_obs`); 0 = the paper's observation alone,
    whose scan reaches 0.8 m ahead."""
    look_ahead_spacing_m: float = 0.1
    """Distance between the look-ahead scan's points along the heading (m)."""
    look_ahead_lines: tuple[float, ...] = (-0.15, 0.0, 0.15)
    """Lateral offsets of the look-ahead scan's lines from the trunk's centre line (m, left
    positive): the feet's tracks and the centre."""
    fall_penalty: float = 0.0
    """Subtracted from the reward of the decision in which the robot falls; 0 = Eq. 4 alone, where
    a fall costs only the rewards it ends."""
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
    """checkpoint.msgpack to continue, given with the flags it was trained with (its run prints
    the command at its end); --iterations may grow."""
    overwrite: bool = False
    """Replace the run that --out-dir already holds (its files are deleted once this run has
    started)."""
    allow_cpu: bool = False
    """Train even without a GPU or TPU (slow: use a small --num-envs)."""
    checkpoint_every_s: float = 120.0
    """Wall-clock seconds between checkpoints (s); the last iteration is always checkpointed."""
    report_episodes: int = 512
    """Robots of the greedy choice report after training (25 decisions each, on the training
    maps); 0 = no report."""
    export: Optional[str] = None
    """Instead of training: write this selector.msgpack as selector.onnx with a JSON sidecar
    into --export-dir (for deploy/run_onnx.py, beside ppo_expert.py --export's experts)."""
    export_dir: str = "runs/export"
    """Folder of --export's files."""
    env: EnvConfig = field(default_factory=lambda: recipe_env("four"))
    """The environment: the paper's 7x7 mixed layout; the selector resets robots itself
    (auto_reset stays off). Each episode's observation noise is drawn between
    --env.noise-level-min and --env.noise-level times the experts' training noise (None: always
    --env.noise-level)."""

    RANGES: ClassVar[dict[str, tuple[float, float]]] = dict(
        expert_speed=(min(TIERS), max(TIERS)), iterations=(1, 100_000), num_envs=(1, 1_048_576),
        num_maps=(1, 64), updates_per_iteration=(1, 100_000), batch_size=(1, 1_048_576),
        buffer_size=(1, 10_000_000), learning_starts=(0, 100_000), learning_rate=(1e-7, 1.0),
        gamma=(0.0, 1.0), tau=(0.0, 1.0), epsilon_start=(0.0, 1.0), epsilon_end=(0.0, 1.0),
        exploration_fraction=(0.0, 1.0), sigma=(1e-3, 1e3), decision_steps=(2, 500),
        look_ahead_m=(0.0, 10.0), look_ahead_spacing_m=(0.02, 2.0), look_ahead_lines=(-1.0, 1.0),
        fall_penalty=(0.0, 1000.0), huber_delta=(1e-6, 1e6), max_grad_norm=(1e-6, 1e6),
        q_hidden=(1, 8192), seed=(0, 2**31 - 1), checkpoint_every_s=(0.0, 604_800.0),
        report_episodes=(0, 1_048_576))

    @property
    def speeds(self) -> tuple[float, ...]:
        """The experts the selector hands the robot to."""
        return TIERS if self.experts == "four" else (terrain_lib.tier_row(self.expert_speed).speed,)

    @property
    def map_seeds(self) -> tuple[int, ...]:
        return training_map_seeds(self.env.terrain.seed, self.num_maps)

    @property
    def decisions_per_iteration(self) -> int:
        return self.env.max_steps // self.decision_steps

    @property
    def look_ahead_points(self) -> np.ndarray:
        """[K, 2] points of the look-ahead scan in the trunk's yaw frame (x ahead), K = 0 without
        one."""
        return look_ahead_points(self.look_ahead_m, self.look_ahead_spacing_m,
                                 self.look_ahead_lines)

    @property
    def obs_size(self) -> int:
        """The selector's observation: the experts' 235 values, then the look-ahead scan."""
        return OBS_SIZE + len(self.look_ahead_points)

    @property
    def run_dir(self) -> Path:
        if self.out_dir is not None:
            return Path(self.out_dir)
        return Path(self.resume).parent if self.resume else Path(f"runs/ddqn_{self.experts}")


def recipe(experts: str) -> Args:
    """The defaults of a selector kind: the Args of `python ddqn_speed.py --experts <experts>`."""
    return Args(experts=experts, env=recipe_env(experts))


def experts_flag(argv: Sequence[str]) -> str:
    """The selector kind a command line asks for (its last --experts), "four" without one; an
    unknown kind is left for tyro to refuse."""
    kind = "four"
    for flag, value in zip(argv, list(argv[1:]) + [""]):
        if flag.startswith("--experts="):
            kind = flag.split("=", 1)[1]
        elif flag == "--experts":
            kind = value
    return kind if kind in SELECTOR_RECIPES else "four"


def look_ahead_points(reach: float, spacing: float, lines: Sequence[float]) -> np.ndarray:
    """[K, 2] (x, y) in the trunk's yaw frame: x = spacing, 2 spacing, ... up to reach (x-major),
    y each of `lines`; [0, 2] for reach 0."""
    xs = spacing * np.arange(1, int(np.floor(reach / spacing + 1e-6)) + 1)
    return np.array([(x, y) for x in xs for y in lines], np.float32).reshape(-1, 2)


def selector_obs(env: go1_env.Go1Env, points: np.ndarray, params, obs, qpos) -> jax.Array:
    """One robot's selector observation: its expert observation obs [235] and the height scan at
    `points` (look_ahead_points; exact, scaled as the experts' scan), [235 + K]."""
    if len(points) == 0:
        return obs
    scan = env.height_scan(params, qpos, points) * go1_env.OBS_SCALES["height"]
    return jnp.concatenate([obs, scan])


def training_map_seeds(first_seed: int, num_maps: int) -> tuple[int, ...]:
    """Terrain seeds of a selector run's maps: first_seed, first_seed + 1, ..."""
    return tuple(first_seed + k for k in range(num_maps))


# ----------------------------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------------------------

@struct.dataclass
class Normalizer:
    """Running mean and variance of the selector's observations (parallel Welford)."""

    mean: jax.Array  # [235 + K]
    var: jax.Array  # [235 + K]
    count: jax.Array  # []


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
class Experts:
    """Frozen PPO experts stacked on a leading expert axis (an argument of the jitted code)."""

    params: dict  # actor params, each leaf [K, ...]
    normalizer: Any  # ppo_expert's observation normaliser, each leaf [K, ...]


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
# Q-network
# ----------------------------------------------------------------------------------------------

class QNetwork(nn.Module):
    """ELU MLP: selector observation -> one value per speed command of TIERS."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.elu(nn.Dense(width)(x))
        return nn.Dense(len(TIERS))(x)


def q_values(q_hidden, params, normalizer: Normalizer, obs):
    """Q of each speed command, selector obs [..., 235 + K] -> [..., 4] (TIERS order); pure and
    jittable."""
    return QNetwork(tuple(q_hidden)).apply({"params": params}, normalize(normalizer, obs))


# ----------------------------------------------------------------------------------------------
# DQN maths: small named functions, each unit-tested
# ----------------------------------------------------------------------------------------------

def normalizer_init(size: int = OBS_SIZE) -> Normalizer:
    # a strong float32 count: a weakly typed one would change type once restored from a file
    return Normalizer(mean=jnp.zeros(size), var=jnp.ones(size),
                      count=jnp.asarray(1e-4, jnp.float32))


def normalizer_update(norm: Normalizer, batch: jax.Array) -> Normalizer:
    """Fold a batch [..., size] into the running statistics (Chan et al.'s parallel update)."""
    x = batch.reshape(-1, batch.shape[-1])
    n = x.shape[0]
    b_mean, b_var = x.mean(0), x.var(0)
    total = norm.count + n
    delta = b_mean - norm.mean
    mean = norm.mean + delta * n / total
    m2 = norm.var * norm.count + b_var * n + jnp.square(delta) * norm.count * n / total
    return Normalizer(mean=mean, var=m2 / total, count=total)


def normalize(norm: Normalizer, obs: jax.Array, clip: float = 10.0) -> jax.Array:
    return jnp.clip((obs - norm.mean) / jnp.sqrt(norm.var + 1e-8), -clip, clip)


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
# Experts: loaded from their policy.msgpack files, stacked, applied per robot
# ----------------------------------------------------------------------------------------------

class CheckpointError(Exception):
    """A checkpoint, selector or expert file that cannot be used; the message is one line."""


def file_sha256(path) -> str:
    """Hex sha256 of a whole file: names the exact file a selector or a table came from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def expert_path(expert_dir, speed) -> Path:
    return Path(expert_dir) / f"{speed}" / "policy.msgpack"


def same_experts(trained_over: list[dict], files: list[dict]) -> bool:
    """Whether `files` (as `load_experts` lists them) hold, for each expert speed a selector was
    trained over, the very file it was trained over (same sha256)."""
    sha = {float(f["speed"]): f["sha256"] for f in files}
    return all(sha.get(float(f["speed"])) == f["sha256"] for f in trained_over)


def load_experts(expert_dir, speeds) -> tuple[Experts, tuple[int, ...], list[dict]]:
    """The experts of `speeds` (each file's tier checked), stacked; their widths; and for each
    its {"speed", "path", "sha256"}."""
    policies, files = [], []
    for speed in speeds:
        path = expert_path(expert_dir, speed)
        if not path.is_file():
            raise CheckpointError(f"missing expert {path}: train it with "
                                  f"`python ppo_expert.py --speed {speed} --out-dir {path.parent}`")
        try:
            policies.append(load_policy(path, expect_tier=speed))
        except Exception as e:  # ppo_expert's one-line CheckpointError, or a file it cannot read
            raise CheckpointError(str(e) if str(path) in str(e) else f"{path}: {e!r}") from None
        files.append({"speed": speed, "path": str(path), "sha256": file_sha256(path)})
    hidden = {p.actor_hidden for p in policies}
    if len(hidden) != 1:
        raise CheckpointError(f"experts have different network widths {sorted(hidden)}; they must "
                              "match to be stacked")
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    experts = Experts(params=jax.tree.map(stack, *[p.params for p in policies]),
                      normalizer=jax.tree.map(stack, *[p.normalizer for p in policies]))
    return experts, policies[0].actor_hidden, files


def stacked_action(actor_hidden, experts: Experts, which, obs):
    """Each robot's action from its own expert: obs [N, 235], which [N] int -> [N, 12].

    Every expert runs on every robot and the chosen row is kept: K small MLPs cost less than
    gathering a parameter set per robot."""
    act = partial(policy_action, actor_hidden)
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
    return jax.vmap(jax.vmap(fn, robot_axes),
                    map_axes if map_axes is not None else (0,) * len(robot_axes))


def decision_window(env: go1_env.Go1Env, actor_hidden, params, experts: Experts,
                    state: go1_env.State, action, single_tier: Optional[int], args: Args):
    """Run one decision's window (args.decision_steps policy steps) for one robot after it chose
    `action` (a TIERS index).

    Returns the new state and (reward, next_obs, terminal, ended, speed): reward is Eq. 4 less
    args.fall_penalty if it fell; next_obs the selector observation where the window (or the
    episode, if it ended inside it) ended; the robot's position is frozen at the end of its
    episode, so a fall stops its distance where it fell."""
    steps = args.decision_steps
    speeds = jnp.asarray(TIERS)
    state = env.set_command(state, speeds[action])
    which = action if single_tier is None else jnp.asarray(single_tier)
    yaw = go1_env.yaw_of(state.data.qpos[3:7])
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    start = state.data.qpos[:2]

    def body(carry, t):
        state, ended, fell, final_qpos, final_obs, half = carry
        a = stacked_action(actor_hidden, experts, which[None], state.obs[None])[0]
        state = env.step(params, state, a)
        now_ended = ~ended & (state.terminated | state.truncated)
        final_qpos = jnp.where(ended, final_qpos, state.data.qpos)
        final_obs = jnp.where(ended, final_obs, state.obs)
        fell = fell | (now_ended & state.terminated)
        ended = ended | now_ended
        half = jnp.where(t == steps // 2 - 1, final_qpos[:2], half)
        return (state, ended, fell, final_qpos, final_obs, half), None

    init = (state, jnp.zeros((), bool), jnp.zeros((), bool), state.data.qpos, state.obs, start)
    (state, ended, fell, final_qpos, final_obs, half), _ = jax.lax.scan(body, init,
                                                                        jnp.arange(steps))
    dt_half = steps // 2 * env.cfg.ctrl_dt
    v1 = jnp.dot(half - start, heading) / dt_half
    v2 = jnp.dot(final_qpos[:2] - half, heading) / dt_half
    reward = eq4_reward(v1, v2, args.sigma) - args.fall_penalty * fell
    next_obs = selector_obs(env, args.look_ahead_points, params, final_obs, final_qpos)
    return state, (reward, next_obs, fell.astype(jnp.float32), ended, 0.5 * (v1 + v2))


def make_maps(args: Args):
    """The env and the EnvParams of the training maps, stacked on a leading map axis."""
    env, first = go1_env.make_env(args.env, seed=args.map_seeds[0])
    params = [first] + [env.make_params(terrain_lib.make_terrain(
        dataclasses.replace(args.env.terrain, seed=s))) for s in args.map_seeds[1:]]
    return env, stack_params(params)


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------

def make_train(args: Args, env: go1_env.Go1Env, actor_hidden):
    """(init, train_iteration, greedy_choices), jitted.

    init(key, env_params) -> TrainState; train_iteration(ts, env_params, experts) -> (ts, metrics):
    one 10 s episode of every robot, then the updates; greedy_choices(q_params, normalizer,
    env_params, experts, key) -> [types, tiers] counts of the greedy choices of report_episodes
    robots over one episode's decisions (a small program of its own, no learning)."""
    optimizer = optax.chain(optax.clip_by_global_norm(args.max_grad_norm),
                            optax.adam(args.learning_rate))
    m, n = args.num_maps, args.num_envs // args.num_maps
    # --experts single loads one expert: its row in the stack is 0, whatever its tier
    single = None if args.experts == "four" else 0
    reset = over_maps(env.reset, (None, 0))
    reset_where = over_maps(env.reset_where, (None, 0, 0))
    window = over_maps(lambda p, ex, s, a: decision_window(env, actor_hidden, p, ex, s, a, single,
                                                           args),
                       (None, None, 0, 0), (0, None, 0, 0))  # every map shares the experts
    observe = over_maps(lambda p, o, q: selector_obs(env, args.look_ahead_points, p, o, q),
                        (None, 0, 0))
    type_under = over_maps(env.tile_type_under, (None, 0))
    q_of = partial(q_values, args.q_hidden)

    def start_robots(env_params, key, per_map):
        return reset(env_params, jax.random.split(key, m * per_map).reshape(m, per_map, -1))

    def init(key, env_params) -> TrainState:
        key, k_q, k_env = jax.random.split(key, 3)
        q_params = QNetwork(tuple(args.q_hidden)).init(
            k_q, jnp.zeros((1, args.obs_size)))["params"]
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
            "choices": info["choices"].sum(0),  # [types, tiers]
        }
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
# Checkpoints and selector files: self-describing, atomic, checksummed
# ----------------------------------------------------------------------------------------------

MAGIC = b"GO1CKPT1"
CHECKPOINT_FORMAT = "dual-layer-go1/ddqn-checkpoint/1"
SELECTOR_FORMAT = "dual-layer-go1/ddqn-selector/3"
REPLAY_SAVE_LIMIT = 256 * 2**20
"""Bytes; a larger replay buffer (the default one holds 750 MB) is not saved: writing it would
take longer than a stop may, and a resumed run refills it."""
RUN_FILES = ("checkpoint.msgpack", "envstate.msgpack", "selector.msgpack", "policy.msgpack",
             "log.csv")
"""Any of these in a folder means it holds a run (of this script or ppo_expert.py)."""
OUTPUTS = ("checkpoint.msgpack", "envstate.msgpack", "selector.msgpack", "log.csv", "curve.png",
           "choices.md", "choices.png")
"""What this script writes into its --out-dir (and --overwrite deletes)."""


def write_blob(path, payload: dict) -> None:
    """msgpack(payload) behind a magic and a sha256, written to a temp file and renamed."""
    body = serialization.msgpack_serialize(payload)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + hashlib.sha256(body).digest() + body)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_blob(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no file at {path}")
    raw = path.read_bytes()
    if raw[:len(MAGIC)] != MAGIC:
        raise CheckpointError(f"{path} is not a file of this project (bad header)")
    digest, body = raw[len(MAGIC):len(MAGIC) + 32], raw[len(MAGIC) + 32:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is truncated or corrupt (checksum mismatch, "
                              f"{len(raw)} bytes)")
    return serialization.msgpack_restore(body)


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def net_description(args: Args) -> dict:
    """What a selector file's Q-network reads and means: its observation (the experts' 235
    values and the look-ahead points), its decision period, its commands and widths."""
    return {"obs_size": args.obs_size, "look_ahead_points": args.look_ahead_points.tolist(),
            "decision_steps": args.decision_steps, "commands": list(TIERS),
            "q_hidden": list(args.q_hidden), "activation": "elu"}


def save_selector(path, args: Args, q_params, normalizer: Normalizer, trained_over: list[dict],
                  meta: dict) -> None:
    """The light file evaluation loads (about 1.2 MB at the default widths): the online Q-network,
    its observation normaliser, what it observes and how often it decides (`net_description`),
    the experts' speeds and the sha256 of each expert file it was trained over, the training Args
    (JSON) and provenance `meta`."""
    write_blob(path, {
        "format": SELECTOR_FORMAT,
        "net": json.dumps(net_description(args)),
        "speeds": [float(s) for s in args.speeds],
        "trained_over": json.dumps([{"speed": float(f["speed"]), "sha256": f["sha256"]}
                                    for f in trained_over]),
        "args": json.dumps(dataclasses.asdict(args)),
        "meta": json.dumps(meta),
        "q_params": serialization.to_state_dict(to_numpy(q_params)),
        "normalizer": serialization.to_state_dict(to_numpy(normalizer)),
    })


def save_checkpoint(path, args: Args, ts: TrainState, trained_over: list[dict], meta: dict) -> None:
    """checkpoint.msgpack at `path` (all a resume needs), envstate.msgpack beside it (the robots,
    for a resume that goes on bit for bit) and selector.msgpack."""
    args_json = json.dumps(dataclasses.asdict(args))
    write_blob(Path(path).with_name("envstate.msgpack"), {
        "format": CHECKPOINT_FORMAT + "/envstate", "iteration": int(ts.iteration),
        "env_state": to_numpy(go1_env.compact_state(ts.env_state)),  # [M, N/M, ...] each
        "ep_return": np.asarray(ts.ep_return)})
    payload = {
        "format": CHECKPOINT_FORMAT,
        "args": args_json,
        "trained_over": json.dumps(trained_over),
        "meta": json.dumps(meta),
        "iteration": int(ts.iteration), "updates": int(ts.updates),
        "q_params": serialization.to_state_dict(to_numpy(ts.q_params)),
        "target_params": serialization.to_state_dict(to_numpy(ts.target_params)),
        "opt_state": serialization.to_state_dict(to_numpy(ts.opt_state)),
        "normalizer": serialization.to_state_dict(to_numpy(ts.normalizer)),
        "key": np.asarray(ts.key),
    }
    if sum(x.nbytes for x in jax.tree.leaves(ts.replay)) <= REPLAY_SAVE_LIMIT:
        payload["replay"] = serialization.to_state_dict(to_numpy(ts.replay))
    write_blob(path, payload)
    save_selector(Path(path).with_name("selector.msgpack"), args, ts.q_params, ts.normalizer,
                  trained_over, meta)


@dataclass(frozen=True)
class Selector:
    """A trained selector, rebuilt from its selector.msgpack alone."""

    params: dict  # online Q-network params
    normalizer: Normalizer
    q_hidden: tuple[int, ...]
    look_ahead: np.ndarray  # [K, 2] its look-ahead scan's points (selector_obs), K = 0 without
    decision_steps: int  # policy steps per decision
    speeds: tuple[float, ...]  # its experts' speeds: four, or the one expert of --experts single
    trained_over: list  # [{"speed", "sha256"}] of each expert's policy.msgpack
    env_config: dict  # the EnvConfig it trained with, as saved
    meta: dict  # provenance: runs (each one's command, commit, device, date, wall_time_s),
    #             wall_time_s (all runs), env_steps, iteration, map_seeds, date (of the file)


def load_selector(path) -> Selector:
    """The selector of a selector.msgpack; refuses a corrupt file and any other kind of file (a
    training checkpoint too)."""
    payload = read_blob(path)
    if payload.get("format") != SELECTOR_FORMAT:
        what = ("a training checkpoint (for --resume); load the selector.msgpack written beside it"
                if payload.get("format") == CHECKPOINT_FORMAT
                else f"of format {payload.get('format')!r}, expected {SELECTOR_FORMAT!r}")
        raise CheckpointError(f"{path} is not a selector file: it is {what}")
    net = json.loads(payload["net"])
    look_ahead = np.asarray(net["look_ahead_points"], np.float32).reshape(-1, 2)
    if net["obs_size"] != OBS_SIZE + len(look_ahead) or tuple(net["commands"]) != TIERS:
        raise CheckpointError(f"{path} maps {net['obs_size']} observations ({len(look_ahead)} "
                              f"look-ahead points) to speeds {net['commands']}; this code uses "
                              f"{OBS_SIZE} + the look-ahead points -> {list(TIERS)}")
    q_hidden = tuple(net["q_hidden"])
    widths = (net["obs_size"], *q_hidden, len(TIERS))
    params = payload["q_params"]
    shapes = [tuple(np.shape(params.get(f"Dense_{i}", {}).get("kernel")))
              for i in range(len(widths) - 1)]
    if shapes != list(zip(widths[:-1], widths[1:])) or len(params) != len(widths) - 1:
        raise CheckpointError(f"{path}: its Q-network's layers do not match its widths {q_hidden}")
    norm = payload["normalizer"]
    return Selector(params=jax.tree.map(jnp.asarray, params),
                    normalizer=Normalizer(mean=jnp.asarray(norm["mean"]),
                                          var=jnp.asarray(norm["var"]),
                                          count=jnp.asarray(norm["count"])),
                    q_hidden=q_hidden, look_ahead=look_ahead,
                    decision_steps=int(net["decision_steps"]),
                    speeds=tuple(float(s) for s in payload["speeds"]),
                    trained_over=json.loads(payload["trained_over"]),
                    env_config=json.loads(payload["args"])["env"], meta=json.loads(payload["meta"]))


HOST_FIELDS = ("iterations", "expert_dir", "out_dir", "resume", "overwrite", "allow_cpu",
               "checkpoint_every_s", "report_episodes", "export", "export_dir")
"""Args a resumed run may change; all others must be those the checkpoint was trained with."""


def flat_fields(d: dict, prefix: str = "--") -> dict:
    """A nested Args dict as {flag: value}: {"--env.kp": 20.0, ...}."""
    out = {}
    for k, v in d.items():
        flag = prefix + k.replace("_", "-")
        out.update(flat_fields(v, flag + ".") if isinstance(v, dict) else {flag: v})
    return out


def read_checkpoint(path, args: Args, trained_over: list[dict]) -> dict:
    """The payload of a checkpoint this run can continue, else a one-line refusal."""
    payload = read_blob(path)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a selector training checkpoint (format "
                              f"{payload.get('format')!r}, expected {CHECKPOINT_FORMAT!r})")
    host = {"--" + f.replace("_", "-") for f in HOST_FIELDS}
    saved = flat_fields(json.loads(payload["args"]))
    now = flat_fields(json.loads(json.dumps(dataclasses.asdict(args))))
    diff = [f"{k} {saved.get(k)} (this run: {v})" for k, v in now.items()
            if k not in host and saved.get(k) != v]
    diff += [f"{k} {v} (this run has no such flag)" for k, v in saved.items() if k not in now]
    if diff:
        raise CheckpointError(f"cannot resume {path}: it was trained with " + ", ".join(diff))
    if not same_experts(json.loads(payload["trained_over"]), trained_over):
        raise CheckpointError(f"cannot resume {path}: the experts in {args.expert_dir} are not the "
                              "files it was trained over (sha256 differs)")
    return payload


def restore(payload: dict, envstate_path: Path, init_ts: TrainState, args: Args,
            env_params) -> TrainState:
    """init_ts (a fresh init of the same run) with the checkpoint's state put in, each array
    placed as init_ts's is (so the iteration compiles, or loads from the cache, as it does for a
    fresh run). The robots are envstate_path's when it holds this iteration's, else init_ts's:
    every iteration ends every episode, so they only lose their reset draws."""
    ts = init_ts
    fs = serialization.from_state_dict
    put = lambda template, saved: jax.tree.map(jnp.asarray, fs(template, saved))  # noqa: E731
    ts = ts.replace(q_params=put(ts.q_params, payload["q_params"]),
                    target_params=put(ts.target_params, payload["target_params"]),
                    opt_state=put(ts.opt_state, payload["opt_state"]),
                    normalizer=put(ts.normalizer, payload["normalizer"]),
                    key=jnp.asarray(payload["key"], ts.key.dtype),
                    iteration=jnp.asarray(payload["iteration"], jnp.int32),
                    updates=jnp.asarray(payload["updates"], jnp.int32))
    blob = read_blob(envstate_path) if envstate_path.is_file() else {}
    if (blob.get("iteration") == payload["iteration"]
            and np.shape(blob["ep_return"]) == tuple(init_ts.ep_return.shape)):
        compact = blob["env_state"]
        states = [go1_env.expand_state(jax.tree.map(lambda x: x[k], env_params),
                                       {f: np.asarray(v)[k] for f, v in compact.items()})
                  for k in range(args.num_maps)]
        ts = ts.replace(env_state=stack_params(states), ep_return=jnp.asarray(blob["ep_return"]))
    else:
        print(f"note: no envstate.msgpack of this iteration beside the checkpoint "
              f"({envstate_path}); the robots start fresh episodes")
    if "replay" in payload:
        ts = ts.replace(replay=put(ts.replay, payload["replay"]))
    else:
        print("note: the checkpoint holds no replay buffer (larger than REPLAY_SAVE_LIMIT); it "
              "refills from now on")
    return jax.tree.map(lambda x, like: jax.device_put(x, like.sharding), ts, init_ts)


# ----------------------------------------------------------------------------------------------
# Host helpers: stop signals, the worker thread, logs, plots, provenance
# ----------------------------------------------------------------------------------------------

STOP_WAIT_S = 5.0
"""After a stop signal, how long the run waits for the running iteration before it writes the
last finished one instead (s)."""


class Interrupted(Exception):
    """A stop was asked STOP_WAIT_S ago and the work in the worker thread is still running."""


class StopRequest:
    """SIGINT / SIGTERM while a run is in `with`: the first asks it to checkpoint and stop, a
    second exits at once, leaving only whole files (checkpoints are renamed into place), no temp
    file and no empty folder of this run."""

    def __init__(self, out: Path):
        self.out, self.out_existed = out, out.exists()
        self.signum: Optional[int] = None
        self.at = 0.0  # time.monotonic() of the first signal
        self.previous = {}

    def __enter__(self) -> "StopRequest":
        for s in (signal.SIGINT, signal.SIGTERM):
            self.previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)

    def _handle(self, signum, frame):
        # os.write, not print: the handler may interrupt a print of the main thread
        if self.signum is None:
            self.signum, self.at = signum, time.monotonic()
            os.write(1, f"signal {signum}: checkpointing the next finished iteration (after "
                        f"{STOP_WAIT_S:.0f} s, the last one) and stopping; a second signal exits "
                        "at once\n".encode())
            return
        if self.out.is_dir():
            for tmp in self.out.glob("*.tmp"):
                tmp.unlink(missing_ok=True)
            if not self.out_existed and not any(self.out.iterdir()):
                self.out.rmdir()
        os.write(1, f"signal {signum} again: exiting now; the last whole checkpoint stays\n"
                 .encode())
        os._exit(128 + signum)


def in_worker(stop: StopRequest, fn, *fn_args):
    """fn(*fn_args) in a worker thread, its result made ready there; the main thread waits in
    short slices so that signal handlers run even while a long jitted call is inside XLA.
    Raises Interrupted if a stop was asked STOP_WAIT_S ago and fn is still running."""
    box = {}

    def work():
        try:
            box["out"] = jax.block_until_ready(fn(*fn_args))
        except BaseException as e:  # handed to the main thread
            box["error"] = e

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.1)
        waited = time.monotonic() - stop.at
        if stop.signum is not None and waited > STOP_WAIT_S and worker.is_alive():
            raise Interrupted
    if "error" in box:
        raise box["error"]
    return box["out"]


def write_csv(path: Path, rows: list[dict]) -> None:
    """All rows so far, written to a temp file and renamed (a crash never leaves half a log)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[-1].keys()))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def fmt_eta(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def plot_curve(csv_path: Path, png_path: Path, title: str, column: str = "charts/episodic_return",
               window: int = 10) -> None:
    """One log column per iteration (light) and its moving average (dark), as a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["iteration"]) for r in rows])
    y = np.array([float(r[column]) for r in rows])
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(x, y, color="tab:blue", alpha=0.3, lw=1, label="per iteration")
    if len(y) >= 2:
        w = min(window, len(y))
        ax.plot(x[w - 1:], np.convolve(y, np.ones(w) / w, mode="valid"), color="tab:blue", lw=2,
                label=f"{w}-iteration moving average")
    ax.set(xlabel="iteration", ylabel=column.split("/")[-1].replace("_", " "), title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = png_path.with_name(png_path.name + ".tmp")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, png_path)


def choice_report(choices: np.ndarray, out: Path, title: str) -> str:
    """choices.md (a table) and choices.png (stacked bars) of the chosen speeds per terrain type;
    returns the table."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    (out / "choices.md").write_text(f"{title}\n\n{table}\n")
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
    fig.savefig(out / "choices.png")
    plt.close(fig)
    return table


def _suppressed(cls, name: str) -> bool:
    hint = typing.get_type_hints(cls, include_extras=True)[name]
    return typing.get_origin(hint) is typing.Annotated and any(
        "Suppress" in repr(m) for m in hint.__metadata__)


def changed_flags(obj, default, prefix: str = "--") -> list[str]:
    """The command-line flags (tyro's syntax) that turn config `default` into `obj`."""
    flags = []
    for f in dataclasses.fields(obj):
        value, base = getattr(obj, f.name), getattr(default, f.name)
        if value == base or _suppressed(type(obj), f.name):
            continue
        name = prefix + f.name.replace("_", "-")
        if dataclasses.is_dataclass(value) and dataclasses.is_dataclass(base):
            flags += changed_flags(value, base, name + ".")
        elif isinstance(value, bool):
            flags.append(name if value else f"{prefix}no-{f.name.replace('_', '-')}")
        elif isinstance(value, tuple):
            flags += [name, *(str(v) for v in value)]
        else:
            flags += [name, str(value)]
    return flags


def command_line(args: Args) -> str:
    """The command that runs `args`: python ddqn_speed.py, --experts and the flags that differ
    from that kind's recipe."""
    kind = [] if args.experts == "four" else ["--experts", args.experts]
    return shlex.join(["python", "ddqn_speed.py", *kind,
                       *changed_flags(args, recipe(args.experts))])


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def git_commit() -> str:
    """The commit of this file's checkout (with -dirty if it has changes), or 'unknown'."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"],
                              cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def refuse_existing_run(args: Args, out: Path) -> None:
    """Refuse a run that would write over another: a fresh run into a folder that holds one, or
    --overwrite of the folder whose checkpoint --resume continues."""
    held = [name for name in RUN_FILES if (out / name).exists()]
    continues = args.resume is not None and Path(args.resume).resolve().parent == out.resolve()
    if args.overwrite and continues:
        raise CheckpointError(f"--overwrite would delete {args.resume}, which --resume continues; "
                              "pass one of them")
    if held and not args.overwrite and not continues:
        ckpt = out / "checkpoint.msgpack"
        how = (f"continue it with --resume {ckpt}" if ckpt.exists() else
               "it has no checkpoint.msgpack to resume, so choose another --out-dir")
        raise CheckpointError(f"{out} already holds a run ({', '.join(held)}): {how}, or replace "
                              "it with --overwrite")


# ----------------------------------------------------------------------------------------------
# Host loop
# ----------------------------------------------------------------------------------------------

def train(args: Args) -> Path:
    """Train (or continue) a selector into args.run_dir; returns its checkpoint's path. A stop
    signal checkpoints and returns early (exits, if the running step cannot be waited for)."""
    out = args.run_dir
    with StopRequest(out) as stop:
        return run_training(args, stop)


def run_training(args: Args, stop: StopRequest) -> Path:
    out = args.run_dir
    ckpt, csv_path = out / "checkpoint.msgpack", out / "log.csv"
    experts, actor_hidden, files = load_experts(args.expert_dir, args.speeds)
    trained_over = [{"speed": f["speed"], "sha256": f["sha256"]} for f in files]
    payload = read_checkpoint(args.resume, args, trained_over) if args.resume else None
    t0, device = time.time(), jax.devices()[0].device_kind
    this_run = {"command": command_line(args), "commit": git_commit(), "device": device,
                "date": utc_now()}
    before = json.loads(payload["meta"]) if payload else {"runs": [], "wall_time_s": 0.0,
                                                          "env_steps": 0}
    steps_per_iter = args.num_envs * args.decisions_per_iteration * args.decision_steps
    ts, env_steps, on_disk = None, before["env_steps"], None  # on_disk: iteration in out's files
    it = 0

    def meta() -> dict:
        """Provenance: every run that trained it (a resume appends one), the wall time of all."""
        wall = time.time() - t0
        return {"runs": before["runs"] + [{**this_run, "wall_time_s": round(wall, 1)}],
                "wall_time_s": round(before["wall_time_s"] + wall, 1), "env_steps": env_steps,
                "iteration": it, "map_seeds": list(args.map_seeds), "date": utc_now()}

    def checkpoint():
        nonlocal on_disk
        save_checkpoint(ckpt, args, ts, trained_over, meta())
        if csv_path.is_file():
            plot_curve(csv_path, out / "curve.png",
                       f"DDQN selector ({args.experts}): mean selector episode return (Eq. 4)")
        on_disk = it

    def closing_lines(status: str) -> None:
        written = ", ".join(n for n in OUTPUTS if (out / n).is_file())
        print(status)
        print(f"outputs in {out}/: {written or 'none'}")
        if on_disk is not None:
            resume = dataclasses.replace(args, resume=str(ckpt), out_dir=None, overwrite=False)
            print(f"resume (a larger --iterations trains further): {command_line(resume)}",
                  flush=True)

    try:
        print(f"building {args.num_maps} training maps and {args.num_envs} robots ...", flush=True)
        env, env_params = in_worker(stop, make_maps, args)
        init, train_iteration, greedy_choices = make_train(args, env, actor_hidden)
        ts = in_worker(stop, init, jax.random.PRNGKey(args.seed), env_params)
        rows = []
        if payload:
            ts = restore(payload, Path(args.resume).with_name("envstate.msgpack"), ts, args,
                         env_params)
            if csv_path.is_file():  # rows a crash wrote after the checkpoint are dropped
                with open(csv_path) as f:
                    rows = [r for r in csv.DictReader(f) if int(r["iteration"]) < int(ts.iteration)]
            print(f"resumed {args.resume} at iteration {int(ts.iteration)} "
                  f"({env_steps:,} env steps)")
            on_disk = int(ts.iteration) if Path(args.resume).resolve() == ckpt.resolve() else None
        if args.overwrite and not payload:
            for name in OUTPUTS:
                (out / name).unlink(missing_ok=True)
        it = int(ts.iteration)
        which = "four experts" if args.experts == "four" else f"the {args.speeds[0]} m/s expert"
        print(f"DDQN selector over {which}: {args.num_envs} robots on {args.num_maps} maps "
              f"(seeds {list(args.map_seeds)}), "
              f"{args.iterations} iterations of {args.decisions_per_iteration} decisions "
              f"({steps_per_iter:,} env steps each), {args.updates_per_iteration} updates of "
              f"{args.batch_size} per iteration [{device}]", flush=True)
        if it < args.iterations:
            print("compiling one training iteration ...", flush=True)
            t = time.time()
            step = in_worker(stop, lambda: train_iteration.lower(ts, env_params, experts).compile())
            print(f"compiled in {time.time() - t:.1f} s", flush=True)
        last_ckpt = time.time()
        while it < args.iterations and stop.signum is None:
            t = time.time()
            new_ts, metrics = in_worker(stop, lambda: step(ts, env_params, experts))
            metrics = jax.device_get(metrics)
            dt = time.time() - t
            diverged = it >= args.learning_starts and not np.isfinite(metrics["losses/td_loss"])
            if diverged or not bool(all_finite(new_ts.q_params)):
                raise SystemExit(f"error: NaN in the TD loss or the Q-network in iteration {it}; "
                                 f"training stopped, last good checkpoint: "
                                 f"{ckpt if on_disk is not None else 'none written'}")
            ts, it = new_ts, it + 1
            env_steps += steps_per_iter
            row = {"iteration": it - 1, "env_steps": env_steps, "charts/SPS": steps_per_iter / dt}
            row.update({k: float(v) for k, v in metrics.items() if k != "choices"})
            for k, name in enumerate(TERRAIN_TYPES):
                total = max(metrics["choices"][k].sum(), 1)
                row.update({f"choice/{name}/{s}": float(metrics["choices"][k][j] / total)
                            for j, s in enumerate(TIERS)})
            rows.append(row)
            write_csv(csv_path, rows)
            td = f"{row['losses/td_loss']:.4f}" if np.isfinite(row["losses/td_loss"]) else "-"
            print(f"it {it:4d}/{args.iterations} | eps {row['charts/epsilon']:.2f} | return "
                  f"{row['charts/episodic_return']:6.2f} | "
                  f"R/decision {row['charts/decision_reward']:.3f} | "
                  f"speed {row['speed/forward']:.2f} m/s | falls {row['episode/fall_rate']:.3f} | "
                  f"td {td} | SPS {row['charts/SPS']:,.0f} | "
                  f"ETA {fmt_eta((args.iterations - it) * dt)}", flush=True)
            if (time.time() - last_ckpt >= args.checkpoint_every_s or it >= args.iterations
                    or stop.signum is not None):
                checkpoint()
                last_ckpt = time.time()
        if stop.signum is not None:
            if on_disk != it:  # the signal came before the first iteration finished
                checkpoint()
            closing_lines(f"stopped by signal {stop.signum} at iteration {it} of "
                          f"{args.iterations}; checkpoint {ckpt} (iteration {it})")
            return ckpt
        if on_disk != it:  # resumed from elsewhere with nothing left to train
            checkpoint()
        if args.report_episodes > 0:
            counts = in_worker(stop, greedy_choices, ts.q_params, ts.normalizer, env_params,
                               experts, jax.random.PRNGKey(args.seed + 1))
            robots = args.num_maps * max(1, args.report_episodes // args.num_maps)
            print(choice_report(np.asarray(counts), out, f"Chosen speed per terrain type: greedy "
                                f"selector ({args.experts}), {args.decisions_per_iteration} "
                                f"decisions of each of {robots} robots on the training maps"))
        closing_lines(f"done: {env_steps:,} env steps, {meta()['wall_time_s']:.0f} s over all its "
                      f"runs (this one {time.time() - t0:.0f} s)")
        return ckpt
    except Interrupted:
        # the worker is still inside XLA: write what the run has, then leave without joining it
        if ts is not None and on_disk != it:
            checkpoint()
            status = (f"stopped by signal {stop.signum} inside a running step; checkpoint {ckpt} "
                      f"(iteration {it})")
        else:
            status = (f"stopped by signal {stop.signum}; "
                      + (f"{ckpt} (iteration {on_disk}) is unchanged" if on_disk is not None
                         else "nothing written (the first state was not ready yet)"))
        closing_lines(status)
        sys.stderr.flush()
        os._exit(0)  # the running step stays inside XLA in its worker thread


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    try:
        argv = sys.argv[1:] if argv is None else list(argv)
        args = terrain_lib.parse_cli(Args, argv, default=recipe(experts_flag(argv)))
        go1_env.check_ranges(args)
        try:
            terrain_lib.tier_row(args.expert_speed)
        except TerrainError as e:
            raise EnvError(f"--expert-speed: {e}") from None
        if args.num_envs % args.num_maps:
            raise EnvError(f"--num-envs {args.num_envs} must divide by --num-maps {args.num_maps}")
        last = args.map_seeds[-1]
        if last >= min(terrain_lib.EVAL_SEEDS):
            raise EnvError(f"--env.terrain.seed {args.env.terrain.seed}: the training maps' seeds "
                           f"{args.map_seeds[0]}..{last} must lie below the evaluation seeds "
                           f"({min(terrain_lib.EVAL_SEEDS)})")
        if args.buffer_size < args.num_envs:
            raise EnvError(f"--buffer-size {args.buffer_size} must hold one decision of every "
                           f"robot (--num-envs {args.num_envs})")
        if args.env.terrain.layout != "eval":
            raise EnvError("--env.terrain.layout must be eval: the selector trains on the paper's "
                           "mixed layout")
        if args.env.auto_reset:
            raise EnvError("--env.auto-reset must stay off: the selector resets its robots itself")
        if args.decision_steps % 2 or args.env.max_steps % args.decision_steps:
            raise EnvError(f"--decision-steps {args.decision_steps} must be even (Eq. 4 takes the "
                           f"window's halves) and divide the episode's {args.env.max_steps} "
                           "policy steps")
        if 0 < args.look_ahead_m < args.look_ahead_spacing_m:
            raise EnvError(f"--look-ahead-m {args.look_ahead_m:g} is shorter than one "
                           f"--look-ahead-spacing-m ({args.look_ahead_spacing_m:g})")
        if args.look_ahead_m > 0 and not args.look_ahead_lines:
            raise EnvError("--look-ahead-lines needs at least one line for a look-ahead scan")
        if args.export is not None:
            load_selector(args.export)  # refused here, in one line
        else:
            refuse_existing_run(args, args.run_dir)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def export_onnx(selector_path, export_dir) -> Path:
    """--export: the selector of a selector.msgpack as selector.onnx (obs [n, 235 + K] ->
    Q-values [n, 4], its observation normaliser inside the graph) and selector.json: the command
    of each Q-value, the experts that run them, the decision period, the look-ahead scan's K
    points and the sha256 of each expert file it was trained over (export those with
    ppo_expert.py --export; deploy/run_onnx.py runs them)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    sel = load_selector(selector_path)
    const = lambda name, x: numpy_helper.from_array(np.asarray(x, np.float32), name)  # noqa: E731
    norm = jax.tree.map(np.asarray, sel.normalizer)
    inits = [const("mean", norm.mean), const("std", np.sqrt(norm.var + 1e-8)),
             const("lo", -10.0), const("hi", 10.0)]  # normalize's clip
    nodes = [helper.make_node("Sub", ["obs", "mean"], ["centred"]),
             helper.make_node("Div", ["centred", "std"], ["scaled"]),
             helper.make_node("Clip", ["scaled", "lo", "hi"], ["x0"])]
    n = len(sel.q_hidden)
    for k in range(n + 1):  # QNetwork's Dense_k (x @ kernel + bias), ELU between them
        layer = sel.params[f"Dense_{k}"]
        inits += [const(f"w{k}", layer["kernel"]), const(f"b{k}", layer["bias"])]
        out = "q_values" if k == n else f"z{k}"
        nodes.append(helper.make_node("Gemm", [f"x{k}", f"w{k}", f"b{k}"], [out]))
        if k < n:
            nodes.append(helper.make_node("Elu", [out], [f"x{k + 1}"]))
    io = lambda name, size: helper.make_tensor_value_info(  # noqa: E731
        name, TensorProto.FLOAT, ["batch", size])
    graph = helper.make_graph(nodes, "selector", [io("obs", OBS_SIZE + len(sel.look_ahead))],
                              [io("q_values", len(TIERS))], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    sidecar = {
        "format": "dual-layer-go1/onnx-selector/1", "onnx": "selector.onnx", "input": "obs",
        "output": "q_values", "commands": list(TIERS), "experts": list(sel.speeds),
        "decision_steps": sel.decision_steps,
        "decision_dt": sel.decision_steps * sel.env_config["ctrl_dt"],
        "observation": "the experts' observation (expert_<speed>.json) at the decision, before "
                       "the chosen command is written into it, then the look-ahead scan",
        "look_ahead": {"points": sel.look_ahead.tolist(), "offset": 0.5, "clip": 1.0,
                       "scale": go1_env.OBS_SCALES["height"],
                       "formula": "scale * clip(trunk z - offset - ground height at each point "
                                  "(x ahead, y left, trunk yaw frame), +-clip), no noise"},
        "trained_over": sel.trained_over,
        "source": {"file": str(selector_path), "sha256": file_sha256(selector_path)},
        "meta": sel.meta,
    }
    folder = Path(export_dir)
    folder.mkdir(parents=True, exist_ok=True)
    onnx.save(model, folder / "selector.onnx")
    (folder / "selector.json").write_text(json.dumps(sidecar, indent=1) + "\n")
    print(f"wrote {folder / 'selector.onnx'} ({(folder / 'selector.onnx').stat().st_size / 1e6:.1f}"
          f" MB) and selector.json")
    return folder / "selector.onnx"


def main(args: Args) -> None:
    try:
        if args.export is not None:
            export_onnx(args.export, args.export_dir)
            return
        if jax.default_backend() == "cpu" and not args.allow_cpu:
            raise CheckpointError(
                "no GPU or TPU found: a default run would take days on this CPU; to try it here "
                "anyway pass --allow-cpu with small sizes, e.g. --num-envs 16 --num-maps 1 "
                "--iterations 4 --updates-per-iteration 10 --batch-size 256 --report-episodes 16")
        train(args)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


if __name__ == "__main__":
    main(parse_args())
