"""PPO speed expert: trains the Go1 to track forward-speed commands on one tier's terrain.

    python ppo_expert.py --speed 3.5                      # train the 3.5 m/s expert
    python ppo_expert.py --eval assets/experts/3.5/checkpoint.msgpack   # speed/fall report

The lower layer of the paper (Zhang et al. 2024, §2.7, Tables 1-2): one expert per speed tier
(0.5 / 1.5 / 2.5 / 3.5 m/s), each trained on its own row of Table 2 (command range, terrain) with
the Table 1 rewards. PPO as in rsl_rl v1.0.2 / legged_gym (clipped surrogate, clipped value loss,
entropy bonus, GAE, adaptive-KL learning rate, gradient clipping) in pure JAX, plus a running
observation normaliser saved with the policy. How it differs from the paper: README, "ppo_expert.py".

Layout: Args -> containers -> networks -> PPO maths (normaliser, GAE, losses, KL rule) ->
checkpoints -> make_train (one jitted chunk of iterations) -> evaluation -> main (host loop).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import go1_env
import terrain as terrain_lib
from go1_env import EnvConfig, EnvError, NUM_ACTIONS, OBS_SIZE
from terrain import TerrainConfig, TerrainError


@dataclass(frozen=True)
class Args:
    """Train one speed expert with PPO (defaults: rsl_rl / legged_gym's PPO config)."""

    speed: float = 2.5
    """Speed tier to train (m/s): one of 0.5, 1.5, 2.5, 3.5."""
    total_timesteps: int = 150_000_000
    """Environment steps to train for (all robots together); rounded up to whole chunks."""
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
    """rsl_rl's rule after every minibatch: lr /= 1.5 if KL > 2 desired_kl, lr *= 1.5 if KL < desired_kl / 2."""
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
    """Where checkpoint.msgpack, envstate.msgpack, log.csv and curve.png go; default runs/ppo_<speed>."""
    resume: Optional[str] = None
    """Checkpoint to continue from (same tier and network); the run goes on to total_timesteps."""
    iterations_per_chunk: int = 10
    """Iterations per jitted call; logging and checkpoints happen between calls."""
    checkpoint_every_s: float = 180.0
    """Wall-clock seconds between checkpoints (one is also written at the end)."""
    eval: Optional[str] = None
    """Evaluate this checkpoint instead of training: speed tracking on flat ground and the fall rate
    on the tier's training terrain, from rest and after a handover (the trunk starting at 3.5 m/s)
    (eval_episodes episodes each, deterministic policy)."""
    eval_episodes: int = 256
    """Episodes per evaluation."""
    coordinator_address: Optional[str] = None
    """host:port of process 0, for one run over several processes or hosts (jax.distributed.initialize);
    None = a single process (which still uses every local device)."""
    num_processes: int = 1
    """Processes in the run, with --coordinator-address."""
    process_id: int = 0
    """This process's index in 0..num_processes-1, with --coordinator-address."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The environment (its tier comes from --speed)."""

    def __post_init__(self):
        terrain_lib.tier_row(self.speed)
        object.__setattr__(self, "env", dataclasses.replace(self.env, tier=terrain_lib.tier_row(self.speed).speed))
        for name in ("num_envs", "num_steps", "update_epochs", "num_minibatches", "iterations_per_chunk"):
            if getattr(self, name) < 1:
                raise EnvError(f"--{name.replace('_', '-')} must be at least 1")
        if not 0 <= self.process_id < self.num_processes:
            raise EnvError(f"--process-id {self.process_id} must lie in 0..{self.num_processes - 1}")
        if self.num_envs % self.num_minibatches:
            raise EnvError(f"--num-envs {self.num_envs} must divide by --num-minibatches {self.num_minibatches}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def num_iterations(self) -> int:
        chunks = math.ceil(self.total_timesteps / (self.batch_size * self.iterations_per_chunk))
        return max(1, chunks) * self.iterations_per_chunk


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
    """The Gaussian policy's mean network (small last layer: start near the default pose) and the value network."""
    return MLP(tuple(actor_hidden), NUM_ACTIONS, out_scale=0.01), MLP(tuple(critic_hidden), 1)


# ----------------------------------------------------------------------------------------------
# PPO maths: small named functions, each unit-tested
# ----------------------------------------------------------------------------------------------

def normalizer_init(size: int = OBS_SIZE) -> Normalizer:
    return Normalizer(mean=jnp.zeros(size), var=jnp.ones(size), count=jnp.asarray(1e-4))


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
    """KL(old || new) of diagonal Gaussians, summed over the action dimensions (rsl_rl's formula)."""
    return jnp.sum(log_std_new - log_std_old
                   + (jnp.exp(2 * log_std_old) + jnp.square(mean_old - mean_new)) / (2 * jnp.exp(2 * log_std_new))
                   - 0.5, axis=-1)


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


def command_curriculum(command_range, tracking, top, threshold=0.8, step=0.5):
    """legged_gym's command curriculum: widen the top of the range by `step` (up to `top`) when the
    mean unscaled tracking_lin_vel reward exceeds `threshold`."""
    hi = jnp.where(tracking > threshold, jnp.minimum(command_range[1] + step, top), command_range[1])
    return command_range.at[1].set(hi)


def adapt_lr(lr, kl, desired_kl):
    """rsl_rl's adaptive schedule: shrink when the update moved too far, grow when too little."""
    lr = jnp.where(kl > 2.0 * desired_kl, jnp.maximum(1e-5, lr / 1.5), lr)
    return jnp.where((kl < desired_kl / 2.0) & (kl > 0.0), jnp.minimum(1e-2, lr * 1.5), lr)


# ----------------------------------------------------------------------------------------------
# Checkpoints: self-describing, atomic, checksummed
# ----------------------------------------------------------------------------------------------

MAGIC = b"GO1CKPT1"
FORMAT = "dual-layer-go1/ppo-expert/1"


class CheckpointError(Exception):
    """A checkpoint that cannot be used; the message is one line."""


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
        raise CheckpointError(f"no checkpoint at {path}")
    raw = path.read_bytes()
    if raw[:len(MAGIC)] != MAGIC:
        raise CheckpointError(f"{path} is not a checkpoint of this project (bad header)")
    digest, body = raw[len(MAGIC):len(MAGIC) + 32], raw[len(MAGIC) + 32:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is truncated or corrupt (checksum mismatch, {len(raw)} bytes)")
    return serialization.msgpack_restore(body)


def to_numpy(tree):
    return jax.tree.map(lambda x: np.asarray(x), tree)


def net_description(args: Args) -> dict:
    return {"obs_size": OBS_SIZE, "action_size": NUM_ACTIONS, "activation": "elu",
            "actor_hidden": list(args.actor_hidden), "critic_hidden": list(args.critic_hidden)}


def save_checkpoint(path, args: Args, ts: TrainState, env_steps: int, wall_time: float) -> None:
    """Every process calls it (the robots' states are gathered from all of them); process 0 writes."""
    env_state = gather_to_host(go1_env.compact_state(ts.env_state))
    if jax.process_index() != 0:
        return
    payload = {
        "format": FORMAT,
        "tier": float(args.speed),
        "net": json.dumps(net_description(args)),
        "args": json.dumps(dataclasses.asdict(args)),
        "iteration": int(ts.iteration),
        "env_steps": int(env_steps),
        "wall_time": float(wall_time),
        "params": serialization.to_state_dict(to_numpy(ts.params)),
        "opt_state": serialization.to_state_dict(to_numpy(ts.opt_state)),
        "normalizer": serialization.to_state_dict(to_numpy(ts.normalizer)),
        "lr": float(ts.lr),
        "command_range": np.asarray(ts.command_range),
        "key": np.asarray(ts.key),  # a raw uint32 PRNGKey
        # each robot's terrain level (4 KiB): a resume without envstate.msgpack keeps the curriculum
        "terrain_levels": np.asarray(env_state["tile"][:, 0], np.int8),
    }
    write_blob(path, payload)
    write_blob(Path(path).with_name("envstate.msgpack"), {
        "format": FORMAT + "/envstate", "iteration": int(ts.iteration),
        "state": env_state,
    })


@dataclass(frozen=True)
class Policy:
    """A frozen expert, rebuilt from its checkpoint alone."""

    tier: float
    params: dict  # actor params
    normalizer: Normalizer
    actor_hidden: tuple[int, ...]
    env_config: dict  # the EnvConfig it was trained with, as saved


def check_payload(payload: dict, path) -> None:
    if payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {payload.get('format')!r}, expected {FORMAT!r}")
    net = json.loads(payload["net"])
    if net["obs_size"] != OBS_SIZE or net["action_size"] != NUM_ACTIONS:
        raise CheckpointError(f"{path} maps {net['obs_size']} observations to {net['action_size']} actions; "
                              f"this code uses {OBS_SIZE} -> {NUM_ACTIONS}")


def load_policy(path, expect_tier: Optional[float] = None) -> Policy:
    """The deterministic expert of a checkpoint; refuses a corrupt file or one of another tier."""
    payload = read_blob(path)
    check_payload(payload, path)
    tier = float(payload["tier"])
    if expect_tier is not None and abs(tier - expect_tier) > 1e-6:
        raise CheckpointError(f"{path} is the {tier} m/s expert, expected the {expect_tier} m/s one")
    net = json.loads(payload["net"])
    norm = payload["normalizer"]
    return Policy(
        tier=tier,
        params=jax.tree.map(jnp.asarray, payload["params"]["actor"]),
        normalizer=Normalizer(mean=jnp.asarray(norm["mean"]), var=jnp.asarray(norm["var"]),
                              count=jnp.asarray(norm["count"])),
        actor_hidden=tuple(net["actor_hidden"]),
        env_config=json.loads(payload["args"])["env"],
    )


def policy_action(actor_hidden, actor_params, normalizer: Normalizer, obs):
    """Deterministic action (the Gaussian's mean) of an expert, obs [..., 235] -> [..., 12]."""
    actor, _ = make_networks(actor_hidden, ())
    return actor.apply({"params": actor_params}, normalize(normalizer, obs))


# ----------------------------------------------------------------------------------------------
# Training: one jitted chunk of iterations
# ----------------------------------------------------------------------------------------------

def make_mesh() -> Mesh:
    """Every device of every process on one axis; robots (the env batch) are split along it."""
    return Mesh(np.array(jax.devices()), ("envs",))


def init_distributed(args: Args) -> None:
    """Join a multi-process run (several hosts, or several processes on one host)."""
    if args.coordinator_address is None:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU processes; GPUs use NCCL
    jax.distributed.initialize(args.coordinator_address, args.num_processes, args.process_id)


def put_global(tree, sharding):
    """Place host values (the same on every process) on a sharding that may span processes."""
    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
    return jax.tree.map(put, tree)


def gather_to_host(tree):
    """numpy copies of arrays that may be split over processes; a collective, every process calls it."""
    if jax.process_count() == 1:
        return to_numpy(tree)
    return multihost_utils.process_allgather(tree, tiled=True)  # global arrays come back whole


def agree(*flags: bool) -> list[bool]:
    """One decision for every process: a flag holds if it holds on any process."""
    f = np.asarray(flags, bool)
    if jax.process_count() > 1:
        f = np.asarray(multihost_utils.process_allgather(f)).reshape(-1, len(flags)).any(axis=0)
    return [bool(x) for x in f]


def barrier(name: str, timeout_s: int = 1800) -> None:
    """Wait until every process gets here (the coordination service's barrier, not a device
    collective: gloo gives up on a peer after 30 s, and processes compile at different speeds)."""
    if jax.process_count() > 1:
        from jax._src import distributed  # the public API has no barrier with a timeout

        distributed.global_state.client.wait_at_barrier(name, timeout_s * 1000)


@jax.jit
def all_finite(tree) -> jax.Array:
    return jnp.all(jnp.array([jnp.isfinite(x).all() for x in jax.tree.leaves(tree)]))


def make_train(args: Args, env: go1_env.Go1Env, mesh: Mesh):
    """Returns init(key, env_params) -> TrainState and train_chunk(ts, env_params) -> (ts, metrics)."""
    n_dev = mesh.devices.size
    if args.num_envs % n_dev:
        raise EnvError(f"--num-envs {args.num_envs} must divide by the {n_dev} devices")
    actor, critic = make_networks(args.actor_hidden, args.critic_hidden)
    optimizer = optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.scale_by_adam())
    env_sharding = NamedSharding(mesh, P("envs"))
    replicated = NamedSharding(mesh, P())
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
        return TrainState(params=params, opt_state=optimizer.init(params), normalizer=normalizer_init(),
                          lr=jnp.asarray(args.learning_rate, jnp.float32), command_range=env_params.command_range,
                          env_state=env_state, key=key, iteration=jnp.zeros((), jnp.int32))

    def act(params, norm, obs, key):
        obs_n = normalize(norm, obs)
        mean = actor.apply({"params": params["actor"]}, obs_n)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
        value = critic.apply({"params": params["critic"]}, obs_n)[..., 0]
        return action, mean, gaussian_logp(mean, params["log_std"], action), value

    def rollout(ts: TrainState, env_params):
        def body(carry, key):
            env_state = carry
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
        env_state, (traj, metrics) = jax.lax.scan(body, ts.env_state, jax.random.split(k_roll, args.num_steps))
        return ts.replace(env_state=env_state, key=key), traj, metrics

    def loss_fn(params, norm, mb):
        obs_n = normalize(norm, mb["obs"])
        mean = actor.apply({"params": params["actor"]}, obs_n)
        value = critic.apply({"params": params["critic"]}, obs_n)[..., 0]
        logp = gaussian_logp(mean, params["log_std"], mb["action"])
        adv = mb["adv"]
        pg = policy_loss_fn(logp, mb["logp"], adv, args.clip_coef)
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
        adv, returns = compute_gae(traj.reward, traj.value, traj.done, last_value, args.gamma, args.gae_lambda)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)  # per-batch normalisation (rsl_rl)
        flat = {
            "obs": traj.obs, "action": traj.action, "logp": traj.logp, "mean": traj.mean,
            "value": traj.value, "returns": returns, "adv": adv,
        }
        flat = jax.tree.map(lambda x: x.reshape((args.batch_size,) + x.shape[2:]), flat)
        log_std_old = ts.params["log_std"]

        def epoch(carry, key):
            params, opt_state, lr = carry
            perm = jax.random.permutation(key, args.batch_size)
            mbs = jax.tree.map(lambda x: x[perm].reshape((args.num_minibatches, -1) + x.shape[1:]), flat)

            def minibatch(carry, mb):
                params, opt_state, lr = carry
                mb = dict(mb, log_std=log_std_old)
                grads, info = jax.grad(loss_fn, has_aux=True)(params, ts.normalizer, mb)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
                if args.adaptive_lr:
                    lr = adapt_lr(lr, info["losses/approx_kl"], args.desired_kl)
                return (params, opt_state, lr), info

            return jax.lax.scan(minibatch, (params, opt_state, lr), mbs)

        key, k_epochs = jax.random.split(ts.key)
        (params, opt_state, lr), info = jax.lax.scan(
            epoch, (ts.params, ts.opt_state, ts.lr), jax.random.split(k_epochs, args.update_epochs))
        info = jax.tree.map(jnp.mean, info)  # epoch and minibatch means, not the last minibatch
        # the normaliser takes this rollout into account from the next iteration on, so that the
        # rollout and its update see the same input statistics
        norm = normalizer_update(ts.normalizer, traj.obs)
        ts = ts.replace(params=params, opt_state=opt_state, lr=lr, normalizer=norm, key=key)
        return ts, info

    tier_hi = env.cfg.commands[1]
    curriculum_period = max(1, math.ceil(env.cfg.max_steps / args.num_steps))
    track_weight = env.reward_weights["tracking_lin_vel"]

    def iteration(ts: TrainState, env_params):
        ts, traj, env_metrics = rollout(ts, env_params.replace(command_range=ts.command_range))
        ts, info = update(ts, traj)
        if env.cfg.command_curriculum:
            # judged once per episode length, as legged_gym does, so that the robots have met
            # the commands of the last widening before the next one
            widened = command_curriculum(ts.command_range, env_metrics["reward/tracking_lin_vel"].mean() / track_weight,
                                         tier_hi)
            due = (ts.iteration + 1) % curriculum_period == 0
            ts = ts.replace(command_range=jnp.where(due, widened, ts.command_range))
        done = env_metrics["episode/done"]
        n_done = done.sum()
        info.update({k: v.mean() for k, v in env_metrics.items() if k.startswith("reward/")})
        info.update({
            "charts/episodic_return": (env_metrics["episode/return"] * done).sum() / jnp.maximum(n_done, 1),
            "charts/episodes": n_done,
            "charts/mean_reward": traj.reward.mean(),
            "charts/learning_rate": ts.lr,
            "charts/action_std": jnp.exp(ts.params["log_std"]).mean(),
            "episode/fall_rate": (env_metrics["episode/fell"] * done).sum() / jnp.maximum(n_done, 1),
            "episode/length": (env_metrics["episode/length"] * done).sum() / jnp.maximum(n_done, 1),
            "curriculum/level": env_metrics["episode/level"].mean(),
            "curriculum/command_max": ts.command_range[1],
            "speed/forward": env_metrics["speed/forward"].mean(),
            "speed/command": env_metrics["speed/command"].mean(),
            "speed/abs_error": jnp.abs(env_metrics["speed/forward"] - env_metrics["speed/command"]).mean(),
        })
        return ts.replace(iteration=ts.iteration + 1), info

    @partial(jax.jit, donate_argnums=0)
    def train_chunk(ts: TrainState, env_params):
        return jax.lax.scan(lambda ts, _: iteration(ts, env_params), ts, None, length=args.iterations_per_chunk)

    return jax.jit(init), train_chunk, optimizer, replicated, env_sharding


def env_changes(payload: dict, args: Args) -> list[str]:
    """The env settings (`--env.*`) in which this run differs from a checkpoint's, e.g.
    'start_speed_max: 3.5 -> 0.0'. A resume takes the command line's, so a setting not passed again
    falls back to its default."""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out
    saved = flat(json.loads(payload["args"])["env"])
    now = flat(json.loads(json.dumps(dataclasses.asdict(args)))["env"])
    return [f"{k}: {saved.get(k)} -> {v}" for k, v in now.items() if saved.get(k) != v]


def restore_train_state(path, args: Args, init_ts: TrainState, env, env_params,
                        env_sharding) -> tuple[TrainState, dict]:
    """Load a checkpoint into a TrainState shaped like init_ts; refuses another tier or network.

    With the matching envstate.msgpack the run continues exactly. Without it the robots start
    fresh episodes, each at a terrain level drawn from the checkpoint's saved levels (the same
    levels when the robot count is unchanged), so the terrain curriculum is not lost."""
    payload = read_blob(path)
    check_payload(payload, path)
    saved_net, net = json.loads(payload["net"]), net_description(args)
    diff = [f"{k}: {saved_net.get(k)} vs {v}" for k, v in net.items() if saved_net.get(k) != v]
    if abs(float(payload["tier"]) - args.speed) > 1e-6:
        diff.insert(0, f"tier: {payload['tier']} vs {args.speed}")
    if diff:
        raise CheckpointError(f"cannot resume {path}: it differs from this run in " + "; ".join(diff))
    changed = env_changes(payload, args)
    if changed:
        print(f"note: this run's env settings differ from those {path} trained with (this run's are "
              "used): " + "; ".join(changed))
    params = serialization.from_state_dict(init_ts.params, payload["params"])
    opt_state = serialization.from_state_dict(init_ts.opt_state, payload["opt_state"])
    norm = serialization.from_state_dict(init_ts.normalizer, payload["normalizer"])
    key = jnp.asarray(payload["key"], dtype=init_ts.key.dtype)
    ts = init_ts.replace(params=jax.tree.map(jnp.asarray, params), opt_state=jax.tree.map(jnp.asarray, opt_state),
                         normalizer=jax.tree.map(jnp.asarray, norm), lr=jnp.asarray(payload["lr"], jnp.float32),
                         command_range=jnp.asarray(payload["command_range"], jnp.float32),
                         key=key, iteration=jnp.asarray(payload["iteration"], jnp.int32))
    env_file = Path(path).with_name("envstate.msgpack")
    exact = False
    if env_file.is_file():
        blob = read_blob(env_file)
        if (blob.get("iteration") == payload["iteration"] and blob["state"]["obs"].shape[0] == args.num_envs
                and not go1_env.missing_state_fields(blob["state"])):
            env_state = go1_env.expand_state(env_params, blob["state"])
            ts = ts.replace(env_state=put_global(env_state, env_sharding))
            exact = True
    if not exact and "terrain_levels" in payload and env.cfg.terrain.layout == "train":
        saved_levels = np.asarray(payload["terrain_levels"], np.int32)
        if saved_levels.shape[0] == args.num_envs:
            levels = saved_levels
        else:
            levels = np.random.default_rng(int(payload["iteration"])).choice(saved_levels, args.num_envs)
        # keys and levels are host arrays, the same in every process; the robots land on env_sharding
        keys = np.asarray(jax.random.split(jax.random.fold_in(key, 1), args.num_envs))
        reset = jax.jit(jax.vmap(env.reset_at_level, (None, 0, 0)), out_shardings=env_sharding)
        ts = ts.replace(env_state=reset(env_params, keys, levels))
        print(f"note: no matching {env_file.name} next to {path}; the robots start fresh episodes "
              f"at their saved terrain levels (mean {levels.mean():.2f})")
    elif not exact:
        print(f"note: no matching {env_file.name} next to {path}; the robots start fresh episodes")
    # place every leaf as init placed it, so that the jitted chunk sees the same input types
    ts = jax.tree.map(lambda x, ref: put_global(x, ref.sharding), ts, init_ts)
    return ts, payload


# ----------------------------------------------------------------------------------------------
# Evaluation of an expert
# ----------------------------------------------------------------------------------------------

def own_terrain_start(env: go1_env.Go1Env, params, key) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A start (tile, heading, command) for the own-terrain report: a random level, column and
    command as in training, but facing along the level's row of tiles towards its far end
    (backwards for a negative command), so that 10 s of walking stay on that level and on the map.
    With training's random headings a fast robot leaves the map within 10 s on a quarter of them."""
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
    tile = jnp.stack([jnp.zeros((), jnp.int32), jax.random.randint(k_row, (), 0, env.tiles_shape[1])])
    return tile, jnp.zeros(()), vx


def evaluate_expert(path, episodes: int = 256, seed: int = 0, layout: str = "flat",
                    command: Optional[float] = None, start_speed: float = 0.0) -> dict:
    """Deterministic rollouts of `episodes` 10 s episodes (one per robot, no noise).

    layout 'flat': speed tracking at `command` (default the tier speed) from the first column of
    tiles, facing +x (`first_column_start`); 'train': the expert's own training terrain (its tier's
    Table 2 row, or the row of --env.terrain-tier if it trained with one) at a random
    level and the tier's random commands (or `command`), each robot walking along its level
    (`own_terrain_start`). start_speed > 0: a handover, the trunk already moving forward at that
    speed (m/s) at the start, as when the selector hands a running robot to this expert.
    Returns mean forward speed (body frame, over the steps before the episode ended), its spread
    over robots, the fall fraction, the fraction that left the map (an end but not a fall, as in
    training; both starts leave room for 10 s), and (train layout) the episodes and falls on each
    terrain level."""
    policy = load_policy(path)
    cfg = report_env_config(policy, layout, seed)
    env, env_params = go1_env.make_env(cfg)
    vx = policy.tier if command is None else env.check_command(command)

    @jax.jit
    def run(key):
        keys = jax.random.split(key, episodes)

        def start(k):
            k_start, k_reset = jax.random.split(k)
            tile, yaw, vx0 = own_terrain_start(env, env_params, k_start) if layout == "train" else \
                first_column_start(env, env_params, k_start)
            return env.reset_to(env_params, k_reset, tile, yaw, vx0, v0=start_speed)

        state = jax.vmap(start)(keys)
        if layout == "flat" or command is not None:
            state = jax.vmap(env.set_command, (0, None))(state, vx)

        def body(carry, _):
            state, walking, fell, speed_sum, steps = carry
            action = policy_action(policy.actor_hidden, policy.params, policy.normalizer, state.obs)
            state = jax.vmap(env.step, (None, 0, 0))(env_params, state, action)
            # an episode ends at a fall or, as in training, where the robot leaves the map (past
            # that it would walk off the heightfield's edge and drop: not a fall of the policy)
            fell = fell | (walking & state.terminated)
            # the steps walked, the one that ended the episode included
            speed_sum = speed_sum + jnp.where(walking, state.metrics["speed/forward"], 0.0)
            steps = steps + walking
            walking = walking & ~(state.terminated | state.truncated)
            return (state, walking, fell, speed_sum, steps), None

        zeros = jnp.zeros(episodes)
        init = (state, jnp.ones(episodes, bool), jnp.zeros(episodes, bool), zeros, zeros)
        (state, _, fell, speed_sum, steps), _ = jax.lax.scan(body, init, None, length=cfg.max_steps)
        left_map = ~fell & (steps < cfg.max_steps)
        return ~fell, left_map, speed_sum / jnp.maximum(steps, 1), state.command[:, 0], state.tile[:, 0]

    alive, left_map, speed, commands, level = jax.device_get(run(jax.random.PRNGKey(seed)))
    out = {"tier": policy.tier, "layout": layout, "episodes": episodes, "start_speed": float(start_speed),
           "command": float(vx) if layout == "flat" else float(np.mean(commands)),
           "mean_speed": float(speed.mean()), "std_speed": float(speed.std()),
           "fall_rate": float(1.0 - alive.mean()), "left_map_rate": float(left_map.mean())}
    if layout == "train":  # no curriculum and no auto-reset here: each robot stays on its level
        out["terrain_row"] = float(cfg.terrain.tier)  # the Table 2 row it trained on (--env.terrain-tier)
        levels = range(cfg.terrain.train_levels)
        out["episodes_by_level"] = [int((level == i).sum()) for i in levels]
        out["falls_by_level"] = [int(((level == i) & ~alive).sum()) for i in levels]
    return out


HANDOVER_SPEED = terrain_lib.TIERS[-1]
"""The handover report's start speed (m/s): the selector hands over robots running at up to this."""


def expert_report(path, episodes: int = 256) -> dict:
    """The report of an expert (`--eval`, `evaluate.py --track-speed`): 'flat', speed tracking at the
    tier speed; 'train', falls on its own training terrain from rest; 'handover', the same starts
    with the trunk moving at HANDOVER_SPEED and the command the tier speed."""
    flat = evaluate_expert(path, episodes, layout="flat")
    return {"flat": flat, "train": evaluate_expert(path, episodes, layout="train"),
            "handover": evaluate_expert(path, episodes, layout="train", command=flat["tier"],
                                        start_speed=HANDOVER_SPEED)}


def report_env_config(policy: Policy, layout: str, seed: int) -> EnvConfig:
    """The env of `evaluate_expert`: the expert's own training settings (its terrain_tier too), on
    `layout`, without noise, resets or curricula, every level open."""
    cfg = EnvConfig(**{**_env_config_kwargs(policy.env_config), "tier": policy.tier,
                       "noise_level": 0.0, "auto_reset": False, "random_heading": False,
                       "terrain": TerrainConfig(layout=layout, seed=seed),  # EnvConfig sets the train row
                       "curriculum": False, "command_curriculum": False})
    if layout == "train":
        cfg = dataclasses.replace(cfg, max_init_level=cfg.terrain.train_levels - 1)
    return cfg


def _env_config_kwargs(saved: dict) -> dict:
    """EnvConfig keyword arguments from a saved (JSON) config, nested dataclasses rebuilt."""
    kwargs = dict(saved)
    kwargs["terrain"] = TerrainConfig(**{k: tuple(v) if isinstance(v, list) else v
                                         for k, v in saved["terrain"].items()})
    if saved.get("rewards") is not None:
        kwargs["rewards"] = go1_env.RewardScales(**saved["rewards"])
    if saved.get("command_range") is not None:
        kwargs["command_range"] = tuple(saved["command_range"])
    return kwargs


# ----------------------------------------------------------------------------------------------
# Host loop: logging, checkpoints, progress
# ----------------------------------------------------------------------------------------------

def draw_curve(ax, csv_path: Path, column: str = "charts/episodic_return", window: int = 50,
               legend: bool = False) -> int:
    """The paper's Figure 4 style on `ax`: the per-iteration value (light) and its moving average
    (dark). Returns the number of rows the CSV had."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["iteration"]) for r in rows])
    y = np.array([float(r[column]) if r[column] not in ("", "nan") else np.nan for r in rows])
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    ax.plot(x, y, color="tab:blue", alpha=0.3, lw=1, label="per iteration" if legend else None)
    if len(y) >= 2:
        w = min(window, len(y))
        ma = np.convolve(y, np.ones(w) / w, mode="valid")
        ax.plot(x[w - 1:], ma, color="tab:blue", lw=2, label=f"{w}-iteration moving average" if legend else None)
    ax.grid(alpha=0.3)
    return len(rows)


def plot_curve(csv_path: Path, png_path: Path, title: str, column: str = "charts/episodic_return",
               window: int = 50, xlabel: str = "iteration") -> None:
    """`draw_curve` of one CSV column as a PNG of its own."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    if not draw_curve(ax, csv_path, column, window, legend=True):
        plt.close(fig)
        return
    ax.set(xlabel=xlabel, ylabel=column.split("/")[-1].replace("_", " "), title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


def write_csv(path: Path, rows: list[dict]) -> None:
    """All rows so far, written to a temp file and renamed (a crash never leaves half a log)."""
    path = Path(path)
    with open(path.with_suffix(".tmp"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[-1].keys()))
        w.writeheader()
        w.writerows(rows)
    os.replace(path.with_suffix(".tmp"), path)


def install_stop_handler() -> list:
    """SIGTERM / SIGINT ask the loop to checkpoint after the running chunk and stop (the list
    becomes non-empty); a second signal stops at once."""
    import signal

    stop = []

    def handler(signum, frame):
        if stop:
            raise KeyboardInterrupt
        stop.append(signum)
        print(f"signal {signum}: checkpointing after this chunk, then stopping", flush=True)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _fmt_eta(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def train(args: Args) -> Path:
    out = Path(args.out_dir or f"runs/ppo_{args.speed}")
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, csv_path = out / "checkpoint.msgpack", out / "log.csv"
    mesh = make_mesh()
    env, env_params = go1_env.make_env(args.env)
    init, train_chunk, _, replicated, env_sharding = make_train(args, env, mesh)
    env_params = put_global(env_params, replicated)
    main_process = jax.process_index() == 0
    log = print if main_process else (lambda *a, **k: None)

    t0 = time.time()
    ts = init(put_global(jax.random.PRNGKey(args.seed), replicated), env_params)
    env_steps, wall_before = 0, 0.0
    if args.resume:
        ts, payload = restore_train_state(args.resume, args, ts, env, env_params, env_sharding)
        env_steps, wall_before = payload["env_steps"], payload["wall_time"]
        log(f"resumed {args.resume} at iteration {int(ts.iteration)} ({env_steps:,} env steps)")
    start_iter = int(ts.iteration)
    n_iters = args.num_iterations
    if start_iter >= n_iters:
        log(f"nothing to do: the checkpoint is at iteration {start_iter} of {n_iters}")
        return ckpt_path

    # keep the CSV rows up to the checkpoint; rows a crash wrote after it are dropped
    rows = []
    if args.resume and csv_path.is_file():
        rows = [r for r in csv.DictReader(open(csv_path)) if int(r["iteration"]) < start_iter]

    log(f"PPO expert {args.speed} m/s: {args.num_envs} robots x {args.num_steps} steps = "
        f"{args.batch_size:,} steps/iteration, {n_iters} iterations ({n_iters * args.batch_size:,} "
        f"steps), {mesh.devices.size} device(s) in {jax.process_count()} process(es) [{jax.devices()[0].platform}]")
    last_ckpt = time.time()
    saved = f"{args.resume} (iteration {start_iter})" if args.resume else None  # last checkpoint of this run
    compile_s = None
    it = start_iter
    stop = install_stop_handler()
    stopping = False
    run_chunk, aot_s = train_chunk, 0.0
    if jax.process_count() > 1:  # compile first, then start the first collective together
        t = time.time()
        run_chunk = train_chunk.lower(ts, env_params).compile()
        barrier("ppo_expert/compiled")
        aot_s = time.time() - t
    while it < n_iters and not stopping:
        t_chunk = time.time()
        new_ts, metrics = run_chunk(ts, env_params)
        metrics = gather_to_host(metrics)
        chunk_s = time.time() - t_chunk
        if compile_s is None:
            compile_s = aot_s + chunk_s  # the first call includes compilation
            log(f"first chunk (compile + run): {compile_s:.1f} s")
        bad = [k for k, v in metrics.items() if k.startswith("losses/") and not np.isfinite(v).all()]
        if bad or not bool(gather_to_host(all_finite(new_ts.params))):
            sys.exit(f"error: NaN in {', '.join(bad) or 'parameters'} during iterations {it}..{it + args.iterations_per_chunk - 1}; "
                     f"training stopped, last good checkpoint: {saved or 'none written yet'}")
        ts = new_ts
        steps_chunk = args.batch_size * args.iterations_per_chunk
        sps = steps_chunk / chunk_s
        for i in range(args.iterations_per_chunk):
            env_steps += args.batch_size
            row = {"iteration": it + i, "env_steps": env_steps, "charts/SPS": sps}
            row.update({k: float(v[i]) for k, v in metrics.items()})
            rows.append(row)
        it += args.iterations_per_chunk
        if main_process:
            write_csv(csv_path, rows)
        wall = wall_before + time.time() - t0
        r = rows[-1]
        eta = (n_iters - it) * args.batch_size / sps
        log(f"it {it:5d}/{n_iters} | steps {env_steps:>12,} | return {r['charts/episodic_return']:7.3f} | "
              f"vx {r['speed/forward']:5.2f}/{r['speed/command']:5.2f} | falls {r['episode/fall_rate']:.3f} | "
              f"level {r['curriculum/level']:.2f} | cmd<={r['curriculum/command_max']:.1f} | kl {r['losses/approx_kl']:.4f} | lr {r['charts/learning_rate']:.1e} | "
              f"SPS {sps:>9,.0f} | ETA {_fmt_eta(eta)}", flush=True)
        # every process takes the same decisions (saving gathers the robots from all of them)
        due, stopping = agree(time.time() - last_ckpt > args.checkpoint_every_s or it >= n_iters, bool(stop))
        if due or stopping:
            save_checkpoint(ckpt_path, args, ts, env_steps, wall)
            saved = f"{ckpt_path} (iteration {it})"
            last_ckpt = time.time()
    if main_process:
        plot_curve(csv_path, out / "curve.png", f"PPO expert {args.speed} m/s: mean episodic return")
    this_run = time.time() - t0
    log(f"done: {env_steps:,} env steps in {wall_before + this_run:.0f} s wall over all its runs (this one: "
        f"{this_run:.0f} s, {compile_s:.0f} s of it the first chunk), checkpoint {ckpt_path}")
    return ckpt_path


def main(args: Args) -> None:
    if args.eval:
        report = expert_report(args.eval, args.eval_episodes)
        flat, rough, handover = report["flat"], report["train"], report["handover"]
        print(f"expert {flat['tier']} m/s, {args.eval_episodes} episodes of 10 s, deterministic policy")
        print(f"  flat ground, command {flat['command']:.2f} m/s: mean forward speed "
              f"{flat['mean_speed']:.3f} +- {flat['std_speed']:.3f} m/s, falls {flat['fall_rate']:.3f}")
        print(f"  own training terrain (Table 2's {rough['terrain_row']} m/s row, all levels): falls {rough['fall_rate']:.3f}, "
              f"mean speed {rough['mean_speed']:.3f} m/s at mean command {rough['command']:.2f}")
        print("  falls by terrain level: " + ", ".join(
            f"{i}: {f}/{n}" for i, (f, n) in enumerate(zip(rough["falls_by_level"], rough["episodes_by_level"]))))
        print(f"  own training terrain, handover (trunk starting at {HANDOVER_SPEED} m/s, command {flat['tier']} m/s): "
              f"falls {handover['fall_rate']:.3f}")
        return
    init_distributed(args)
    train(args)


if __name__ == "__main__":
    import tyro

    try:
        main(tyro.cli(Args))
    except (EnvError, TerrainError, CheckpointError) as e:
        sys.exit(f"error: {e}")
