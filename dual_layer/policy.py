"""The policies and the dual-layer step, shared by the trainers, the evaluation and the videos.

  - `MLP`, `Normalizer`: the ELU networks of the experts' actor and critic and of the selector's
    Q-network, and the running observation statistics saved with each;
  - policy.msgpack (`save_policy`, `load_policy`): an expert, rebuilt from its file alone;
  - selector.msgpack (`save_selector`, `load_selector`): a selector, likewise;
  - `Experts`, `load_experts`, `expert_action`: the frozen experts stacked on a leading tier axis,
    an argument of the jitted code (data, not a closed-over constant);
  - `selector_obs`, `q_values`, `greedy_command`: what the selector sees and chooses;
  - `dual_layer_step`: choosing a command, handing the robot to the chosen expert and stepping it
    0.02 s, the one step under ddqn_speed.py's training, evaluate.py's routes and play.py's videos.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import go1_env
from dual_layer.run import CheckpointError, file_sha256, read_blob, state_dict, write_blob
from go1_env import NUM_ACTIONS, OBS_SIZE
from terrain import TIERS

POLICY_FORMAT = "dual-layer-go1/ppo-expert-policy/1"
SELECTOR_FORMAT = "dual-layer-go1/ddqn-selector/3"
SPEEDS = jnp.asarray(TIERS)
"""The selector's commands (m/s), one per expert, TIERS order."""
DECISION_STEPS = 20
"""Policy steps (0.02 s) per selector decision by default: 2.5 Hz, as in the paper."""


# ----------------------------------------------------------------------------------------------
# Networks and the observation normaliser
# ----------------------------------------------------------------------------------------------

class MLP(nn.Module):
    """ELU hidden layers, a linear output whose initial scale is out_scale (0.01 for the actor, so
    that it starts near the default pose)."""

    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0
    precision: Optional[str] = None  # of the matrix products; None = JAX's default

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.elu(nn.Dense(width, precision=self.precision)(x))
        init = nn.initializers.variance_scaling(self.out_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.out, kernel_init=init, precision=self.precision)(x)


@struct.dataclass
class Normalizer:
    """Running mean and variance of observations (parallel Welford); saved with each network."""

    mean: jax.Array  # [obs]
    var: jax.Array  # [obs]
    count: jax.Array  # []


def normalizer_init(size: int = OBS_SIZE) -> Normalizer:
    # a strong float32 count, as a restored file's is: a weakly typed one would give a fresh run
    # and its resumes two compiled programs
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


def restore_normalizer(saved: dict) -> Normalizer:
    return Normalizer(mean=jnp.asarray(saved["mean"]), var=jnp.asarray(saved["var"]),
                      count=jnp.asarray(saved["count"]))


def policy_action(actor_hidden, actor_params, normalizer: Normalizer, obs):
    """An expert's deterministic action (the Gaussian's mean), obs [..., 235] -> [..., 12]."""
    actor = MLP(tuple(actor_hidden), NUM_ACTIONS, out_scale=0.01)
    return actor.apply({"params": actor_params}, normalize(normalizer, obs))


def q_values(q_hidden, params, normalizer: Normalizer, obs):
    """The selector's value of each speed command, obs [..., 235 + K] -> [..., 4] (TIERS order)."""
    return MLP(tuple(q_hidden), len(TIERS)).apply({"params": params}, normalize(normalizer, obs))


# ----------------------------------------------------------------------------------------------
# policy.msgpack: one expert
# ----------------------------------------------------------------------------------------------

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
    """The light file evaluation loads (about 1.2 MB at the default widths): the actor, its
    observation normaliser, the widths, the tier, the training Args (env included) and `meta`."""
    write_blob(path, {
        "format": POLICY_FORMAT,
        "tier": float(tier),
        "net": json.dumps({"obs_size": OBS_SIZE, "action_size": NUM_ACTIONS, "activation": "elu",
                           "actor_hidden": list(actor_hidden)}),
        "args": args_json,
        "meta": json.dumps(meta),
        "params": state_dict(actor_params),
        "normalizer": state_dict(normalizer),
    })


def _not_this_kind(path, payload: dict, kind: str, light: str) -> CheckpointError:
    found = str(payload.get("format"))
    what = (f"a training checkpoint (for --resume); load the {light} written beside it"
            if found.endswith("checkpoint/1") else f"of format {found!r}")
    return CheckpointError(f"{path} is not {kind}: it is {what}")


