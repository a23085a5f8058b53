"""PPO speed expert: trains the Go1 to track forward-speed commands on one tier's terrain.

    python ppo_expert.py --speed 3.5        # the 3.5 m/s expert, into runs/ppo_3.5

The lower layer of the paper (Zhang et al., "Dual-Layer Reinforcement Learning for Quadruped
Robot Locomotion and Speed Control in Complex Environments", Appl. Sci. 14(19):8697, 2024, §2.7,
Tables 1-2): one expert per speed tier (0.5 / 1.5 / 2.5 / 3.5 m/s), each trained on its own row
of Table 2 (command range, terrain) with the Table 1 rewards. PPO as in rsl_rl v1.0.2 /
legged_gym (clipped surrogate, clipped value loss, entropy bonus, GAE, adaptive-KL learning rate,
gradient clipping) in pure JAX. How it differs from the paper, which gives no PPO settings:
rsl_rl's hyperparameters; a running observation normaliser saved with the policy; a per-tier
recipe in the defaults: reward weights (go1_env.TIER_REWARDS), the training ground
(go1_env.TIER_GROUND: the 2.5 m/s row for the 3.5 m/s expert), handover starts
(go1_env.TIER_START_SPEED: the 0.5 / 1.5 / 2.5 m/s experts start half their episodes already
running) and the training length (TIER_STEPS). `--speed S` alone trains tier S's recipe;
--env.terrain-tier, --env.start-speed-max and --total-timesteps override it.

A run folder holds checkpoint.msgpack + envstate.msgpack (what --resume needs), policy.msgpack
(the light expert that ddqn_speed.py and `python evaluate.py --expert PATH` load), log.csv and
curve.png, all rewritten at every checkpoint. Ctrl-C or SIGTERM stops a run within seconds with a
checkpoint; a second signal exits at once.

Layout: Args -> containers -> networks -> PPO maths -> checkpoint and policy files -> make_train
(one jitted PPO iteration) -> host helpers -> train (the host loop) -> parse_args -> main.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import go1_env
import terrain as terrain_lib
from go1_env import EnvConfig, EnvError, NUM_ACTIONS, OBS_SIZE
from terrain import TerrainError


# Training length per tier (docs/implementation.md, "How the shipped experts and selectors were
# made"), together with the ground and handover starts of go1_env.TIER_GROUND / TIER_START_SPEED:
# `python ppo_expert.py --speed S` with nothing else is the recipe of the shipped expert of tier S.
# The 1.5 m/s expert takes twice the steps: it learns slowest of the four (its terrain curriculum
# leaves level 0 only after about 80 M steps, and its command curriculum opens past 1 m/s later).
TIER_STEPS = {0.5: 100_000_000, 1.5: 200_000_000, 2.5: 100_000_000, 3.5: 100_000_000}


@dataclass(frozen=True)
class Args:
    """Train one speed expert with PPO (defaults: rsl_rl / legged_gym's PPO config)."""

    speed: float = 2.5
    """Speed tier to train (m/s): one of 0.5, 1.5, 2.5, 3.5."""
    total_timesteps: Optional[int] = None
    """Environment steps to train for (all robots together), rounded up to whole iterations;
    None = the tier's recipe (TIER_STEPS)."""
    num_envs: int = 8192
    """Parallel robots; must divide by the number of devices and by num_minibatches."""
    num_steps: int = 24
    """Policy steps per robot per iteration (rollout length)."""
    update_epochs: int = 5
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate."""
    adaptive_lr: bool = True
    """rsl_rl's rule after every minibatch: lr /= 1.5 if KL > 2 desired_kl, lr *= 1.5 if
    KL < desired_kl / 2 (kept within [1e-5, 1e-2])."""
    desired_kl: float = 0.01
    """Target KL between the rollout policy and the updated policy."""
    gamma: float = 0.99
    """Discount per 0.02 s step."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_coef: float = 0.2
    """PPO ratio clip, also the value clip."""
    clip_value_loss: bool = True
    """Clip the value update around the rollout value (rsl_rl)."""
    ent_coef: float = 0.01
    """Entropy bonus."""
    vf_coef: float = 1.0
    """Value-loss weight."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    init_noise_std: float = 1.0
    """Initial action standard deviation (state-independent, learned)."""
    actor_hidden: tuple[int, ...] = (512, 256, 128)
    """Policy MLP widths (ELU), legged_gym's."""
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    """Value MLP widths (ELU)."""
    seed: int = 1
    """Seed of everything: networks, robots, noise."""
    out_dir: Optional[str] = None
    """Run folder; default: the folder of --resume, else runs/ppo_<speed>."""
    resume: Optional[str] = None
    """checkpoint.msgpack to continue from (same tier and networks); the run goes on to
    total_timesteps with this command line's settings."""
    overwrite: bool = False
    """Replace the run already in the run folder (its checkpoint, policy, log and curve)."""
    allow_cpu: bool = False
    """Train even where JAX finds no accelerator (useful with a small --num-envs)."""
    checkpoint_every_s: float = 180.0
    """Wall-clock seconds between checkpoints; one is also written at the end and on a stop."""
    log_every_s: float = 10.0
    """Wall-clock seconds between progress lines (0: one per iteration)."""
    export: tuple[str, ...] = ()
    """Instead of training: write these policy.msgpack files as ONNX, each with a JSON sidecar,
    into --export-dir (for deploy/run_onnx.py)."""
    export_dir: str = "runs/export"
    """Folder of --export's files."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The environment (its tier comes from --speed)."""

    RANGES: ClassVar[dict[str, tuple[float, float]]] = dict(
        speed=(0.5, 3.5), total_timesteps=(1, 10**13), num_envs=(1, 1_048_576),
        num_steps=(1, 10_000), update_epochs=(1, 1000), num_minibatches=(1, 1_048_576),
        learning_rate=(1e-6, 1.0), desired_kl=(1e-6, 10.0), gamma=(0.0, 1.0),
        gae_lambda=(0.0, 1.0), clip_coef=(1e-3, 10.0), ent_coef=(0.0, 10.0), vf_coef=(0.0, 100.0),
        max_grad_norm=(1e-3, 1e6), init_noise_std=(1e-3, 10.0), actor_hidden=(1, 8192),
        critic_hidden=(1, 8192), seed=(0, 2**31 - 1), checkpoint_every_s=(1.0, 1e7),
        log_every_s=(0.0, 1e7))

    def __post_init__(self):
        # the env trains this tier; parse_args refuses a speed that is none
        if any(abs(self.speed - t) < 1e-6 for t in terrain_lib.TIERS):
            tier = terrain_lib.tier_row(self.speed).speed
            object.__setattr__(self, "env", dataclasses.replace(self.env, tier=tier))
            if self.total_timesteps is None:
                object.__setattr__(self, "total_timesteps", TIER_STEPS[tier])

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        return max(1, math.ceil(self.total_timesteps / self.batch_size))

    @property
    def run_dir(self) -> Path:
        if self.out_dir is not None:
            return Path(self.out_dir)
        return Path(self.resume).parent if self.resume else Path(f"runs/ppo_{self.speed}")


# ----------------------------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------------------------

@struct.dataclass
class Normalizer:
    """Running mean and variance of observations (parallel Welford); saved with the policy."""

    mean: jax.Array  # [235]
    var: jax.Array  # [235]
    count: jax.Array  # []


@struct.dataclass
class TrainState:
    params: dict  # {"actor": ..., "critic": ..., "log_std": [12]}
    opt_state: optax.OptState
    normalizer: Normalizer
    lr: jax.Array  # [] current learning rate
    command_range: jax.Array  # [2] forward-speed commands of new episodes (command curriculum)
    env_state: go1_env.State  # [num_envs] robots
    key: jax.Array
    iteration: jax.Array  # [] int


@struct.dataclass
class Transition:
    obs: jax.Array  # [T, N, 235] raw observations the actions were taken on
    action: jax.Array  # [T, N, 12]
    logp: jax.Array  # [T, N]
    mean: jax.Array  # [T, N, 12] rollout policy mean (for the KL)
    value: jax.Array  # [T, N]
    reward: jax.Array  # [T, N] with gamma V(final obs) added on truncation
    done: jax.Array  # [T, N] terminated or truncated


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------

class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.elu(nn.Dense(width)(x))
        init = nn.initializers.variance_scaling(self.out_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.out, kernel_init=init)(x)


def make_networks(actor_hidden, critic_hidden):
    """The Gaussian policy's mean network (small last layer: start near the default pose) and
    the value network."""
    return MLP(tuple(actor_hidden), NUM_ACTIONS, out_scale=0.01), MLP(tuple(critic_hidden), 1)


# ----------------------------------------------------------------------------------------------
# PPO maths: small named functions, each unit-tested
# ----------------------------------------------------------------------------------------------

def normalizer_init(size: int = OBS_SIZE) -> Normalizer:
    # a strong float32 count, as a restored checkpoint's is: a weakly typed one would give a fresh
    # run and its resumes two compiled iterations (two compilation-cache entries)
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


def gaussian_logp(mean, log_std, action):
    """log N(action; mean, exp(log_std)^2), summed over the action dimensions."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
    """KL(old || new) of diagonal Gaussians, summed over the action dimensions (rsl_rl's)."""
    spread = jnp.exp(2 * log_std_old) + jnp.square(mean_old - mean_new)
    return jnp.sum(log_std_new - log_std_old + spread / (2 * jnp.exp(2 * log_std_new)) - 0.5, axis=-1)


def compute_gae(reward, value, done, last_value, gamma, lam):
    """Generalised advantage estimation over a rollout [T, N]; returns (advantages, returns).

    done[t] means the episode ended after step t: no bootstrap across it (a truncation's
    bootstrap is already in reward[t])."""
    def body(carry, x):
        next_adv, next_value = carry
        r, v, d = x
        not_done = 1.0 - d
        delta = r + gamma * next_value * not_done - v
        adv = delta + gamma * lam * not_done * next_adv
        return (adv, v), adv

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value),
                          (reward, value, done.astype(reward.dtype)), reverse=True)
    return adv, adv + value


