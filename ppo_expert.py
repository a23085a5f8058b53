"""PPO speed expert: trains the Go1 to track forward-speed commands on one tier's terrain.

    python ppo_expert.py --speed 3.5        # the 3.5 m/s expert, into runs/ppo_3.5

The lower layer of Zhang et al., "Dual-Layer Reinforcement Learning for Quadruped Robot Locomotion
and Speed Control in Complex Environments", Appl. Sci. 14(19):8697, 2024 (§2.7, Tables 1-2): one
expert per speed tier, trained on its own row of Table 2 with the Table 1 rewards, by PPO as in
rsl_rl v1.0.2 / legged_gym. Beyond the paper, which gives no PPO settings: rsl_rl's
hyperparameters, an observation normaliser saved with the policy, and a per-tier recipe in the
defaults (go1_env.TIER_REWARDS; TIER_START_SPEED: handover starts for the slower three;
TIER_STEPS below). `--env.terrain-tier` trains on another row's ground (2.5 for the 3.5 m/s
expert: the 'hard-ground' recipe).

Outputs in the run folder, rewritten at every checkpoint: checkpoint.msgpack + envstate.msgpack
(for --resume), policy.msgpack (the expert that ddqn_speed.py and evaluate.py load), log.csv and
curve.png. Ctrl-C or SIGTERM checkpoints and stops; a second signal exits at once.

Layout: Args -> containers -> networks -> PPO maths -> make_train (one jitted iteration: rollout,
GAE, losses, update, curricula) -> checkpoints -> train (the host loop) -> main.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import go1_env
import terrain as terrain_lib
from dual_layer import run as run_lib
from dual_layer.policy import MLP, Normalizer, normalize, normalizer_init, normalizer_update
from dual_layer.policy import save_policy
from dual_layer.run import CheckpointError
from go1_env import EnvConfig, EnvError, NUM_ACTIONS, OBS_SIZE

# Training length per tier; with go1_env.TIER_START_SPEED / TIER_REWARDS the recipe
# of `python ppo_expert.py --speed S`. The 1.5 m/s expert learns slowest of the four (its terrain
# curriculum leaves level 0 only after about 80 M steps), so it takes twice the steps.
TIER_STEPS = {0.5: 100_000_000, 1.5: 200_000_000, 2.5: 100_000_000, 3.5: 100_000_000}


@dataclass(frozen=True)
class Args:
    """Train one speed expert with PPO (defaults: rsl_rl / legged_gym's PPO config)."""

    speed: float = 2.5
    """Speed tier to train (m/s): one of 0.5, 1.5, 2.5, 3.5."""
    total_timesteps: Optional[int] = None
    """Env steps to train for (all robots), whole iterations; None = the tier's (TIER_STEPS)."""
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
    """rsl_rl's rule per minibatch: lr / 1.5 if KL > 2 desired_kl, x 1.5 if KL < desired_kl / 2."""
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
    matmul_precision: Literal["float32", "tensorfloat32"] = "float32"
    """The networks' matrix products on a GPU (the physics runs at JAX_DEFAULT_MATMUL_PRECISION,
    float32 for MJX); a CPU computes float32 either way."""
    seed: int = 1
    """Seed of everything: networks, robots, noise."""
    out_dir: Optional[str] = None
    """Run folder; default: the folder of --resume, else runs/ppo_<speed>."""
    resume: Optional[str] = None
    """checkpoint.msgpack to continue (same tier and networks), with this command's settings."""
    overwrite: bool = False
    """Replace the run already in the run folder (its checkpoint, policy, log and curve)."""
    allow_cpu: bool = False
    """Train even where JAX finds no accelerator (useful with a small --num-envs)."""
    checkpoint_every_s: float = 180.0
    """Wall-clock seconds between checkpoints; one is also written at the end and on a stop."""
    dry_run: bool = False
    """Check the flags and the run folder, print 'start', 'resume' or 'done' and exit."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The environment (its tier comes from --speed)."""

    RANGES: ClassVar[dict[str, tuple[float, float]]] = dict(
        speed=(0.5, 3.5), total_timesteps=(1, 10**13), num_envs=(1, 1_048_576),
        num_steps=(1, 10_000), update_epochs=(1, 1000), num_minibatches=(1, 1_048_576),
        learning_rate=(1e-6, 1.0), desired_kl=(1e-6, 10.0), gamma=(0.0, 1.0),
        gae_lambda=(0.0, 1.0), clip_coef=(1e-3, 10.0), ent_coef=(0.0, 10.0), vf_coef=(0.0, 100.0),
        max_grad_norm=(1e-3, 1e6), init_noise_std=(1e-3, 10.0), actor_hidden=(1, 8192),
        critic_hidden=(1, 8192), seed=(0, 2**31 - 1), checkpoint_every_s=(1.0, 1e7))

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

def make_networks(actor_hidden, critic_hidden, precision=None):
    """The Gaussian policy's mean network (small last layer: start near the default pose) and
    the value network, both ELU MLPs on the normalised observation."""
    return (MLP(tuple(actor_hidden), NUM_ACTIONS, out_scale=0.01, precision=precision),
            MLP(tuple(critic_hidden), 1, precision=precision))


# ----------------------------------------------------------------------------------------------
# PPO maths: small named functions, each unit-tested
# ----------------------------------------------------------------------------------------------

def gaussian_logp(mean, log_std, action):
    """log N(action; mean, exp(log_std)^2), summed over the action dimensions."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
    """KL(old || new) of diagonal Gaussians, summed over the action dimensions (rsl_rl's)."""
    spread = jnp.exp(2 * log_std_old) + jnp.square(mean_old - mean_new)
    return jnp.sum(log_std_new - log_std_old + spread / (2 * jnp.exp(2 * log_std_new)) - 0.5,
                   axis=-1)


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


def adapt_lr(lr, kl, desired_kl):
    """rsl_rl's adaptive schedule: shrink when the update moved too far, grow when too little."""
    lr = jnp.where(kl > 2.0 * desired_kl, jnp.maximum(1e-5, lr / 1.5), lr)
    return jnp.where((kl < desired_kl / 2.0) & (kl > 0.0), jnp.minimum(1e-2, lr * 1.5), lr)


def curriculum_tracking(tracking_reward, edges, weight):
    """The unscaled tracking_lin_vel reward the command curriculum judges: the mean over the steps
    of robots that are not on the 'edges' robot (go1_env.EnvConfig.edges_share), which track
    less well and would otherwise hold the range back (0 if there are none)."""
    normal = 1.0 - edges
    return (tracking_reward * normal).sum() / jnp.maximum(normal.sum(), 1.0) / weight


def command_curriculum(command_range, tracking, top, threshold=0.8, step=0.5):
    """legged_gym's command curriculum: widen the top of the range by `step` (up to `top`) when
    the mean unscaled tracking_lin_vel reward exceeds `threshold`."""
    hi = jnp.where(tracking > threshold, jnp.minimum(command_range[1] + step, top),
                   command_range[1])
    return command_range.at[1].set(hi)


# ----------------------------------------------------------------------------------------------
# Training: one jitted PPO iteration
# ----------------------------------------------------------------------------------------------

def make_mesh() -> Mesh:
    """Every local device on one axis; robots (the env batch) are split along it."""
    return Mesh(np.array(jax.devices()), ("envs",))


def make_train(args: Args, env: go1_env.Go1Env, mesh: Mesh):
    """Returns init(key, env_params) -> TrainState and
    train_step(ts, env_params) -> (ts, metrics, finite), one PPO iteration; both jitted."""
    actor, critic = make_networks(args.actor_hidden, args.critic_hidden, args.matmul_precision)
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
# Checkpoints (checkpoint.msgpack + envstate.msgpack for --resume) and the policy file
# ----------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = "dual-layer-go1/ppo-expert-checkpoint/1"
RUN_FILES = ("checkpoint.msgpack", "envstate.msgpack", "policy.msgpack", "log.csv", "curve.png")
PROGRESS = {"steps": ("env_steps", ">12,"), "return": ("charts/episodic_return", "7.3f"),
            "vx": ("speed/forward", "5.2f"), "command": ("speed/command", "5.2f"),
            "falls": ("episode/fall_rate", ".3f"), "level": ("curriculum/level", ".2f"),
            "cmd<=": ("curriculum/command_max", ".1f"), "kl": ("losses/approx_kl", ".4f"),
            "lr": ("charts/learning_rate", ".1e"), "SPS": ("charts/SPS", ">9,.0f")}
"""The columns of a progress line: label -> (log.csv column, format)."""
SAVED = ("params", "opt_state", "normalizer", "lr", "command_range", "key", "iteration")
"""The TrainState fields a checkpoint holds; the robots go to envstate.msgpack."""


def net_description(args: Args) -> dict:
    return {"obs_size": OBS_SIZE, "action_size": NUM_ACTIONS, "activation": "elu",
            "actor_hidden": list(args.actor_hidden), "critic_hidden": list(args.critic_hidden)}


def save_checkpoint(path: Path, args: Args, ts: TrainState, meta: dict) -> None:
    """checkpoint.msgpack and envstate.msgpack for --resume, then policy.msgpack beside them."""
    host = jax.device_get(ts)
    run_lib.save_checkpoint(path, CHECKPOINT_FORMAT, args, meta,
                            {k: getattr(host, k) for k in SAVED},
                            {"state": go1_env.compact_state(host.env_state)},
                            tier=float(args.speed), net=json.dumps(net_description(args)))
    save_policy(path.with_name("policy.msgpack"), args.speed, args.actor_hidden,
                host.params["actor"], host.normalizer, json.dumps(dataclasses.asdict(args)), meta)


def read_checkpoint(path, args: Args) -> dict:
    """A checkpoint's payload, refused unless this run can continue it (same tier, networks)."""
    payload = run_lib.read_checkpoint(path, CHECKPOINT_FORMAT)
    saved_net, net = json.loads(payload["net"]), net_description(args)
    diff = [f"{k}: {saved_net.get(k)} vs {v}" for k, v in net.items() if saved_net.get(k) != v]
    if abs(float(payload["tier"]) - args.speed) > 1e-6:
        diff.insert(0, f"tier: {payload['tier']} vs {args.speed}")
    if diff:
        raise CheckpointError(f"cannot resume {path}: it differs from this run in "
                              + "; ".join(diff))
    return payload


def env_changes(payload: dict, args: Args) -> list[str]:
    """The env settings in which this run differs from a checkpoint's ('start_speed_max: 3.5 ->
    0.0'): a resume takes the command line's, so a setting not passed again is its default's."""
    return run_lib.changed_settings(json.loads(payload["args"]), args, "env")


# ----------------------------------------------------------------------------------------------
# The host loop
# ----------------------------------------------------------------------------------------------

def command_line(args: Args) -> str:
    """The command that makes `args`: --speed and every flag that differs from its default."""
    return run_lib.command_line("ppo_expert.py", args, Args(speed=args.speed),
                                first=("--speed", str(args.speed)))


def train(args: Args) -> Path:
    """Train (or resume) into args.run_dir; returns the checkpoint's path. A stop signal
    checkpoints the last completed iteration and ends the run early."""
    out, n_iters, ckpt = args.run_dir, args.num_iterations, args.run_dir / "checkpoint.msgpack"
    mesh = make_mesh()
    env, env_params = go1_env.make_env(args.env)
    init, train_step = make_train(args, env, mesh)
    env_params = jax.device_put(env_params, NamedSharding(mesh, P()))
    print(f"PPO expert {args.speed} m/s: {args.num_envs} robots x {args.num_steps} steps = "
          f"{args.batch_size:,} steps/iteration, {n_iters} iterations "
          f"({n_iters * args.batch_size:,} steps), {mesh.devices.size} device(s) "
          f"({run_lib.machine()})", flush=True)
    resume = dataclasses.replace(args, resume=str(ckpt), out_dir=None, overwrite=False)
    with run_lib.Run(out, command_line(args), RUN_FILES, end=n_iters,
                     save=lambda ts, meta: save_checkpoint(ckpt, args, ts, meta),
                     checkpoint_every_s=args.checkpoint_every_s, progress=PROGRESS,
                     curve=(f"PPO expert {args.speed} m/s: mean episodic return", 50),
                     resume=command_line(resume),
                     then=f"evaluate: python evaluate.py --expert {out / 'policy.msgpack'}") as run:
        if args.overwrite:
            run.clear()
        ts = run.call(init, jax.random.PRNGKey(args.seed), env_params)
        if args.resume:
            payload = read_checkpoint(args.resume, args)
            for line in env_changes(payload, args):
                print(f"note: env setting differs from {args.resume} (this run's is used): {line}")
            ts, _ = run_lib.restore(ts, payload, SAVED, Path(args.resume).with_name(
                "envstate.msgpack"), partial(go1_env.expand_state, env_params))
            run.resume(Path(args.resume), json.loads(payload["meta"]), int(ts.iteration))
        run.begin(ts, int(ts.iteration))
        if run.iteration < n_iters:
            compiled = run.compile(train_step, ts, env_params)
        while run.iteration < n_iters and not run.stopping:
            ts, metrics, ok = jax.device_get(run.call(compiled, ts, env_params))
            bad = [k for k, v in metrics.items() if k.startswith("losses/") and not np.isfinite(v)]
            if bad or not ok:
                run.nan_stop(", ".join(bad) or "parameters")
            run.step(ts, {"env_steps": run.env_steps + args.batch_size,
                          "charts/SPS": args.batch_size / run.call_s,
                          **{k: float(v) for k, v in metrics.items()}})
    return ckpt


def check_args(args: Args) -> None:
    terrain_lib.tier_row(args.speed)
    if args.num_envs % args.num_minibatches:
        raise EnvError(f"--num-envs {args.num_envs} must divide by --num-minibatches "
                       f"{args.num_minibatches}")
    if args.num_envs % jax.device_count():
        raise EnvError(f"--num-envs {args.num_envs} must divide by the {jax.device_count()} "
                       "devices")
    if args.resume:
        read_checkpoint(args.resume, args)
    run_lib.check_run(args.run_dir / "policy.msgpack", args.resume, args.num_iterations,
                      args.overwrite, args.dry_run)


def parse_args(argv=None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2, before any work or file."""
    return run_lib.parse_flags(Args, argv, check_args)


def main(args: Args) -> None:
    run_lib.main(args, train, args.run_dir / "policy.msgpack", args.num_iterations,
                 small="--num-envs 64 --total-timesteps 100000")


if __name__ == "__main__":
    main(parse_args())