def load_policy(path, expect_tier: Optional[float] = None) -> Policy:
    """The deterministic expert of a policy.msgpack; refuses a corrupt file, any other kind of
    file (a training checkpoint too) and, with expect_tier, an expert of another tier."""
    payload = read_blob(path)
    if payload.get("format") != POLICY_FORMAT:
        raise _not_this_kind(path, payload, "an expert policy file", "policy.msgpack")
    net = json.loads(payload["net"])
    if net["obs_size"] != OBS_SIZE or net["action_size"] != NUM_ACTIONS:
        raise CheckpointError(f"{path} maps {net['obs_size']} observations to {net['action_size']} "
                              f"actions; this code uses {OBS_SIZE} -> {NUM_ACTIONS}")
    tier = float(payload["tier"])
    if expect_tier is not None and abs(tier - expect_tier) > 1e-6:
        raise CheckpointError(f"{path} is the {tier} m/s expert, expected the {expect_tier} m/s "
                              "one")
    return Policy(tier=tier, params=jax.tree.map(jnp.asarray, payload["params"]),
                  normalizer=restore_normalizer(payload["normalizer"]),
                  actor_hidden=tuple(net["actor_hidden"]),
                  env_config=json.loads(payload["args"])["env"], meta=json.loads(payload["meta"]))


# ----------------------------------------------------------------------------------------------
# The stacked experts
# ----------------------------------------------------------------------------------------------

@struct.dataclass
class Experts:
    """Frozen experts stacked on a leading expert axis: an argument of the jitted code."""

    params: dict  # actor params, each leaf [K, ...]
    normalizer: Normalizer  # each leaf [K, ...]
    hidden: tuple[int, ...] = struct.field(pytree_node=False)  # their common actor widths


def expert_path(expert_dir, speed) -> Path:
    return Path(expert_dir) / f"{speed}" / "policy.msgpack"


def load_experts(expert_dir, speeds) -> tuple[Experts, list[dict]]:
    """The experts of `speeds` from <expert_dir>/<speed>/policy.msgpack (each file's tier
    checked), stacked, and for each its {"speed", "path", "sha256"}."""
    policies, files = [], []
    for speed in speeds:
        path = expert_path(expert_dir, speed)
        if not path.is_file():
            raise CheckpointError(f"missing expert {path}: train it with "
                                  f"`python ppo_expert.py --speed {speed} --out-dir {path.parent}`")
        policies.append(load_policy(path, expect_tier=speed))
        files.append({"speed": speed, "path": str(path), "sha256": file_sha256(path)})
    hidden = {p.actor_hidden for p in policies}
    if len(hidden) != 1:
        raise CheckpointError(f"experts have different network widths {sorted(hidden)}; they must "
                              "match to be stacked")
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    return Experts(params=jax.tree.map(stack, *[p.params for p in policies]),
                   normalizer=jax.tree.map(stack, *[p.normalizer for p in policies]),
                   hidden=policies[0].actor_hidden), files


def same_experts(trained_over: list[dict], files: list[dict]) -> bool:
    """Whether `files` (as `load_experts` lists them) hold, for each expert speed a selector was
    trained over, the very file it was trained over (same sha256)."""
    sha = {float(f["speed"]): f["sha256"] for f in files}
    return all(sha.get(float(f["speed"])) == f["sha256"] for f in trained_over)


def expert_action(experts: Experts, which, obs):
    """Each robot's action from its own expert: obs [N, 235], which [N] tier index -> [N, 12].

    Every expert runs on every robot and the chosen row is kept: K small MLPs cost less than
    gathering a parameter set per robot."""
    act = partial(policy_action, experts.hidden)
    all_actions = jax.vmap(act, (0, 0, None))(experts.params, experts.normalizer, obs)  # [K, N, 12]
    return jnp.take_along_axis(all_actions, which[None, :, None], axis=0)[0]


# ----------------------------------------------------------------------------------------------
# What the selector sees: the experts' observation and its own look-ahead scan
# ----------------------------------------------------------------------------------------------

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


@struct.dataclass
class SelectorNet:
    """What choosing a command needs of a selector: its arrays (an argument of the jitted code)
    and, static, its widths, its look-ahead points and its decision period."""

    params: dict
    normalizer: Normalizer
    q_hidden: tuple[int, ...] = struct.field(pytree_node=False)
    look_ahead: tuple[tuple[float, float], ...] = struct.field(pytree_node=False)  # [K] (x, y)
    decision_steps: int = struct.field(pytree_node=False)  # policy steps per decision

    @property
    def points(self) -> np.ndarray:
        return np.asarray(self.look_ahead, np.float32).reshape(-1, 2)


def greedy_command(env: go1_env.Go1Env, sel: SelectorNet, params, state: go1_env.State):
    """The selector's command for the robots of one map, state [R] -> [R] tier index."""
    obs = jax.vmap(partial(selector_obs, env, sel.points, params))(state.obs, state.data.qpos)
    return jnp.argmax(q_values(sel.q_hidden, sel.params, sel.normalizer, obs), axis=-1)


# ----------------------------------------------------------------------------------------------
# The dual-layer step
# ----------------------------------------------------------------------------------------------

def dual_layer_action(env: go1_env.Go1Env, experts: Experts, state: go1_env.State, command,
                      expert, decide) -> tuple[go1_env.State, jax.Array]:
    """The upper layer hands over, the lower layer acts, for the robots of one map [R]: where
    `decide` ([] or [R] bool) the speed command becomes SPEEDS[command] (the observation follows);
    then each robot's expert (`expert`, [R] tier index) acts on its observation. Returns the state
    with its command and the actions [R, 12]."""
    decide = jnp.broadcast_to(decide, jnp.shape(command))
    state = jax.vmap(env.set_command)(state, SPEEDS[command], decide)
    return state, expert_action(experts, expert, state.obs)