def policy_loss_fn(logp, logp_old, adv, clip):
    """Clipped surrogate (to minimise): mean max(-A r, -A clip(r, 1-c, 1+c))."""
    ratio = jnp.exp(logp - logp_old)
    return jnp.mean(jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1 - clip, 1 + clip)))


def value_loss_fn(value, value_old, returns, clip, clip_value: bool = True):
    """Squared error to the returns; clipped around the rollout value as in rsl_rl."""
    if not clip_value:
        return jnp.mean(jnp.square(returns - value))
    clipped = value_old + jnp.clip(value - value_old, -clip, clip)
    return jnp.mean(jnp.maximum(jnp.square(value - returns), jnp.square(clipped - returns)))


def curriculum_tracking(tracking_reward, edges, weight):
    """The unscaled tracking_lin_vel reward the command curriculum judges: the mean over the steps
    of robots that are not on the 'edges' robot (go1_env.EnvConfig.edges_share), which track
    less well and would otherwise hold the range back (0 if there are none)."""
    normal = 1.0 - edges
    return (tracking_reward * normal).sum() / jnp.maximum(normal.sum(), 1.0) / weight


def command_curriculum(command_range, tracking, top, threshold=0.8, step=0.5):
    """legged_gym's command curriculum: widen the top of the range by `step` (up to `top`) when
    the mean unscaled tracking_lin_vel reward exceeds `threshold`."""
    hi = jnp.where(tracking > threshold, jnp.minimum(command_range[1] + step, top), command_range[1])
    return command_range.at[1].set(hi)


def adapt_lr(lr, kl, desired_kl):
    """rsl_rl's adaptive schedule: shrink when the update moved too far, grow when too little."""
    lr = jnp.where(kl > 2.0 * desired_kl, jnp.maximum(1e-5, lr / 1.5), lr)
    return jnp.where((kl < desired_kl / 2.0) & (kl > 0.0), jnp.minimum(1e-2, lr * 1.5), lr)


# ----------------------------------------------------------------------------------------------
# Checkpoint and policy files: self-describing, atomic, checksummed
# ----------------------------------------------------------------------------------------------

MAGIC = b"GO1CKPT1"
CHECKPOINT_FORMAT = "dual-layer-go1/ppo-expert-checkpoint/1"
POLICY_FORMAT = "dual-layer-go1/ppo-expert-policy/1"
RUN_FILES = ("checkpoint.msgpack", "envstate.msgpack", "policy.msgpack", "log.csv", "curve.png")


class CheckpointError(Exception):
    """A checkpoint or policy file that cannot be used; the message is one line."""


def write_blob(path: Path, payload: dict) -> None:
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
        raise CheckpointError(f"{path} is truncated or corrupt (checksum mismatch, {len(raw)} bytes)")
    return serialization.msgpack_restore(body)


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def net_description(args: Args) -> dict:
    return {"obs_size": OBS_SIZE, "action_size": NUM_ACTIONS, "activation": "elu",
            "actor_hidden": list(args.actor_hidden), "critic_hidden": list(args.critic_hidden)}


@dataclass(frozen=True)
class Policy:
    """A frozen expert, rebuilt from its policy.msgpack alone."""

    tier: float  # m/s
    params: dict  # actor params
    normalizer: Normalizer
    actor_hidden: tuple[int, ...]
    env_config: dict  # the EnvConfig it trained with, as saved (JSON)
    meta: dict  # provenance: runs (each one's command, commit, device, date, wall_time_s),
    #             wall_time_s (all runs), env_steps, iteration, date (of the file)


def save_policy(path, tier: float, actor_hidden, actor_params, normalizer: Normalizer,
                args_json: str, meta: dict) -> None:
    """The light file evaluation loads (about 1.2 MB at the default widths): the actor, the
    observation normaliser, the widths, the tier, the training Args (env included) and `meta`."""
    write_blob(path, {
        "format": POLICY_FORMAT,
        "tier": float(tier),
        "net": json.dumps({"obs_size": OBS_SIZE, "action_size": NUM_ACTIONS, "activation": "elu",
                           "actor_hidden": list(actor_hidden)}),
        "args": args_json,
        "meta": json.dumps(meta),
        "params": serialization.to_state_dict(to_numpy(actor_params)),
        "normalizer": serialization.to_state_dict(to_numpy(normalizer)),
    })


def load_policy(path, expect_tier: Optional[float] = None) -> Policy:
    """The deterministic expert of a policy.msgpack; refuses a corrupt file, any other kind of
    file (a training checkpoint too) and, with expect_tier, an expert of another tier."""
    payload = read_blob(path)
    if payload.get("format") != POLICY_FORMAT:
        what = (f"of format {payload.get('format')!r}" if payload.get("format") != CHECKPOINT_FORMAT
                else "a training checkpoint (for --resume); load the policy.msgpack written "
                     "beside it")
        raise CheckpointError(f"{path} is not an expert policy file: it is {what}")
    net = json.loads(payload["net"])
    if net["obs_size"] != OBS_SIZE or net["action_size"] != NUM_ACTIONS:
        raise CheckpointError(f"{path} maps {net['obs_size']} observations to {net['action_size']} "
                              f"actions; this code uses {OBS_SIZE} -> {NUM_ACTIONS}")
    tier = float(payload["tier"])
    if expect_tier is not None and abs(tier - expect_tier) > 1e-6:
        raise CheckpointError(f"{path} is the {tier} m/s expert, expected the {expect_tier} m/s one")
    norm = payload["normalizer"]
    return Policy(
        tier=tier,
        params=jax.tree.map(jnp.asarray, payload["params"]),
        normalizer=Normalizer(mean=jnp.asarray(norm["mean"]), var=jnp.asarray(norm["var"]),
                              count=jnp.asarray(norm["count"])),
        actor_hidden=tuple(net["actor_hidden"]),
        env_config=json.loads(payload["args"])["env"],
        meta=json.loads(payload["meta"]),
    )


def policy_action(actor_hidden, actor_params, normalizer: Normalizer, obs):
    """Deterministic action (the Gaussian's mean) of an expert, obs [..., 235] -> [..., 12]."""
    actor, _ = make_networks(actor_hidden, ())
    return actor.apply({"params": actor_params}, normalize(normalizer, obs))


def save_checkpoint(path, args: Args, ts: TrainState, meta: dict) -> None:
    """checkpoint.msgpack (and envstate.msgpack, the robots) for --resume, then policy.msgpack
    beside it; each file atomic."""
    path = Path(path)
    host = jax.device_get(ts)
    args_json = json.dumps(dataclasses.asdict(args))
    write_blob(path.with_name("envstate.msgpack"), {
        "format": CHECKPOINT_FORMAT + "/envstate", "iteration": int(host.iteration),
        "state": go1_env.compact_state(host.env_state)})
    write_blob(path, {
        "format": CHECKPOINT_FORMAT,
        "tier": float(args.speed),
        "net": json.dumps(net_description(args)),
        "args": args_json,
        "meta": json.dumps(meta),
        "iteration": int(host.iteration),
        "params": serialization.to_state_dict(to_numpy(host.params)),
        "opt_state": serialization.to_state_dict(to_numpy(host.opt_state)),
        "normalizer": serialization.to_state_dict(to_numpy(host.normalizer)),
        "lr": float(host.lr),
        "command_range": np.asarray(host.command_range),
        "key": np.asarray(host.key),  # a raw uint32 PRNGKey
    })
    save_policy(path.with_name("policy.msgpack"), args.speed, args.actor_hidden,
                host.params["actor"], host.normalizer, args_json, meta)


def read_checkpoint(path, args: Args) -> dict:
    """A checkpoint's payload, refused unless this run can continue it (same tier, networks)."""
    payload = read_blob(path)
    if payload.get("format") != CHECKPOINT_FORMAT:
        what = ("an expert policy file, which holds no critic or optimiser: resume from the "
                "checkpoint.msgpack of its run" if payload.get("format") == POLICY_FORMAT
                else f"of format {payload.get('format')!r}")
        raise CheckpointError(f"cannot resume {path}: it is {what}")
    saved_net, net = json.loads(payload["net"]), net_description(args)
    diff = [f"{k}: {saved_net.get(k)} vs {v}" for k, v in net.items() if saved_net.get(k) != v]
    if abs(float(payload["tier"]) - args.speed) > 1e-6:
        diff.insert(0, f"tier: {payload['tier']} vs {args.speed}")
    if diff:
        raise CheckpointError(f"cannot resume {path}: it differs from this run in " + "; ".join(diff))
    return payload