def dual_layer_step(env: go1_env.Go1Env, params, experts: Experts, state: go1_env.State, command,
                    expert, decide, physics: Optional[Callable] = None) -> go1_env.State:
    """One 0.02 s policy step of the dual layer for the robots of one map [R]
    (`dual_layer_action`, then the physics: `physics(params, state, action)`, by default the
    env's MJX step of every robot)."""
    state, action = dual_layer_action(env, experts, state, command, expert, decide)
    step = physics or jax.vmap(env.step, (None, 0, 0))
    return step(params, state, action)


# ----------------------------------------------------------------------------------------------
# selector.msgpack: one selector
# ----------------------------------------------------------------------------------------------

SELECTOR_VARIANTS = {
    # its own 3 m scan (90 points): at 3.5 m/s two decisions see a tile before the robot is on it
    "look": ("--look-ahead-m", "3.0"),
    # 5 Hz, with the same discount per second (0.975^2 = 0.95 per 0.4 s)
    "fast": ("--decision-steps", "10", "--gamma", "0.975"),
    # a fall costs 10 on top of the rewards it ends: about half of a running robot's value
    "fall": ("--fall-penalty", "10"),
    # training tiles drawn over the harder half of their rows' range, [0.5, 1]
    "hard": ("--env.terrain.eval-difficulty", "0.5", "1"),
    "all": ("--look-ahead-m", "3.0", "--decision-steps", "10", "--gamma", "0.975",
            "--fall-penalty", "10", "--env.terrain.eval-difficulty", "0.5", "1"),
}
"""Selectors over the four experts beyond the paper's, by name: the flags each adds to `python
ddqn_speed.py`. scripts/train_all.sh trains each into runs/ddqn_<name> and installs it into
assets/selectors/<name>/; evaluate.py's --variants gives each its row."""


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

    @property
    def net(self) -> SelectorNet:
        return SelectorNet(params=self.params, normalizer=self.normalizer, q_hidden=self.q_hidden,
                           look_ahead=tuple(map(tuple, self.look_ahead.tolist())),
                           decision_steps=self.decision_steps)


def selector_description(obs_size: int, look_ahead: np.ndarray, decision_steps: int,
                         q_hidden) -> dict:
    """What a selector file's Q-network reads and means: its observation (the experts' 235
    values and the look-ahead points), its decision period, its commands and widths."""
    return {"obs_size": obs_size, "look_ahead_points": np.asarray(look_ahead).tolist(),
            "decision_steps": decision_steps, "commands": list(TIERS),
            "q_hidden": list(q_hidden), "activation": "elu"}


def save_selector(path, net: dict, speeds, q_params, normalizer: Normalizer,
                  trained_over: list[dict], args_json: str, meta: dict) -> None:
    """The light file evaluation loads (about 1.2 MB at the default widths): the online Q-network,
    its observation normaliser, `net` (selector_description), the experts' speeds and the sha256
    of each expert file it was trained over, the training Args (JSON) and provenance `meta`."""
    write_blob(path, {
        "format": SELECTOR_FORMAT,
        "net": json.dumps(net),
        "speeds": [float(s) for s in speeds],
        "trained_over": json.dumps([{"speed": float(f["speed"]), "sha256": f["sha256"]}
                                    for f in trained_over]),
        "args": args_json,
        "meta": json.dumps(meta),
        "q_params": state_dict(q_params),
        "normalizer": state_dict(normalizer),
    })


def load_selector(path) -> Selector:
    """The selector of a selector.msgpack; refuses a corrupt file and any other kind of file (a
    training checkpoint too)."""
    payload = read_blob(path)
    if payload.get("format") != SELECTOR_FORMAT:
        raise _not_this_kind(path, payload, "a selector file", "selector.msgpack")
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
    return Selector(params=jax.tree.map(jnp.asarray, params),
                    normalizer=restore_normalizer(payload["normalizer"]), q_hidden=q_hidden,
                    look_ahead=look_ahead, decision_steps=int(net["decision_steps"]),
                    speeds=tuple(float(s) for s in payload["speeds"]),
                    trained_over=json.loads(payload["trained_over"]),
                    env_config=json.loads(payload["args"])["env"], meta=json.loads(payload["meta"]))


def checked_selector(path, speeds: tuple[float, ...], command: str) -> Selector:
    """The selector of `path`, refused unless it drives the experts of `speeds` (`command`: how
    to make a missing one)."""
    if not Path(path).is_file():
        raise CheckpointError(f"missing selector {path}: make it with `{command}`")
    sel = load_selector(path)
    if tuple(sel.speeds) != tuple(speeds):
        raise CheckpointError(f"{path} is a selector over the experts {list(sel.speeds)}, expected "
                              f"{list(speeds)}")
    return sel