def env_changes(payload: dict, args: Args) -> list[str]:
    """The env settings (`--env.*`) in which this run differs from a checkpoint's, e.g.
    'start_speed_max: 3.5 -> 0.0'. A resume takes the command line's, so a setting not passed
    again falls back to its default."""
    def leaves(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    saved = leaves(json.loads(payload["args"])["env"])
    now = leaves(json.loads(json.dumps(dataclasses.asdict(args)))["env"])
    return [f"{k}: {saved.get(k)} -> {v}" for k, v in now.items() if saved.get(k) != v]


def restore_train_state(payload: dict, envstate_path: Path, init_ts: TrainState,
                        env_params) -> tuple[TrainState, bool]:
    """The TrainState of a checkpoint payload, each leaf placed as in init_ts. The robots go on
    with their episodes when envstate_path holds them for this iteration and robot count (True),
    else they start init_ts's fresh episodes (False)."""
    ts = init_ts.replace(
        params=serialization.from_state_dict(init_ts.params, payload["params"]),
        opt_state=serialization.from_state_dict(init_ts.opt_state, payload["opt_state"]),
        normalizer=serialization.from_state_dict(init_ts.normalizer, payload["normalizer"]),
        lr=np.float32(payload["lr"]), command_range=np.asarray(payload["command_range"], np.float32),
        key=np.asarray(payload["key"], init_ts.key.dtype), iteration=np.int32(payload["iteration"]))
    exact = False
    if envstate_path.is_file():
        blob = read_blob(envstate_path)
        if (blob.get("iteration") == payload["iteration"]
                and blob["state"]["obs"].shape[0] == init_ts.env_state.obs.shape[0]):
            ts = ts.replace(env_state=go1_env.expand_state(env_params, blob["state"]))
            exact = True
    # the same placement as init's outputs, so that the compiled iteration accepts them
    return jax.tree.map(lambda x, ref: jax.device_put(jnp.asarray(x, ref.dtype), ref.sharding),
                        ts, init_ts), exact


# ----------------------------------------------------------------------------------------------
# Training: one jitted PPO iteration
# ----------------------------------------------------------------------------------------------

def make_mesh() -> Mesh:
    """Every local device on one axis; robots (the env batch) are split along it."""
    return Mesh(np.array(jax.devices()), ("envs",))


def make_train(args: Args, env: go1_env.Go1Env, mesh: Mesh):
    """Returns init(key, env_params) -> TrainState and
    train_step(ts, env_params) -> (ts, metrics, finite), one PPO iteration; both jitted."""
    actor, critic = make_networks(args.actor_hidden, args.critic_hidden)
    optimizer = optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.scale_by_adam())
    env_sharding = NamedSharding(mesh, P("envs"))
    reset = jax.vmap(env.reset, (None, 0))
    step = jax.vmap(env.step, (None, 0, 0))

    def shard_envs(tree):
        return jax.lax.with_sharding_constraint(tree, env_sharding)

    def init(key, env_params) -> TrainState:
        key, k_actor, k_critic, k_env = jax.random.split(key, 4)
        dummy = jnp.zeros((1, OBS_SIZE))
        params = {
            "actor": actor.init(k_actor, dummy)["params"],
            "critic": critic.init(k_critic, dummy)["params"],
            "log_std": jnp.full(NUM_ACTIONS, np.log(args.init_noise_std), jnp.float32),
        }
        env_state = shard_envs(reset(env_params, jax.random.split(k_env, args.num_envs)))
        return TrainState(params=params, opt_state=optimizer.init(params),
                          normalizer=normalizer_init(),
                          lr=jnp.asarray(args.learning_rate, jnp.float32),
                          command_range=env_params.command_range, env_state=env_state, key=key,
                          iteration=jnp.zeros((), jnp.int32))

    def act(params, norm, obs, key):
        obs_n = normalize(norm, obs)
        mean = actor.apply({"params": params["actor"]}, obs_n)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
        value = critic.apply({"params": params["critic"]}, obs_n)[..., 0]
        return action, mean, gaussian_logp(mean, params["log_std"], action), value

    def rollout(ts: TrainState, env_params):
        def body(env_state, key):
            obs = env_state.obs
            action, mean, logp, value = act(ts.params, ts.normalizer, obs, key)
            env_state = shard_envs(step(env_params, env_state, action))
            # truncation (time limit, leaving the map) bootstraps from the value of the last
            # observation before the reset; a fall (terminated) does not
            final_value = critic.apply({"params": ts.params["critic"]},
                                       normalize(ts.normalizer, env_state.final_obs))[..., 0]
            reward = env_state.reward + args.gamma * final_value * env_state.truncated
            done = env_state.terminated | env_state.truncated
            tr = Transition(obs=obs, action=action, logp=logp, mean=mean, value=value,
                            reward=reward, done=done)
            return env_state, (tr, env_state.metrics)

        key, k_roll = jax.random.split(ts.key)
        env_state, (traj, metrics) = jax.lax.scan(body, ts.env_state,
                                                  jax.random.split(k_roll, args.num_steps))
        return ts.replace(env_state=env_state, key=key), traj, metrics

    def loss_fn(params, norm, mb):
        obs_n = normalize(norm, mb["obs"])
        mean = actor.apply({"params": params["actor"]}, obs_n)
        value = critic.apply({"params": params["critic"]}, obs_n)[..., 0]
        logp = gaussian_logp(mean, params["log_std"], mb["action"])
        pg = policy_loss_fn(logp, mb["logp"], mb["adv"], args.clip_coef)
        vl = value_loss_fn(value, mb["value"], mb["returns"], args.clip_coef, args.clip_value_loss)
        entropy = jnp.sum(params["log_std"] + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        loss = pg + args.vf_coef * vl - args.ent_coef * entropy
        kl = jnp.mean(gaussian_kl(mb["mean"], mb["log_std"], mean, params["log_std"]))
        clipfrac = jnp.mean(jnp.abs(jnp.exp(logp - mb["logp"]) - 1.0) > args.clip_coef)
        return loss, {"losses/policy_loss": pg, "losses/value_loss": vl, "losses/entropy": entropy,
                      "losses/approx_kl": kl, "losses/clipfrac": clipfrac}

    def update(ts: TrainState, traj: Transition):
        last_value = critic.apply({"params": ts.params["critic"]},
                                  normalize(ts.normalizer, ts.env_state.obs))[..., 0]
        adv, returns = compute_gae(traj.reward, traj.value, traj.done, last_value, args.gamma,
                                   args.gae_lambda)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)  # per-batch normalisation (rsl_rl)
        samples = {"obs": traj.obs, "action": traj.action, "logp": traj.logp, "mean": traj.mean,
                   "value": traj.value, "returns": returns, "adv": adv}
        # [T, N, ...] -> [T * N, ...]
        samples = jax.tree.map(lambda x: x.reshape((args.batch_size,) + x.shape[2:]), samples)
        log_std_old = ts.params["log_std"]

        def epoch(carry, key):
            perm = jax.random.permutation(key, args.batch_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((args.num_minibatches, -1) + x.shape[1:]),
                               samples)

            def minibatch(carry, mb):
                params, opt_state, lr = carry
                mb = dict(mb, log_std=log_std_old)
                grads, info = jax.grad(loss_fn, has_aux=True)(params, ts.normalizer, mb)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
                if args.adaptive_lr:
                    lr = adapt_lr(lr, info["losses/approx_kl"], args.desired_kl)
                return (params, opt_state, lr), info

            return jax.lax.scan(minibatch, carry, mbs)

        key, k_epochs = jax.random.split(ts.key)
        (params, opt_state, lr), info = jax.lax.scan(
            epoch, (ts.params, ts.opt_state, ts.lr), jax.random.split(k_epochs, args.update_epochs))
        info = jax.tree.map(jnp.mean, info)  # epoch and minibatch means, not the last minibatch
        # the normaliser takes this rollout into account from the next iteration on, so that the
        # rollout and its update see the same input statistics
        norm = normalizer_update(ts.normalizer, traj.obs)
        return ts.replace(params=params, opt_state=opt_state, lr=lr, normalizer=norm, key=key), info

    tier_hi = env.cfg.commands[1]
    curriculum_period = max(1, math.ceil(env.cfg.max_steps / args.num_steps))
    track_weight = env.reward_weights["tracking_lin_vel"]

    def iteration(ts: TrainState, env_params):
        ts, traj, env_metrics = rollout(ts, env_params.replace(command_range=ts.command_range))
        ts, info = update(ts, traj)
        if env.cfg.command_curriculum:
            # judged once per episode length, as legged_gym does, so that the robots have met
            # the commands of the last widening before the next one
            tracking = curriculum_tracking(env_metrics["reward/tracking_lin_vel"],
                                           env_metrics["episode/edges"], track_weight)
            widened = command_curriculum(ts.command_range, tracking, tier_hi)
            due = (ts.iteration + 1) % curriculum_period == 0
            ts = ts.replace(command_range=jnp.where(due, widened, ts.command_range))
        done = env_metrics["episode/done"]
        n_done = jnp.maximum(done.sum(), 1)
        info.update({k: v.mean() for k, v in env_metrics.items() if k.startswith("reward/")})
        info.update({
            "charts/episodic_return": (env_metrics["episode/return"] * done).sum() / n_done,
            "charts/episodes": done.sum(),
            "charts/mean_reward": traj.reward.mean(),
            "charts/learning_rate": ts.lr,
            "charts/action_std": jnp.exp(ts.params["log_std"]).mean(),
            "episode/fall_rate": (env_metrics["episode/fell"] * done).sum() / n_done,
            "episode/length": (env_metrics["episode/length"] * done).sum() / n_done,
            "curriculum/level": env_metrics["episode/level"].mean(),
            "curriculum/command_max": ts.command_range[1],
            "speed/forward": env_metrics["speed/forward"].mean(),
            "speed/command": env_metrics["speed/command"].mean(),
            "speed/abs_error": jnp.abs(env_metrics["speed/forward"]
                                       - env_metrics["speed/command"]).mean(),
        })
        return ts.replace(iteration=ts.iteration + 1), info

    # Not donated: the last completed state stays valid while the next iteration runs, so that a
    # stop in the middle of one can still checkpoint it.
    @jax.jit
    def train_step(ts: TrainState, env_params):
        ts, info = iteration(ts, env_params)
        finite = jnp.all(jnp.array([jnp.isfinite(x).all() for x in jax.tree.leaves(ts.params)]))
        return ts, info, finite

    return jax.jit(init), train_step


# ----------------------------------------------------------------------------------------------
# Host helpers: command lines, provenance, logs, curves, signals
# ----------------------------------------------------------------------------------------------

def command_line(args: Args) -> str:
    """The command that makes `args`: --speed and every flag that differs from its default, in
    tyro's spelling (round-trips through parse_args)."""
    flags = ["--speed", str(args.speed)]

    def walk(obj, ref, prefix):
        for f in dataclasses.fields(obj):
            value, default = getattr(obj, f.name), getattr(ref, f.name)
            flag = prefix + f.name.replace("_", "-")
            if dataclasses.is_dataclass(value) and dataclasses.is_dataclass(default):
                walk(value, default, flag + ".")
            elif value != default and isinstance(value, bool):
                head, _, name = flag.rpartition(".")
                flags.append(flag if value else f"{head}.no-{name}" if head else f"--no-{name[2:]}")
            elif value != default and isinstance(value, tuple):
                flags.extend([flag, *map(str, value)])
            elif value != default and not dataclasses.is_dataclass(value):  # reward scales are code
                flags.extend([flag, str(value)])

    walk(args, Args(speed=args.speed), "--")
    return shlex.join(["python", "ppo_expert.py", *flags])


def git_commit() -> str:
    """The commit of this file's repository, '-dirty' when it has uncommitted changes."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"],
                             cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def run_record(command: str, device: str, started: str) -> dict:
    """A run's entry in its files' meta["runs"] (its wall_time_s is added at each checkpoint):
    the command line, the commit and card it ran on, and when it started. A resume appends one."""
    return {"command": command, "commit": git_commit(), "device": device, "date": started}


def device_name() -> str:
    devices = jax.devices()
    kind = devices[0].device_kind
    return kind if len(devices) == 1 else f"{len(devices)} x {kind}"


def write_csv(path: Path, rows: list[dict]) -> None:
    """All rows so far, written to a temp file and renamed (a crash never leaves half a log)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[-1].keys()))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def plot_curve(csv_path: Path, png_path: Path, title: str, column: str = "charts/episodic_return",
               window: int = 50) -> None:
    """The paper's Figure 4 style: the per-iteration value (light) and its moving average (dark)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["iteration"]) for r in rows])
    y = np.array([float(r[column]) if r[column] not in ("", "nan") else np.nan for r in rows])
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(x, y, color="tab:blue", alpha=0.3, lw=1, label="per iteration")
    if len(y) >= 2:
        w = min(window, len(y))
        ax.plot(x[w - 1:], np.convolve(y, np.ones(w) / w, mode="valid"), color="tab:blue", lw=2,
                label=f"{w}-iteration moving average")
    ax.grid(alpha=0.3)
    ax.set(xlabel="iteration", ylabel=column.split("/")[-1].replace("_", " "), title=title)
    ax.legend()
    fig.tight_layout()
    tmp = png_path.with_name(png_path.name + ".tmp")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, png_path)


def fmt_duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


STOP_GRACE_S = 3.0
"""After a first signal, how long (s) the run waits for the running iteration before it writes
the last completed one instead."""


class StopSignals:
    """SIGINT / SIGTERM handling of a run: the first signal asks it to stop (it checkpoints and
    exits), a second exits at once, leaving only complete files (checkpoints are renamed into
    place) and no temp file or empty folder of this run."""

    def __init__(self, out: Path):
        self.out = out
        self.out_existed = out.exists()
        self.signum: Optional[int] = None
        self.at = 0.0  # time.monotonic() of the first signal
        self.previous = {}

    def __enter__(self) -> "StopSignals":
        for s in (signal.SIGINT, signal.SIGTERM):
            self.previous[s] = signal.signal(s, self.handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)

    def handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum, self.at = signum, time.monotonic()
            # os.write, not print: the handler may run inside a print of the main thread
            os.write(1, f"signal {signum}: checkpointing and stopping (a second signal exits at "
                        "once)\n".encode())
            return
        if self.out.is_dir():
            for tmp in self.out.glob("*.tmp"):
                tmp.unlink(missing_ok=True)
            if not self.out_existed and not any(self.out.iterdir()):
                self.out.rmdir()
        os.write(1, f"signal {signum} again: exiting now; the last complete checkpoint "
                    "stays\n".encode())
        os._exit(128 + signum)


def run_in_worker(fn: Callable, stop: StopSignals):
    """fn() to completion (block_until_ready) in a worker thread, the main thread waiting in short
    slices so that signal handlers run meanwhile (a jitted call holds the main thread until it
    returns, possibly for minutes on a CPU). Returns (True, result), or (False, None) once a stop
    was asked and fn did not finish within STOP_GRACE_S of it; fn's exception is raised here."""
    box = {}

    def work():
        try:
            box["result"] = jax.block_until_ready(fn())
        except BaseException as e:  # noqa: BLE001 -- handed to the main thread
            box["error"] = e

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.05)
        if stop.signum is not None and time.monotonic() - stop.at > STOP_GRACE_S:
            return False, None
    if "error" in box:
        raise box["error"]
    return True, box["result"]


# ----------------------------------------------------------------------------------------------
# Host loop
# ----------------------------------------------------------------------------------------------

def train(args: Args) -> Path:
    """Train (or resume) into args.run_dir; returns the checkpoint's path. On a stop signal it
    checkpoints the last completed iteration and returns early."""
    out = args.run_dir
    ckpt_path = out / "checkpoint.msgpack"
    if args.overwrite:
        for name in RUN_FILES:
            (out / name).unlink(missing_ok=True)
    mesh = make_mesh()
    if args.num_envs % mesh.devices.size:
        raise EnvError(f"--num-envs {args.num_envs} must divide by the {mesh.devices.size} devices")
    env, env_params = go1_env.make_env(args.env)
    init, train_step = make_train(args, env, mesh)
    env_params = jax.device_put(env_params, NamedSharding(mesh, P()))
    n_iters = args.num_iterations
    print(f"PPO expert {args.speed} m/s: {args.num_envs} robots x {args.num_steps} steps = "
          f"{args.batch_size:,} steps/iteration, {n_iters} iterations "
          f"({n_iters * args.batch_size:,} steps), {mesh.devices.size} device(s) ({device_name()})",
          flush=True)

    t0, started = time.monotonic(), utc_now()
    with StopSignals(out) as stop:
        finished, ts = run_in_worker(lambda: init(jax.random.PRNGKey(args.seed), env_params), stop)
        if not finished:
            print("stopped before the initial state existed: nothing written", flush=True)
            os._exit(0)  # the worker is still inside XLA; no checkpoint is due
        history = {"runs": [], "wall_time_s": 0.0, "env_steps": 0}
        rows, saved = [], None  # saved: the iteration whose checkpoint is in `out`
        if args.resume:
            payload = read_checkpoint(args.resume, args)
            for line in env_changes(payload, args):
                print(f"note: env setting differs from {args.resume} (this run's is used): {line}")
            ts, exact = restore_train_state(payload, Path(args.resume).with_name("envstate.msgpack"),
                                            ts, env_params)
            if not exact:
                print(f"note: no envstate.msgpack for this iteration and robot count beside "
                      f"{args.resume}; the robots start fresh episodes")
            history = json.loads(payload["meta"])
            start_log = Path(args.resume).with_name("log.csv")
            if start_log.is_file():
                with open(start_log) as f:
                    rows = [r for r in csv.DictReader(f) if int(r["iteration"]) < int(ts.iteration)]
            if Path(args.resume).resolve() == ckpt_path.resolve():
                saved = int(ts.iteration)
        start_iter = it = int(ts.iteration)
        env_steps = history["env_steps"]
        if it >= n_iters:
            print(f"nothing to do: {args.resume} is at iteration {it} of {n_iters}")
            return ckpt_path
        print(f"initial state ready: iteration {it}, {env_steps:,} env steps "
              f"({time.monotonic() - t0:.1f} s)", flush=True)
        this_run = run_record(command_line(args), device_name(), started)

        def checkpoint():
            nonlocal saved
            wall = time.monotonic() - t0
            save_checkpoint(ckpt_path, args, ts, {
                "runs": history["runs"] + [{**this_run, "wall_time_s": round(wall, 1)}],
                "wall_time_s": round(history["wall_time_s"] + wall, 1),
                "env_steps": env_steps, "iteration": it, "date": utc_now()})
            if rows:
                write_csv(out / "log.csv", rows)
                plot_curve(out / "log.csv", out / "curve.png",
                           f"PPO expert {args.speed} m/s: mean episodic return")
            saved = it

        t = time.monotonic()
        finished, compiled = run_in_worker(lambda: train_step.lower(ts, env_params).compile(), stop)
        if finished:
            print(f"compiled one iteration in {time.monotonic() - t:.1f} s", flush=True)
        last_ckpt = last_log = time.monotonic()
        while finished and it < n_iters and stop.signum is None:
            t = time.monotonic()
            finished, result = run_in_worker(lambda state=ts: compiled(state, env_params), stop)
            if not finished:
                break
            metrics, ok = jax.device_get(result[1:])
            step_s = time.monotonic() - t
            bad = [k for k, v in metrics.items() if k.startswith("losses/") and not np.isfinite(v)]
            if bad or not ok:
                last = f"{ckpt_path} (iteration {saved})" if saved is not None else "none written yet"
                sys.exit(f"error: NaN in {', '.join(bad) or 'parameters'} during iteration {it}; "
                         f"training stopped, last good checkpoint: {last}")
            ts = result[0]
            env_steps += args.batch_size
            rows.append({"iteration": it, "env_steps": env_steps,
                         "charts/SPS": args.batch_size / step_s,
                         **{k: float(v) for k, v in metrics.items()}})
            it += 1
            now = time.monotonic()
            if now - last_log >= args.log_every_s or it == n_iters or it == start_iter + 1:
                r = rows[-1]
                print(f"it {it:5d}/{n_iters} | steps {env_steps:>12,} | "
                      f"return {r['charts/episodic_return']:7.3f} | "
                      f"vx {r['speed/forward']:5.2f}/{r['speed/command']:5.2f} | "
                      f"falls {r['episode/fall_rate']:.3f} | level {r['curriculum/level']:.2f} | "
                      f"cmd<={r['curriculum/command_max']:.1f} | kl {r['losses/approx_kl']:.4f} | "
                      f"lr {r['charts/learning_rate']:.1e} | SPS {r['charts/SPS']:>9,.0f} | "
                      f"ETA {fmt_duration((n_iters - it) * step_s)}", flush=True)
                last_log = now
            if now - last_ckpt >= args.checkpoint_every_s and it < n_iters:
                checkpoint()
                last_ckpt = time.monotonic()
        wrote = saved != it
        if wrote:
            checkpoint()
        wall = time.monotonic() - t0
        how = f"stopped by signal {stop.signum}" if stop.signum is not None else "done"
        files = ", ".join(RUN_FILES if rows else RUN_FILES[:3])
        print(f"{how} at iteration {it}/{n_iters}: {env_steps:,} env steps, "
              f"{history['wall_time_s'] + wall:.0f} s of wall clock over all its runs "
              f"(this one: {wall:.0f} s); "
              + (f"wrote {files} in {out}" if wrote else f"the checkpoint in {out} is current"))
        further = "" if it < n_iters else " (with a larger --total-timesteps)"
        print(f"resume{further}: " + command_line(
            dataclasses.replace(args, resume=str(ckpt_path), out_dir=None, overwrite=False)))
        print(f"evaluate: python evaluate.py --expert {out / 'policy.msgpack'}", flush=True)
        if not finished:
            os._exit(0)  # the abandoned iteration is still running in its worker thread
    return ckpt_path


def check_run_folder(args: Args) -> None:
    """Refuse a run that would write over another: a fresh run into a folder that holds one, or
    --overwrite of the folder whose checkpoint --resume continues."""
    out = args.run_dir
    held = [n for n in ("checkpoint.msgpack", "policy.msgpack", "log.csv") if (out / n).exists()]
    resumes_here = args.resume is not None and Path(args.resume).resolve().parent == out.resolve()
    if args.overwrite and resumes_here:
        raise CheckpointError(f"--overwrite would delete {args.resume}, which --resume continues; "
                              "pass one of them")
    if held and not args.overwrite and not resumes_here:
        ckpt = out / "checkpoint.msgpack"
        how = (f"continue it with --resume {ckpt}" if ckpt.exists() else
               "it has no checkpoint.msgpack to resume, so choose another --out-dir")
        raise CheckpointError(f"{out} already holds a run ({', '.join(held)}): {how}, or replace "
                              "it with --overwrite")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    try:
        args = terrain_lib.parse_cli(Args, argv)
        go1_env.check_ranges(args)
        terrain_lib.tier_row(args.speed)
        if args.num_envs % args.num_minibatches:
            raise EnvError(f"--num-envs {args.num_envs} must divide by --num-minibatches "
                           f"{args.num_minibatches}")
        if args.num_envs % jax.device_count():
            raise EnvError(f"--num-envs {args.num_envs} must divide by the {jax.device_count()} devices")
        for path in args.export:
            load_policy(path)  # refused here, in one line
        if not args.export:
            check_run_folder(args)
        if args.resume:
            read_checkpoint(args.resume, args)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def export_onnx(policy_path, export_dir) -> Path:
    """--export: the expert of a policy.msgpack as expert_<speed>.onnx (obs [n, 235] -> action
    [n, 12], its observation normaliser inside the graph) and expert_<speed>.json with all that a
    runner needs around it (deploy/run_onnx.py): the observation layout and scales, the height
    scan's points, the joint order and default pose, the action scale and clip, the PD gains,
    the torque limits and the motors' torque-speed curve, the joints' friction loss and armature
    (which MuJoCo applies from assets/go1.xml, so a runner's model must carry them) and the
    rates."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    policy = load_policy(policy_path)
    const = lambda name, x: numpy_helper.from_array(np.asarray(x, np.float32), name)  # noqa: E731
    norm = jax.tree.map(np.asarray, policy.normalizer)
    inits = [const("mean", norm.mean), const("std", np.sqrt(norm.var + 1e-8)),
             const("lo", -10.0), const("hi", 10.0)]  # normalize's clip
    nodes = [helper.make_node("Sub", ["obs", "mean"], ["centred"]),
             helper.make_node("Div", ["centred", "std"], ["scaled"]),
             helper.make_node("Clip", ["scaled", "lo", "hi"], ["x0"])]
    n = len(policy.actor_hidden)
    for k in range(n + 1):  # flax's Dense_k (x @ kernel + bias), ELU between them
        layer = policy.params[f"Dense_{k}"]
        inits += [const(f"w{k}", layer["kernel"]), const(f"b{k}", layer["bias"])]
        out = "action" if k == n else f"z{k}"
        nodes.append(helper.make_node("Gemm", [f"x{k}", f"w{k}", f"b{k}"], [out]))
        if k < n:
            nodes.append(helper.make_node("Elu", [out], [f"x{k + 1}"]))
    io = lambda name, size: helper.make_tensor_value_info(  # noqa: E731
        name, TensorProto.FLOAT, ["batch", size])
    name = f"expert_{policy.tier}"
    graph = helper.make_graph(nodes, name, [io("obs", OBS_SIZE)], [io("action", NUM_ACTIONS)],
                              inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)

    cfg = policy.env_config  # the control settings it trained with; the robot's from its Go1Env
    flat = terrain_lib.TerrainConfig(layout="flat")
    env = go1_env.Go1Env(EnvConfig(tier=policy.tier, terrain=flat, contacts=cfg["contacts"],
                                   motor_speed_limits=tuple(cfg["motor_speed_limits"]),
                                   full_torque_speed=cfg["full_torque_speed"]),
                         terrain_lib.make_terrain(flat))  # the motor model it trained with
    m, sc = env.mj_model, env.obs_scales
    parts = (  # go1_env.Go1Env.observe's blocks: name, size, scale, what
        ("base_lin_vel", 3, sc["lin_vel"], "trunk linear velocity, trunk frame (m/s)"),
        ("base_ang_vel", 3, sc["ang_vel"], "trunk angular velocity, trunk frame (rad/s)"),
        ("projected_gravity", 3, 1.0, "unit gravity vector in the trunk frame"),
        ("command", 3, env.command_scale.tolist(), "vx (m/s), vy (m/s), yaw rate (rad/s)"),
        ("dof_pos", NUM_ACTIONS, 1.0, "joint angles minus default_joint_pos (rad)"),
        ("dof_vel", NUM_ACTIONS, sc["dof_vel"], "joint velocities (rad/s)"),
        ("last_action", NUM_ACTIONS, 1.0, "the previous action, clipped to clip_actions"),
        ("height_scan", len(go1_env.SCAN_POINTS), sc["height"],
         "clip(trunk z - offset - ground height, +-clip) at height_scan's points (m)"))
    starts = np.cumsum([0] + [p[1] for p in parts])
    layout = [{"name": part, "start": int(start), "size": size, "scale": scale, "what": what}
              for (part, size, scale, what), start in zip(parts, starts)]
    sidecar = {
        "format": "dual-layer-go1/onnx-expert/1", "onnx": f"{name}.onnx", "input": "obs",
        "output": "action", "tier": policy.tier,
        "source": {"file": str(policy_path),
                   "sha256": hashlib.sha256(Path(policy_path).read_bytes()).hexdigest()},
        "meta": policy.meta,
        "observation": {"size": OBS_SIZE, "clip": 100.0, "noise": "none", "layout": layout},
        "height_scan": {"points": go1_env.SCAN_POINTS.tolist(), "offset": 0.5, "clip": 1.0,
                        "frame": "x forward, y left (m) from the trunk, turned by its yaw only"},
        "joints": [m.joint(j).name for j in range(1, m.njnt)],
        "default_joint_pos": env.default_pose.tolist(),
        "action_scale": cfg["action_scale"], "clip_actions": cfg["clip_actions"],
        "kp": cfg["kp"], "kd": cfg["kd"], "torque_limits": env.torque_limit.tolist(),
        "motor_speed_limits": env.speed_limit.tolist(),
        "full_torque_speed": env.cfg.full_torque_speed,
        "joint_model": {
            "frictionloss": m.dof_frictionloss[6:].tolist(), "armature": m.dof_armature[6:].tolist(),
            "where": "assets/go1.xml (N m and kg m^2 per joint): MuJoCo applies them, they are "
                     "not part of the PD law; a simulator's model must carry them"},
        "policy_dt": cfg["ctrl_dt"], "sim_dt": cfg["sim_dt"],
        "heading": {"gain": cfg["heading_gain"], "max_yaw_rate": cfg["max_yaw_rate"]},
        "spawn_height": cfg["spawn_height"],
        "contact_geoms": [m.geom(g).name for g in range(m.ngeom)
                          if m.geom_conaffinity[g] and m.geom_bodyid[g]],
    }
    folder = Path(export_dir)
    folder.mkdir(parents=True, exist_ok=True)
    onnx.save(model, folder / f"{name}.onnx")
    (folder / f"{name}.json").write_text(json.dumps(sidecar, indent=1) + "\n")
    print(f"wrote {folder / name}.onnx ({(folder / f'{name}.onnx').stat().st_size / 1e6:.1f} MB) "
          f"and {name}.json")
    return folder / f"{name}.onnx"


def main(args: Args) -> None:
    if args.export:
        for path in args.export:
            export_onnx(path, args.export_dir)
        return
    if jax.default_backend() == "cpu" and not args.allow_cpu:
        print("error: JAX found no accelerator, and the default run takes days on a CPU; for a "
              "CPU run pass --allow-cpu with a small --num-envs (e.g. 64) and --total-timesteps",
              file=sys.stderr)
        raise SystemExit(2)
    train(args)


if __name__ == "__main__":
    main(parse_args())
