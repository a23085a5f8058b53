"""The Unitree Go1 in MuJoCo MJX (impl="jax") on the paper's terrains: pure, jittable, vmappable.

    env, params = make_env(EnvConfig(tier=2.5))
    state = jax.vmap(env.reset, (None, 0))(params, keys)          # one State per robot
    state = jax.vmap(env.step, (None, 0, 0))(params, state, actions)

Follows the paper (Zhang et al., Dual-Layer Reinforcement Learning for Quadruped Robot Locomotion
and Speed Control in Complex Environments, Appl. Sci. 14(19):8697, 2024, §2.4-3) on top of
legged_gym's definitions (Rudin et al., Learning to Walk in Minutes Using Massively Parallel Deep
Reinforcement Learning, CoRL 2021):
  - 50 Hz policy, PD control at 250 Hz (5 substeps of 0.004 s): tau = Kp (q* - q) - Kd qdot, clipped
    to the torque limits and a torque-speed curve, q* = q_default + action_scale * action; joint
    friction and armature in assets/go1.xml.
  - Domain randomisation per episode (`Dynamics`, EnvConfig.randomize): ground friction, trunk mass
    and centre of mass, link masses, Kp / Kd, motor strength, joint friction and armature, an
    action delay of up to one policy step, and pushes.
  - The 235-dim observation in legged_gym's layout and scales: 48 proprioceptive values, then the
    187-point height scan (17 x 11 points, 0.1 m, yaw-aligned), optional uniform noise.
  - Forward-speed command drawn per episode from the tier's Table 2 range, vy = 0, yaw rate from a
    heading controller that holds the spawn heading. `set_command` changes it from outside.
  - Every reward term of the paper's Table 1 with legged_gym's definitions and weights (times dt),
    and legged_gym's joint-position, joint-speed and torque limit terms, one function per term,
    each logged as `reward/<term>`.
  - A fall (a trunk sphere touches the terrain or the trunk flips; with feet-only collisions, the
    trunk within `fall_height` of the ground)
    terminates; the 10 s limit and leaving the map truncate. Auto-reset re-samples tile, heading
    and command.

Deviations from the paper are listed in docs/implementation.md.
The MJX model and the terrain arrays are an argument (`EnvParams`), not closed over, so a function
compiled once runs on every terrain seed of the same layout.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints a note when the optional Warp backend is absent
    from mujoco import mjx

import terrain as terrain_lib
from terrain import TerrainConfig

ASSET = Path(__file__).resolve().parent / "assets" / "go1.xml"
OBS_SIZE = 235
OBS_SCALES = {"lin_vel": 2.0, "ang_vel": 0.25, "dof_vel": 0.05, "height": 5.0}
"""legged_gym's observation scales (the noise scales in Go1Env.noise_vec are multiplied by them)."""
NUM_ACTIONS = 12
LEGS = ("FR", "FL", "RR", "RL")

# legged_gym height-scan grid in the base frame (yaw only): x -0.8..0.8, y -0.5..0.5 every 0.1 m,
# meshgrid(x, y, indexing="ij") flattened x-major: 17 x 11 = 187 points.
_SCAN_X = np.linspace(-0.8, 0.8, 17)
_SCAN_Y = np.linspace(-0.5, 0.5, 11)
SCAN_POINTS = np.stack(np.meshgrid(_SCAN_X, _SCAN_Y, indexing="ij"), -1).reshape(-1, 2)

# the robot's footprint, used to spawn it above the highest ground beneath it
_FOOTPRINT = np.array([[x, y] for x in (-0.3, 0.0, 0.3) for y in (-0.2, 0.0, 0.2)])


class EnvError(Exception):
    """Bad environment input; the message is one line that names the valid values (not a
    ValueError, for the same reason as terrain.TerrainError)."""


def check_ranges(obj, prefix: str = "--") -> None:
    """Refuse a config whose numeric fields (its own and those of the dataclasses nested in it)
    leave the ranges their classes declare in `RANGES`: one line naming the flag and its range,
    e.g. `--env.kp -1.0 must lie in [0, 1000]`. Every script runs it on its parsed Args."""
    message = terrain_lib.range_violation(obj, prefix)
    if message:
        raise EnvError(message)


@dataclass(frozen=True)
class RewardScales:
    """Weights of the paper's Table 1 (= legged_gym's defaults). Each term is also multiplied by dt."""

    tracking_lin_vel: float = 1.0
    """exp(-|v_cmd_xy - v_xy|^2 / sigma), body frame."""
    tracking_ang_vel: float = 0.5
    """exp(-(w_cmd_z - w_z)^2 / sigma)."""
    lin_vel_z: float = -2.0
    """v_z^2 (body frame)."""
    ang_vel_xy: float = -0.05
    """w_x^2 + w_y^2 (body frame)."""
    torques: float = -1e-5
    """sum tau^2 (N^2 m^2), torques of the last substep."""
    dof_acc: float = -2.5e-7
    """sum ((qdot_prev - qdot) / dt)^2, dt the policy step."""
    feet_air_time: float = 1.0
    """sum over feet touching down of (air time - 0.5 s); 0 when the command is below 0.1 m/s."""
    collision: float = -1.0
    """number of legs whose hip, thigh or calf (a sphere other than the foot) touches the terrain."""
    action_rate: float = -0.01
    """sum (a_prev - a)^2."""
    dof_pos_limits: float = -10.0
    """sum of how far (rad) joints are past their soft limits (legged_gym's A1/Go1 weight; the soft
    range is EnvConfig.soft_dof_pos_limit of Table 3's)."""
    dof_vel_limits: float = -1.0
    """sum of how far (rad/s, each clipped at 1) joint speeds are past soft_dof_vel_limit times the
    motors' speed limits (legged_gym's term; ours the weight)."""
    torque_limits: float = -0.05
    """sum of how far (N m) torques are past soft_torque_limit times the torque limits (legged_gym's
    term; ours the weight)."""

    RANGES: ClassVar[dict] = {name: (-1e3, 1e3) for name in (
        "tracking_lin_vel", "tracking_ang_vel", "lin_vel_z", "ang_vel_xy", "torques", "dof_acc",
        "feet_air_time", "collision", "action_rate", "dof_pos_limits", "dof_vel_limits",
        "torque_limits")}


TIER_REWARDS = {
    # The paper (§2.7) weighs stability for the slow experts and speed for the fast ones but does
    # not give its weights; ours (docs/implementation.md, "Per-tier rewards"): the base of Table 1
    # for 1.5, twice the body-rotation penalty for 0.5, a stronger pull on speed tracking for 2.5
    # and 3.5.
    0.5: RewardScales(ang_vel_xy=-0.1, collision=-2.0),
    1.5: RewardScales(),
    2.5: RewardScales(tracking_lin_vel=1.5),
    3.5: RewardScales(tracking_lin_vel=2.0, tracking_ang_vel=0.75),
}


# The experts' training recipe beyond the paper, keyed by tier (docs/implementation.md, "Training
# recipe"): the top of the handover starts (the selector hands a running robot to a slower
# expert, so the three slower ones learn to take over at speed). Each expert trains on its own
# Table 2 row, as in the paper (EnvConfig.terrain_tier picks another).
TIER_START_SPEED = {0.5: 3.5, 1.5: 3.5, 2.5: 3.5, 3.5: 0.0}


@dataclass(frozen=True)
class EnvConfig:
    """The Go1 environment. SI units: m, s, rad, N m."""

    tier: tyro.conf.Suppress[float] = 2.5
    """Speed tier (m/s): its Table 2 row gives the command range and the train terrain. Scripts set
    it (ppo_expert.py from --speed), so it is not a command-line flag."""
    terrain: TerrainConfig = field(default_factory=lambda: TerrainConfig(layout="train"))
    """The map. terrain.layout 'train' builds the tier's training grid (terrain.tier is set to
    `terrain_tier`, by default `tier`); 'eval' the paper's 7x7 mixed grid; 'flat' a flat grid."""
    terrain_tier: Optional[float] = None
    """Train layout: the tier whose Table 2 row builds the training ground; None = the tier's own
    row, as in the paper (2.5 for the 3.5 m/s expert is the 'hard-ground' recipe, on harder ground
    than its own, nearly flat row)."""
    contacts: Literal["legs", "legs_shins", "feet"] = "legs"
    """Geoms that touch the terrain: 'legs' = feet, knees, thighs, hips and 4 trunk spheres (20
    spheres); 'legs_shins' adds a mid-calf sphere per leg (24); 'feet' = the 4 feet only (a fall is
    then seen from the trunk's height and tilt alone)."""
    kp: float = 20.0
    """PD stiffness (N m / rad), legged_gym's Go1 value."""
    kd: float = 0.5
    """PD damping (N m s / rad); it also stands for the joints' viscous damping (none in go1.xml)."""
    motor_speed_limits: tuple[float, float, float] = (30.1, 30.1, 20.06)
    """Joint speed (rad/s) at which the hip / thigh / knee motors give no more torque in the
    direction of motion (the Unitree Go1 URDF's velocity limits)."""
    full_torque_speed: float = 0.5
    """Torque-speed curve: the full torque up to this fraction of the speed limit, then falling
    linearly to 0 at the limit (a motor's back-EMF line); braking torque is never reduced."""
    soft_dof_pos_limit: float = 0.9
    """Share of Table 3's joint ranges (about their middle) inside which dof_pos_limits is 0
    (legged_gym's A1 / Go1 value)."""
    soft_dof_vel_limit: float = 0.9
    """Share of motor_speed_limits above which dof_vel_limits penalises."""
    soft_torque_limit: float = 0.9
    """Share of the torque limits above which torque_limits penalises."""
    randomize: Literal["off", "uniform", "edges"] = "uniform"
    """Domain randomisation: 'uniform' draws every episode's dynamics from the ranges below (and
    pushes the robot); 'off' is the nominal robot (evaluation); 'edges' fixes every range at its
    harder end, with the pushes at full strength (a worst-case check)."""
    edges_share: float = 0.0
    """'uniform' only: the share of episodes whose robot and ground are instead those of 'edges'
    (every range at its harder end; the pushes stay random), so that training meets the corner of
    the ranges that a uniform draw almost never reaches; 0 = every episode uniform."""
    ground_friction: tuple[float, float] = (0.4, 1.25)
    """Friction coefficient of feet on the ground (nominal 1.0)."""
    trunk_added_mass: tuple[float, float] = (-1.0, 2.0)
    """kg added to the trunk's 5.204 kg (a payload or a battery)."""
    trunk_com_offset: float = 0.05
    """Trunk centre-of-mass shift, uniform within +-this on each axis (m)."""
    link_mass_scale: tuple[float, float] = (0.9, 1.1)
    """Factor on each leg link's mass and inertia."""
    kp_scale: tuple[float, float] = (0.9, 1.1)
    """Factor on Kp."""
    kd_scale: tuple[float, float] = (0.9, 1.1)
    """Factor on Kd."""
    motor_strength: tuple[float, float] = (0.9, 1.1)
    """Factor on each motor's torque (and torque limit)."""
    joint_friction_scale: tuple[float, float] = (0.8, 1.2)
    """Factor on go1.xml's joint friction loss."""
    armature_scale: tuple[float, float] = (0.9, 1.1)
    """Factor on go1.xml's armature."""
    action_delay: tuple[float, float] = (0.0, 0.02)
    """Delay (s) between a policy step and its new PD targets reaching the motors, at most one
    policy step (the substeps before it keep the last step's targets)."""
    push_interval_s: float = 5.0
    """Every push_interval_s of an episode the trunk's horizontal velocity gets a kick."""
    push_speed: float = 1.0
    """Largest kick (m/s) per horizontal axis, uniform within +-push_speed (legged_gym: 1 m/s)."""
    action_scale: float = 0.25
    """q* = q_default + action_scale * action (rad per unit action)."""
    clip_actions: float = 100.0
    """Actions are clipped to +-clip_actions (legged_gym)."""
    ctrl_dt: float = 0.02
    """Policy period (s): 50 Hz."""
    sim_dt: float = 0.004
    """Physics and PD period (s): 250 Hz."""
    episode_length_s: float = 10.0
    """Episode time limit (s); reaching it truncates."""
    command_range: Optional[tuple[float, float]] = None
    """Forward-speed command range (m/s); None = the tier's Table 2 'random speed command'."""
    tier_speed_fraction: float = 0.25
    """Fraction of episodes commanded exactly the tier speed (or the curriculum's current top, if
    lower): ours, so that the fast experts see their own speed often; 0 = a plain uniform draw."""
    command_curriculum: bool = True
    """Start the command range at [max(low, -1), min(high, curriculum_start)] and let the trainer
    widen its top by 0.5 m/s whenever the robots track well (legged_gym's command curriculum):
    with sigma 0.25, a robot commanded 3 m/s from rest sees no tracking gradient."""
    curriculum_start: float = 1.0
    """Initial top of the command range under the command curriculum (m/s)."""
    min_command: float = 0.2
    """Commands with |vx| below this are set to 0 (legged_gym)."""
    heading_gain: float = 0.5
    """Yaw-rate command = clip(heading_gain * wrap(heading - yaw), +-max_yaw_rate) (legged_gym)."""
    max_yaw_rate: float = 1.0
    """(rad/s)."""
    random_heading: bool = True
    """Spawn with a uniform random heading; False = facing +x."""
    spawn_jitter: float = 0.2
    """Spawn point uniform within +-spawn_jitter of the tile centre (m)."""
    spawn_height: float = 0.34
    """Trunk height above the highest ground under the robot at spawn (m)."""
    fall_height: float = 0.12
    """contacts='feet' only (no trunk spheres to touch the ground): a trunk origin closer than this
    to the ground under it counts as a fall (m). The other collision sets ignore it: over a 0.15 m
    cuboid a walking trunk is only 0.12 m above the ground beneath it."""
    tracking_sigma: float = 0.25
    """sigma of the tracking rewards (legged_gym)."""
    air_time_target: float = 0.5
    """Air time (s) at which feet_air_time pays zero (legged_gym)."""
    only_positive_rewards: bool = True
    """Clip the summed step reward at 0 from below (legged_gym)."""
    rewards: tyro.conf.Suppress[Optional[RewardScales]] = None
    """Reward weights; None = the tier's weights (TIER_REWARDS). Set in code, not a flag."""
    noise_level: float = 1.0
    """Scale of legged_gym's uniform observation noise; 0 disables it. With noise_level_min, the top
    of each episode's draw."""
    noise_level_min: Optional[float] = None
    """If set, each episode draws its own noise scale uniformly from [noise_level_min, noise_level]
    (a selector that meets every level from exact observations up, docs/implementation.md);
    None = every episode at noise_level."""
    curriculum: bool = True
    """Train layout only: move a robot one difficulty level up after a well-tracked episode and one
    down after a fall or a poor one (legged_gym's terrain curriculum)."""
    max_init_level: int = 2
    """Train layout: initial levels are drawn from 0..max_init_level."""
    start_speed_max: Optional[float] = None
    """Handover starts: a `start_speed_fraction` share of the episodes that `reset` and the
    auto-reset begin have the trunk already moving forward, at U(0, start_speed_max) m/s along its
    heading, as when the selector hands a running robot to a slower expert. 0 = every episode
    starts at rest (legged_gym); None = the tier's recipe (TIER_START_SPEED: 3.5 m/s for the 0.5,
    1.5 and 2.5 m/s experts, 0 for 3.5). Episodes placed with `reset_to` (evaluation) take their
    speed as an argument (default: at rest)."""
    start_speed_fraction: float = 0.5
    """Share of the episodes that get a handover start when start_speed_max > 0."""
    auto_reset: bool = True
    """Reset a robot inside `step` when its episode ends. evaluate.py and the selector turn it off
    and reset on their own schedule."""

    RANGES: ClassVar[dict] = dict(
        tier=(0.5, 3.5), terrain_tier=(0.5, 3.5), kp=(0.0, 1000.0), kd=(0.0, 100.0),
        action_scale=(0.0, 10.0), clip_actions=(0.0, 1000.0), ctrl_dt=(0.001, 1.0),
        sim_dt=(0.0001, 0.1), episode_length_s=(0.02, 3600.0), command_range=(-5.0, 5.0),
        tier_speed_fraction=(0.0, 1.0), curriculum_start=(0.0, 5.0), min_command=(0.0, 5.0),
        heading_gain=(0.0, 10.0), max_yaw_rate=(0.0, 10.0), spawn_jitter=(0.0, 4.0),
        spawn_height=(0.05, 2.0), fall_height=(0.0, 1.0), tracking_sigma=(0.001, 10.0),
        air_time_target=(0.0, 5.0), noise_level=(0.0, 10.0), noise_level_min=(0.0, 10.0),
        max_init_level=(0, 19), start_speed_max=(0.0, 5.0), start_speed_fraction=(0.0, 1.0),
        motor_speed_limits=(0.1, 1000.0), full_torque_speed=(0.0, 0.99),
        soft_dof_pos_limit=(0.1, 1.0), soft_dof_vel_limit=(0.1, 1.0), soft_torque_limit=(0.1, 1.0),
        ground_friction=(0.01, 5.0), trunk_added_mass=(-4.0, 20.0), trunk_com_offset=(0.0, 0.2),
        link_mass_scale=(0.1, 10.0), kp_scale=(0.1, 10.0), kd_scale=(0.0, 10.0),
        motor_strength=(0.1, 10.0), joint_friction_scale=(0.0, 10.0), armature_scale=(0.0, 10.0),
        action_delay=(0.0, 3600.0), edges_share=(0.0, 1.0), push_interval_s=(0.02, 3600.0),
        push_speed=(0.0, 5.0))

    def __post_init__(self):
        if terrain_lib.range_violation(self) is None:  # else check_ranges refuses it by its flag
            self._check_consistent()
        try:
            ground = terrain_lib.tier_row(self.ground_tier).speed
        except terrain_lib.TerrainError as e:
            raise EnvError(f"terrain_tier: {e}") from None
        if self.terrain.layout == "train" and self.terrain.tier != ground:
            object.__setattr__(self, "terrain", dataclasses.replace(self.terrain, tier=ground))

    def _check_consistent(self) -> None:
        lo, hi = self.commands
        if lo > hi:
            raise EnvError(f"command_range ({lo}, {hi}): low must not exceed high")
        n = self.ctrl_dt / self.sim_dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise EnvError(f"ctrl_dt {self.ctrl_dt} s must be a whole multiple of sim_dt {self.sim_dt} s")
        if self.max_steps < 1:
            raise EnvError(f"episode_length_s {self.episode_length_s} s is shorter than one policy "
                           f"step ({self.ctrl_dt} s)")
        if self.noise_level_min is not None and self.noise_level_min > self.noise_level:
            raise EnvError(f"noise_level_min {self.noise_level_min} must not exceed noise_level "
                           f"{self.noise_level}")
        for name in RANDOMIZED_RANGES:
            lo, hi = getattr(self, name)
            if lo > hi:
                raise EnvError(f"{name} ({lo}, {hi}): low must not exceed high")
        if self.action_delay[1] > self.ctrl_dt + 1e-9:
            raise EnvError(f"action_delay {self.action_delay[1]} s must lie in [0, {self.ctrl_dt}] "
                           "(at most one policy step)")

    @property
    def ground_tier(self) -> float:
        """The tier whose Table 2 row builds the train layout's ground."""
        return self.tier if self.terrain_tier is None else self.terrain_tier

    @property
    def start_speed_top(self) -> float:
        """The top of the handover starts' speeds (m/s); 0 = every episode from rest."""
        if self.start_speed_max is not None:
            return self.start_speed_max
        return TIER_START_SPEED.get(self.tier, 0.0)

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_length_s / self.ctrl_dt))

    @property
    def commands(self) -> tuple[float, float]:
        return self.command_range if self.command_range is not None else terrain_lib.tier_row(self.tier).command_range

    @property
    def reward_scales(self) -> RewardScales:
        return self.rewards if self.rewards is not None else TIER_REWARDS[terrain_lib.tier_row(self.tier).speed]


@struct.dataclass
class EnvParams:
    """Arrays the jitted functions take as an argument: the MJX model and the map."""

    model: mjx.Model
    data0: mjx.Data  # a template Data; reset writes qpos/qvel into it
    heights: jax.Array  # [nx, ny] terrain heights (m)
    origin: jax.Array  # [2] world xy of heights[0, 0]
    bounds: jax.Array  # [4] xmin, xmax, ymin, ymax a robot may reach before it is truncated
    tile_centers: jax.Array  # [tx, ty, 2]
    tile_types: jax.Array  # [tx, ty] index into terrain.TERRAIN_TYPES
    command_range: jax.Array  # [2] forward-speed command range new episodes draw from (m/s)


RANDOMIZED_RANGES = ("ground_friction", "trunk_added_mass", "link_mass_scale", "kp_scale",
                     "kd_scale", "motor_strength", "joint_friction_scale", "armature_scale",
                     "action_delay")


@struct.dataclass
class Dynamics:
    """One episode's robot and ground (EnvConfig.randomize), an argument of the compiled step."""

    friction: jax.Array  # [] feet-ground friction coefficient
    trunk_mass: jax.Array  # [] kg added to the trunk
    trunk_com: jax.Array  # [3] m added to the trunk's centre of mass
    link_scale: jax.Array  # [12] factor on the mass and inertia of the hip, thigh, calf bodies
    kp: jax.Array  # [] factor on Kp
    kd: jax.Array  # [] factor on Kd
    strength: jax.Array  # [12] factor on each motor's torque
    joint_friction: jax.Array  # [] factor on the joints' friction loss
    armature: jax.Array  # [] factor on the joints' armature
    delay: jax.Array  # [] int: substeps of a policy step that still use the last step's targets
    push: jax.Array  # [] bool: pushes on
    edges: jax.Array  # [] bool: the 'edges' robot (randomize 'edges', or drawn by edges_share)


@struct.dataclass
class State:
    """One robot. Batch it with vmap."""

    data: mjx.Data
    obs: jax.Array  # [235] observation for the next action (after an auto-reset: the new episode's)
    final_obs: jax.Array  # [235] observation at the end of this step, before any reset
    reward: jax.Array  # [] reward of the last step
    terminated: jax.Array  # [] bool: the last step ended in a fall
    truncated: jax.Array  # [] bool: the last step hit the time limit or left the map (and no fall)
    command: jax.Array  # [3] vx (m/s), vy (m/s), yaw rate (rad/s)
    heading: jax.Array  # [] heading the robot is asked to hold (rad)
    last_action: jax.Array  # [12]
    last_dof_vel: jax.Array  # [12]
    feet_air_time: jax.Array  # [4] s
    last_contact: jax.Array  # [4] bool
    torques: jax.Array  # [12] torques of the last substep (N m)
    step_count: jax.Array  # [] int: policy steps in this episode
    tile: jax.Array  # [2] int: spawn tile (in the train layout tile[0] is the difficulty level)
    spawn_xy: jax.Array  # [2]
    ep_return: jax.Array  # [] return of the episode so far
    noise_level: jax.Array  # [] this episode's observation-noise scale (EnvConfig.noise_level_min)
    dynamics: Dynamics  # this episode's randomised robot and ground
    key: jax.Array
    metrics: dict  # reward/<term> (weighted, times dt) and episode statistics, see `step`


# ----------------------------------------------------------------------------------------------
# Small maths
# ----------------------------------------------------------------------------------------------

def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix of a unit quaternion (w, x, y, z); columns are the body axes in world."""
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw_of(q: jax.Array) -> jax.Array:
    w, x, y, z = q
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a: jax.Array) -> jax.Array:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


# ----------------------------------------------------------------------------------------------
# Reward terms: unscaled values, one function each (legged_gym `_reward_*`)
# ----------------------------------------------------------------------------------------------

def reward_tracking_lin_vel(command, lin_vel, sigma):
    return jnp.exp(-jnp.sum(jnp.square(command[:2] - lin_vel[:2])) / sigma)


def reward_tracking_ang_vel(command, ang_vel, sigma):
    return jnp.exp(-jnp.square(command[2] - ang_vel[2]) / sigma)


def reward_lin_vel_z(lin_vel):
    return jnp.square(lin_vel[2])


def reward_ang_vel_xy(ang_vel):
    return jnp.sum(jnp.square(ang_vel[:2]))


def reward_torques(torques):
    return jnp.sum(jnp.square(torques))


def reward_dof_acc(last_dof_vel, dof_vel, dt):
    return jnp.sum(jnp.square((last_dof_vel - dof_vel) / dt))


def reward_feet_air_time(air_time, first_contact, command, target):
    """air_time: time in the air including this step; first_contact: feet touching down now."""
    rew = jnp.sum((air_time - target) * first_contact)
    return rew * (jnp.linalg.norm(command[:2]) > 0.1)


def reward_collision(leg_contact):
    return jnp.sum(leg_contact.astype(jnp.float32))


def reward_action_rate(last_action, action):
    return jnp.sum(jnp.square(last_action - action))


def reward_dof_pos_limits(dof_pos, soft_lower, soft_upper):
    return jnp.sum(jnp.maximum(soft_lower - dof_pos, 0.0) + jnp.maximum(dof_pos - soft_upper, 0.0))


def reward_dof_vel_limits(dof_vel, soft_limit):
    return jnp.sum(jnp.clip(jnp.abs(dof_vel) - soft_limit, 0.0, 1.0))


def reward_torque_limits(torques, soft_limit):
    return jnp.sum(jnp.maximum(jnp.abs(torques) - soft_limit, 0.0))


REWARD_TERMS = tuple(f.name for f in dataclasses.fields(RewardScales))


EPISODE_METRICS = ("episode/done", "episode/return", "episode/length", "episode/fell", "episode/level",
                   "episode/edges", "speed/forward", "speed/command")


def zero_metrics(shape) -> dict:
    """The State.metrics dict (reward/<term> and episode statistics), zeros of `shape`."""
    return {k: jnp.zeros(shape) for k in [f"reward/{t}" for t in REWARD_TERMS] + list(EPISODE_METRICS)}


def update_air_time(air_time, last_contact, contact, dt):
    """legged_gym's foot contact filter: returns (air time incl. this step, first contact, new air
    time, filtered contact). A foot is in contact if it touches now or touched last step."""
    contact_filt = contact | last_contact
    first_contact = (air_time > 0.0) & contact_filt
    air_time = air_time + dt
    return air_time, first_contact, air_time * ~contact_filt, contact


# ----------------------------------------------------------------------------------------------
# The environment
# ----------------------------------------------------------------------------------------------

class Go1Env:
    """Static description of the env (config, ids, constants); all arrays come in `EnvParams`."""

    def __init__(self, cfg: EnvConfig, terrain: terrain_lib.Terrain):
        check_ranges(cfg, prefix="")
        self.cfg = cfg
        self.terrain_shape = terrain.heights.shape
        self.tiles_shape = terrain.tile_types.shape
        self.scale = float(terrain.scale)
        self.mj_model = build_mj_model(cfg, terrain)
        m = self.mj_model
        self.trunk_body = m.body("trunk").id
        self.foot_geoms = np.array([m.geom(f"{leg}_foot").id for leg in LEGS])
        self.trunk_geoms = np.array([m.geom(n).id for n in ("trunk_fl", "trunk_fr", "trunk_rl", "trunk_rr")])
        # per leg: the spheres whose touch the collision term counts (hip, thigh, knee, shin)
        self.penalised_geoms = np.array([[m.geom(f"{leg}_{part}").id for part in PENALISED]
                                         for leg in LEGS])
        self.default_pose = np.array(m.key("home").qpos[7:], dtype=np.float32)
        self.torque_limit = np.array(m.actuator_ctrlrange[:, 1], dtype=np.float32)
        self.speed_limit = np.tile(np.asarray(cfg.motor_speed_limits, np.float32), 4)
        self.lower_limit = np.array(m.jnt_range[1:, 0], dtype=np.float32)
        self.upper_limit = np.array(m.jnt_range[1:, 1], dtype=np.float32)
        mid, half = (self.upper_limit + self.lower_limit) / 2, (self.upper_limit - self.lower_limit) / 2
        self.soft_lower = mid - cfg.soft_dof_pos_limit * half
        self.soft_upper = mid + cfg.soft_dof_pos_limit * half
        # what Dynamics changes in the model: the feet's and the ground's friction (MuJoCo takes
        # the larger of a pair's two), the trunk's mass and centre of mass, the leg links' masses
        # and inertias, the joints' friction loss and armature
        ground = np.flatnonzero(m.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD)
        self.friction_geoms = np.concatenate([self.foot_geoms, ground])
        self.leg_bodies = np.array([m.body(f"{leg}_{part}").id for leg in LEGS
                                    for part in ("hip", "thigh", "calf")])
        s = cfg.reward_scales
        self.reward_weights = {name: getattr(s, name) * cfg.ctrl_dt for name in REWARD_TERMS}
        # legged_gym noise scales, already multiplied by the observation scales; each episode
        # multiplies them by its State.noise_level
        self.noise_vec = np.concatenate([
            np.full(3, 0.1 * 2.0), np.full(3, 0.2 * 0.25), np.full(3, 0.05), np.zeros(3),
            np.full(12, 0.01), np.full(12, 1.5 * 0.05), np.zeros(12), np.full(187, 0.1 * 5.0),
        ]).astype(np.float32)
        self.obs_scales = OBS_SCALES
        self.command_scale = np.array([2.0, 2.0, 0.25], dtype=np.float32)

    # -- dynamics -----------------------------------------------------------------------------
    def nominal_dynamics(self) -> Dynamics:
        """The robot of go1.xml on ground of friction 1, no delay, no pushes."""
        one = jnp.ones(())
        return Dynamics(friction=one, trunk_mass=jnp.zeros(()), trunk_com=jnp.zeros(3),
                        link_scale=jnp.ones(12), kp=one, kd=one, strength=jnp.ones(12),
                        joint_friction=one, armature=one, delay=jnp.zeros((), jnp.int32),
                        push=jnp.zeros((), bool), edges=jnp.zeros((), bool))

    def edges_dynamics(self) -> Dynamics:
        """The 'edges' robot: every range at its harder end (pushes on; at full strength in the
        'edges' mode)."""
        cfg = self.cfg
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return Dynamics(
            friction=f32(cfg.ground_friction[0]), trunk_mass=f32(cfg.trunk_added_mass[1]),
            trunk_com=jnp.zeros(3), link_scale=jnp.full(12, cfg.link_mass_scale[1]),
            kp=f32(cfg.kp_scale[0]), kd=f32(cfg.kd_scale[0]),
            strength=jnp.full(12, cfg.motor_strength[0]),
            joint_friction=f32(cfg.joint_friction_scale[1]), armature=f32(cfg.armature_scale[1]),
            delay=jnp.asarray(int(round(cfg.action_delay[1] / cfg.sim_dt)), jnp.int32),
            push=jnp.asarray(cfg.push_speed > 0), edges=jnp.ones((), bool))

    def sample_dynamics(self, key) -> Dynamics:
        """One episode's Dynamics under cfg.randomize ('edges': each range's harder end; 'uniform':
        a uniform draw, or with probability cfg.edges_share the 'edges' robot)."""
        cfg = self.cfg
        if cfg.randomize == "off":
            return self.nominal_dynamics()
        if cfg.randomize == "edges":
            return self.edges_dynamics()
        n = cfg.n_substeps
        k = jax.random.split(key, 10)
        u = lambda i, r, shape=(): jax.random.uniform(k[i], shape, minval=r[0], maxval=r[1])  # noqa: E731
        lo, hi = (int(round(t / cfg.sim_dt)) for t in cfg.action_delay)
        dyn = Dynamics(
            friction=u(0, cfg.ground_friction), trunk_mass=u(1, cfg.trunk_added_mass),
            trunk_com=u(2, (-cfg.trunk_com_offset, cfg.trunk_com_offset), (3,)),
            link_scale=u(3, cfg.link_mass_scale, (12,)), kp=u(4, cfg.kp_scale), kd=u(5, cfg.kd_scale),
            strength=u(6, cfg.motor_strength, (12,)), joint_friction=u(7, cfg.joint_friction_scale),
            armature=u(8, cfg.armature_scale),
            delay=jax.random.randint(k[9], (), lo, min(hi, n) + 1), push=jnp.asarray(cfg.push_speed > 0),
            edges=jnp.zeros((), bool))
        if cfg.edges_share == 0:
            return dyn
        at_edges = jax.random.uniform(jax.random.fold_in(key, 10)) < cfg.edges_share
        return jax.tree.map(lambda e, d: jnp.where(at_edges, e, d), self.edges_dynamics(), dyn)

    def episode_model(self, model: mjx.Model, dyn: Dynamics) -> mjx.Model:
        """The MJX model with one episode's Dynamics written in (inside the compiled step)."""
        t, legs = self.trunk_body, jnp.asarray(self.leg_bodies)
        friction = model.geom_friction.at[jnp.asarray(self.friction_geoms), 0].set(dyn.friction)
        mass = model.body_mass.at[t].add(dyn.trunk_mass)
        mass = mass.at[legs].multiply(dyn.link_scale)
        inertia = model.body_inertia.at[legs].multiply(dyn.link_scale[:, None])
        ipos = model.body_ipos.at[t].add(dyn.trunk_com)
        return model.replace(geom_friction=friction, body_mass=mass, body_inertia=inertia,
                             body_ipos=ipos, dof_frictionloss=model.dof_frictionloss * dyn.joint_friction,
                             dof_armature=model.dof_armature * dyn.armature)

    # -- params -------------------------------------------------------------------------------
    def mj_model_for(self, terrain: terrain_lib.Terrain) -> mujoco.MjModel:
        """A copy of the env's MuJoCo model with `terrain`'s heights (the env's own model, of the map
        it was built with, is left alone)."""
        m = copy.copy(self.mj_model)
        terrain_lib.write_heights(m, terrain)
        return m

    def make_params(self, terrain: terrain_lib.Terrain) -> EnvParams:
        """EnvParams for a map of this env's layout (any seed): same shapes, same compiled code."""
        if terrain.heights.shape != self.terrain_shape or terrain.tile_types.shape != self.tiles_shape:
            raise EnvError(f"terrain of {terrain.heights.shape} vertices / {terrain.tile_types.shape} "
                           f"tiles does not fit this env's {self.terrain_shape} / {self.tiles_shape}")
        m = self.mj_model_for(terrain)
        device = jax.local_devices()[0]  # in a multi-process run jax.devices()[0] may be another process's
        model = mjx.put_model(m, impl="jax", device=device)
        xmin, xmax, ymin, ymax = terrain.extent
        margin = 1.0
        return EnvParams(
            model=model,
            data0=mjx.make_data(model, impl="jax", device=device),
            heights=jnp.asarray(terrain.heights),
            origin=jnp.asarray(terrain.origin, dtype=jnp.float32),
            bounds=jnp.array([xmin + margin, xmax - margin, ymin + margin, ymax - margin], jnp.float32),
            tile_centers=jnp.asarray(terrain.tile_centers),
            tile_types=jnp.asarray(terrain.tile_types),
            command_range=jnp.asarray(self.initial_command_range(), jnp.float32),
        )

    def initial_command_range(self) -> tuple[float, float]:
        lo, hi = self.cfg.commands
        if self.cfg.command_curriculum:
            return max(lo, -1.0), min(hi, self.cfg.curriculum_start)
        return lo, hi

    # -- observation --------------------------------------------------------------------------
    def terrain_height(self, params: EnvParams, xy: jax.Array) -> jax.Array:
        return terrain_lib.height_at(params.heights, params.origin, self.scale, xy)

    def tile_type_under(self, params: EnvParams, xy: jax.Array) -> jax.Array:
        """Terrain type index (terrain.TERRAIN_TYPES) of the tile under xy [..., 2]; the flat
        border around the grid counts as flat."""
        i, j, inside = terrain_lib.tile_of(xy, self.cfg.terrain.tile_size, self.tiles_shape)
        return jnp.where(inside, params.tile_types[i, j], terrain_lib.FLAT)

    def height_scan(self, params: EnvParams, qpos: jax.Array, points=SCAN_POINTS) -> jax.Array:
        """legged_gym's scan: clip(base_z - 0.5 - h, -1, 1) at yaw-aligned points [P, 2] of the
        trunk's frame (default: the experts' 187), [P]."""
        yaw = yaw_of(qpos[3:7])
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        pts = jnp.asarray(points, jnp.float32)
        world = qpos[:2] + jnp.stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]], -1)
        h = self.terrain_height(params, world)
        return jnp.clip(qpos[2] - 0.5 - h, -1.0, 1.0)

    def observe(self, params, qpos, qvel, command, last_action, key, noise_level) -> jax.Array:
        """The 235-dim observation of legged_gym (§1a of the fact sheet) with its uniform noise
        times noise_level (a [] scale), [235]."""
        rot = quat_to_mat(qpos[3:7])
        lin_vel = rot.T @ qvel[:3]  # free joint: linear velocity in world frame
        ang_vel = qvel[3:6]  # free joint: angular velocity in the body frame
        gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])
        sc = self.obs_scales
        obs = jnp.concatenate([
            lin_vel * sc["lin_vel"],  # [0:3]
            ang_vel * sc["ang_vel"],  # [3:6]
            gravity,  # [6:9]
            command * self.command_scale,  # [9:12]
            qpos[7:] - self.default_pose,  # [12:24]
            qvel[6:] * sc["dof_vel"],  # [24:36]
            last_action,  # [36:48]
            self.height_scan(params, qpos) * sc["height"],  # [48:235]
        ])
        noise = jax.random.uniform(key, obs.shape, minval=-1.0, maxval=1.0) * (self.noise_vec * noise_level)
        return jnp.clip(obs + noise, -100.0, 100.0)

    # -- commands -----------------------------------------------------------------------------
    def check_command(self, vx: float) -> float:
        """Validate a forward-speed command set from outside (host side, before jit)."""
        lo, hi = self.cfg.commands
        if not lo - 1e-6 <= float(vx) <= hi + 1e-6:
            raise EnvError(f"command {vx} m/s is outside tier {self.cfg.tier}'s range [{lo}, {hi}] m/s")
        return float(vx)

    def heading_command(self, heading, qpos):
        err = wrap_angle(heading - yaw_of(qpos[3:7]))
        return jnp.clip(self.cfg.heading_gain * err, -self.cfg.max_yaw_rate, self.cfg.max_yaw_rate)

    def set_command(self, state: State, vx: jax.Array, where=True) -> State:
        """Set the forward-speed command (m/s) of a running episode where `where` (a [] bool);
        the observation follows. Only the command and the observation change, so a masked set
        costs two selects, not one over the whole state.

        Inside jit the value is not range-checked (use `check_command` on the host)."""
        command = state.command.at[0].set(vx)
        obs = state.obs.at[9].set(vx * self.command_scale[0])
        return state.replace(command=jnp.where(where, command, state.command),
                             obs=jnp.where(where, obs, state.obs))

    def sample_command(self, params: EnvParams, key) -> jax.Array:
        lo, hi = params.command_range[0], params.command_range[1]
        k1, k2 = jax.random.split(key)
        vx = jax.random.uniform(k1, minval=lo, maxval=hi)
        top = jnp.minimum(self.cfg.tier, hi)
        vx = jnp.where(jax.random.uniform(k2) < self.cfg.tier_speed_fraction, top, vx)
        return jnp.where(jnp.abs(vx) < self.cfg.min_command, 0.0, vx)

    # -- reset --------------------------------------------------------------------------------
    def sample_start(self, params: EnvParams, key) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """A random spawn tile (int [2]), heading (rad), forward command (m/s) and initial forward
        trunk speed (m/s; `start_speed`) for an episode: the arguments of `reset_to`.

        Train layout: the level (tile[0]) is drawn from 0..max_init_level; other layouts: any tile."""
        k_tile, k_level, k_yaw, k_cmd = jax.random.split(key, 4)
        tx, ty = self.tiles_shape
        if self.cfg.terrain.layout == "train":
            level = jax.random.randint(k_level, (), 0, min(self.cfg.max_init_level, tx - 1) + 1)
            tile = jnp.array([level, jax.random.randint(k_tile, (), 0, ty)])
        else:
            index = jax.random.randint(k_tile, (), 0, tx * ty)
            tile = jnp.array([index // ty, index % ty])
        if self.cfg.random_heading:
            yaw = jax.random.uniform(k_yaw, minval=-jnp.pi, maxval=jnp.pi)
        else:
            yaw = jnp.zeros(())
        return tile, yaw, self.sample_command(params, k_cmd), self.start_speed(key)

    def start_speed(self, key) -> jax.Array:
        """The trunk's initial forward speed (m/s) of a fresh episode, 0 or a handover start, from
        `sample_start`'s key: folded in, not split, so that the other draws stay those of a run
        without handover starts."""
        if self.cfg.start_speed_top <= 0:
            return jnp.zeros(())
        k_on, k_v = jax.random.split(jax.random.fold_in(key, 1))
        v0 = jax.random.uniform(k_v, maxval=self.cfg.start_speed_top)
        return jnp.where(jax.random.uniform(k_on) < self.cfg.start_speed_fraction, v0, 0.0)

    def reset(self, params: EnvParams, key: jax.Array) -> State:
        """A fresh episode from `sample_start`."""
        key, k_start = jax.random.split(key)
        return self.reset_to(params, key, *self.sample_start(params, k_start))

    def reset_at_level(self, params: EnvParams, key: jax.Array, level: jax.Array) -> State:
        """Train layout: a fresh episode like `reset`, on a terrain level of our choice (a [] int).
        A resume without the robots' states uses it to put each robot back at its saved level."""
        key, k_start = jax.random.split(key)
        tile, yaw, vx, v0 = self.sample_start(params, k_start)
        level = jnp.clip(level, 0, self.tiles_shape[0] - 1)
        return self.reset_to(params, key, tile.at[0].set(level), yaw, vx, v0)

    def reset_to(self, params: EnvParams, key, tile, yaw, vx, v0=0.0) -> State:
        """A fresh episode at a given tile (int [2]), heading (rad) and forward command (m/s), the
        trunk moving forward at v0 m/s (default: at rest)."""
        key, k_xy, k_obs = jax.random.split(key, 3)
        jitter = jax.random.uniform(k_xy, (2,), minval=-1.0, maxval=1.0) * self.cfg.spawn_jitter
        xy = params.tile_centers[tile[0], tile[1]] + jitter
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        fp = jnp.asarray(_FOOTPRINT, jnp.float32)
        under = xy + jnp.stack([c * fp[:, 0] - s * fp[:, 1], s * fp[:, 0] + c * fp[:, 1]], -1)
        z = jnp.max(self.terrain_height(params, under)) + self.cfg.spawn_height
        qpos = jnp.concatenate([xy, z[None], yaw_quat(yaw), jnp.asarray(self.default_pose)])
        qvel = jnp.zeros(params.model.nv).at[:2].set(v0 * jnp.stack([c, s]))  # world-frame linear velocity
        data = params.data0.replace(qpos=qpos, qvel=qvel, ctrl=jnp.zeros(params.model.nu),
                                    qacc_warmstart=jnp.zeros(params.model.nv), time=jnp.zeros(()))
        command = jnp.array([vx, 0.0, 0.0])
        command = command.at[2].set(self.heading_command(yaw, qpos))
        zeros12 = jnp.zeros(NUM_ACTIONS)
        # folded in, not split, so that the other draws do not depend on the noise range
        lo = self.cfg.noise_level if self.cfg.noise_level_min is None else self.cfg.noise_level_min
        noise_level = jax.random.uniform(jax.random.fold_in(key, 2), minval=lo, maxval=self.cfg.noise_level)
        dynamics = self.sample_dynamics(jax.random.fold_in(key, 3))
        obs = self.observe(params, qpos, qvel, command, zeros12, k_obs, noise_level)
        metrics = zero_metrics(())
        return State(
            data=data, obs=obs, final_obs=obs, reward=jnp.zeros(()),
            terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
            command=command, heading=jnp.asarray(yaw, jnp.float32), last_action=zeros12,
            last_dof_vel=zeros12, feet_air_time=jnp.zeros(4), last_contact=jnp.zeros(4, bool),
            torques=zeros12, step_count=jnp.zeros((), jnp.int32), tile=tile.astype(jnp.int32),
            spawn_xy=xy, ep_return=jnp.zeros(()), noise_level=noise_level, dynamics=dynamics,
            key=key, metrics=metrics,
        )

    def reset_where(self, params: EnvParams, state: State, mask: jax.Array) -> State:
        """Reset the episode if mask (a [] bool); the train layout's curriculum moves the level."""
        key, k_start, k_new, k_level = jax.random.split(state.key, 4)
        tile, yaw, vx, v0 = self.sample_start(params, k_start)
        if self.cfg.terrain.layout == "train" and self.cfg.curriculum:
            tile = self._next_tile(state, tile[1], k_level)
        fresh = self.reset_to(params, k_new, tile, yaw, vx, v0)
        fresh = fresh.replace(metrics=state.metrics)  # keep this step's metrics for logging
        out = jax.tree.map(lambda a, b: jnp.where(mask, a, b), fresh, state)
        # the flags, reward and final observation describe the step that just ended
        return out.replace(key=key, final_obs=state.final_obs, reward=state.reward,
                           terminated=state.terminated, truncated=state.truncated)

    def _next_tile(self, state: State, column, k_lvl) -> jax.Array:
        """legged_gym-style curriculum: up after a long walk, down after a fall or a short one."""
        tx, ty = self.tiles_shape
        level = state.tile[0]
        dist = jnp.linalg.norm(state.data.qpos[:2] - state.spawn_xy)
        expected = jnp.abs(state.command[0]) * self.cfg.episode_length_s
        moving = jnp.abs(state.command[0]) >= 0.3
        fell = state.terminated
        up = moving & ~fell & (dist > jnp.minimum(0.8 * expected, self.cfg.terrain.tile_size / 2))
        down = fell | (moving & (dist < 0.4 * expected))
        level = level + up.astype(jnp.int32) - (down & ~up).astype(jnp.int32)
        # robots that solve the top level go back to a random level (legged_gym)
        level = jnp.where(level >= tx, jax.random.randint(k_lvl, (), 0, tx), jnp.maximum(level, 0))
        return jnp.array([level, column], jnp.int32)

    # -- step ---------------------------------------------------------------------------------
    # `step` is `physics` (`motor_targets`, then per 0.004 s substep `substep_torque` and one
    # mjx.step), then `finish_step`. evaluate.py's plain-MuJoCo engine runs the same functions
    # around mujoco.mj_step, so both engines share the control law, observation, reward and ends.

    def motor_targets(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(the clipped action, its PD targets q* = q_default + action_scale * action)."""
        action = jnp.clip(action, -self.cfg.clip_actions, self.cfg.clip_actions)
        return action, jnp.asarray(self.default_pose) + self.cfg.action_scale * action

    def substep_torque(self, state: State, target, i, qpos, qvel) -> jax.Array:
        """Motor torques of substep i of the step after `state`: the last step's targets during the
        episode's action delay, then the new ones."""
        previous = jnp.asarray(self.default_pose) + self.cfg.action_scale * state.last_action
        target = jnp.where(i < state.dynamics.delay, previous, target)
        return self.pd_torque(target, qpos, qvel, state.dynamics)

    def pd_torque(self, target, qpos, qvel, dyn: Dynamics) -> jax.Array:
        """tau = strength (Kp (q* - q) - Kd qdot), clipped to strength times the torque limits and,
        in the direction of motion, to the torque-speed curve (legged_gym _compute_torques plus a
        motor model): full torque up to full_torque_speed of the speed limit, then linearly to 0."""
        qd = qvel[6:]
        tau = dyn.strength * (self.cfg.kp * dyn.kp * (target - qpos[7:]) - self.cfg.kd * dyn.kd * qd)
        f = self.cfg.full_torque_speed
        speed = jnp.clip((1.0 - jnp.abs(qd) / self.speed_limit) / (1.0 - f), 0.0, 1.0)
        limit = dyn.strength * self.torque_limit
        high = jnp.where(qd > 0, limit * speed, limit)  # largest positive torque
        low = jnp.where(qd < 0, -limit * speed, -limit)
        return jnp.clip(tau, low, high)

    def touching_geoms(self, data: mjx.Data) -> jax.Array:
        """[ngeom] bool: the geoms that touch the terrain (a contact with penetration < 0); the
        robot never collides with itself, so every contact is with the terrain."""
        contact = data._impl.contact  # MJX-JAX keeps its contacts here (Warp would not)
        touching = (contact.dist < 0.0).astype(jnp.int32)  # [ncon]
        hit = jnp.zeros(self.mj_model.ngeom, jnp.int32)
        hit = hit.at[contact.geom[:, 0]].max(touching).at[contact.geom[:, 1]].max(touching)
        return hit > 0

    def contact_groups(self, touching: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(feet [4], legs touching with a penalised sphere [4], any trunk sphere []) from a
        [ngeom] mask of the geoms on the terrain (MJX's `touching_geoms`, or plain MuJoCo's)."""
        return (touching[self.foot_geoms], touching[self.penalised_geoms].any(axis=-1),
                touching[self.trunk_geoms].any())

    def contacts(self, data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """`contact_groups` of an MJX physics state."""
        return self.contact_groups(self.touching_geoms(data))

    def physics(self, params: EnvParams, state: State, action: jax.Array) -> tuple[jax.Array, mjx.Data]:
        """The physics of one policy step: (the clipped action, the MJX state after its 5 PD
        substeps on the episode's model)."""
        action, target = self.motor_targets(action)
        model = self.episode_model(params.model, state.dynamics)

        def substep(data, i):
            tau = self.substep_torque(state, target, i, data.qpos, data.qvel)
            return mjx.step(model, data.replace(ctrl=tau)), None

        data, _ = jax.lax.scan(substep, state.data, jnp.arange(self.cfg.n_substeps))
        return action, data

    def step(self, params: EnvParams, state: State, action: jax.Array) -> State:
        """One 0.02 s policy step: 5 PD substeps of physics, then observation, reward, done."""
        action, data = self.physics(params, state, action)
        return self.finish_step(params, state, action, data, self.contacts(data))

    def finish_step(self, params: EnvParams, state: State, action, data, contacts) -> State:
        """Everything after the physics of a step: rewards, ends, the next observation, a push when
        one is due, the auto-reset. data: the physics state after the step (its ctrl the torques
        of the last substep); contacts: as `contacts` returns them."""
        cfg = self.cfg
        tau = data.ctrl  # the torques of the last substep
        qpos, qvel = data.qpos, data.qvel
        rot = quat_to_mat(qpos[3:7])
        lin_vel, ang_vel = rot.T @ qvel[:3], qvel[3:6]

        foot_contact, leg_contact, trunk_contact = contacts
        air_time_now, first_contact, air_time, last_contact = update_air_time(
            state.feet_air_time, state.last_contact, foot_contact, cfg.ctrl_dt)

        # heading controller: the yaw-rate command for this step (legged_gym computes it before
        # the reward, after physics)
        command = state.command.at[2].set(self.heading_command(state.heading, qpos))
        terms = {
            "tracking_lin_vel": reward_tracking_lin_vel(command, lin_vel, cfg.tracking_sigma),
            "tracking_ang_vel": reward_tracking_ang_vel(command, ang_vel, cfg.tracking_sigma),
            "lin_vel_z": reward_lin_vel_z(lin_vel),
            "ang_vel_xy": reward_ang_vel_xy(ang_vel),
            "torques": reward_torques(tau),
            "dof_acc": reward_dof_acc(state.last_dof_vel, qvel[6:], cfg.ctrl_dt),
            "feet_air_time": reward_feet_air_time(air_time_now, first_contact, command, cfg.air_time_target),
            "collision": reward_collision(leg_contact),
            "action_rate": reward_action_rate(state.last_action, action),
            "dof_pos_limits": reward_dof_pos_limits(qpos[7:], self.soft_lower, self.soft_upper),
            "dof_vel_limits": reward_dof_vel_limits(qvel[6:], cfg.soft_dof_vel_limit * self.speed_limit),
            "torque_limits": reward_torque_limits(
                tau, cfg.soft_torque_limit * self.torque_limit * state.dynamics.strength),
        }
        weighted = {n: v * self.reward_weights[n] for n, v in terms.items()}
        reward = sum(weighted.values())
        if cfg.only_positive_rewards:
            reward = jnp.maximum(reward, 0.0)

        up_z = rot[2, 2]
        terminated = trunk_contact | (up_z < 0.0)
        if cfg.contacts == "feet":
            ground = self.terrain_height(params, qpos[None, :2])[0]
            terminated = terminated | (qpos[2] - ground < cfg.fall_height)
        step_count = state.step_count + 1
        b = params.bounds
        off_map = (qpos[0] < b[0]) | (qpos[0] > b[1]) | (qpos[1] < b[2]) | (qpos[1] > b[3])
        truncated = ~terminated & ((step_count >= cfg.max_steps) | off_map)
        done = terminated | truncated

        key, k_obs, k_push = jax.random.split(state.key, 3)
        obs = self.observe(params, qpos, qvel, command, action, k_obs, state.noise_level)
        # a push (legged_gym): the trunk's horizontal velocity gets a kick every push_interval_s;
        # it shows in the next step's observation
        every = max(int(round(cfg.push_interval_s / cfg.ctrl_dt)), 1)
        due = state.dynamics.push & (step_count % every == 0)
        kick = jax.random.uniform(k_push, (2,), minval=-1.0, maxval=1.0) * cfg.push_speed
        if cfg.randomize == "edges":  # full strength, random direction
            kick = cfg.push_speed * kick / jnp.maximum(jnp.abs(kick).max(), 1e-6)
        data = data.replace(qvel=qvel.at[:2].add(jnp.where(due & ~done, kick, 0.0)))
        ep_return = state.ep_return + reward
        metrics = {f"reward/{n}": v for n, v in weighted.items()}
        metrics.update({
            "episode/done": done.astype(jnp.float32),
            "episode/return": ep_return,  # meaningful where episode/done
            "episode/length": step_count.astype(jnp.float32),
            "episode/fell": terminated.astype(jnp.float32),
            "episode/level": state.tile[0].astype(jnp.float32),
            "episode/edges": state.dynamics.edges.astype(jnp.float32),
            "speed/forward": lin_vel[0],
            "speed/command": command[0],
        })
        state = state.replace(
            data=data, obs=obs, final_obs=obs, reward=reward, terminated=terminated,
            truncated=truncated, command=command, last_action=action, last_dof_vel=qvel[6:],
            feet_air_time=air_time, last_contact=last_contact, torques=tau, step_count=step_count,
            ep_return=ep_return, key=key, metrics=metrics,
        )
        if cfg.auto_reset:
            state = self.reset_where(params, state, done)
        return state


# ----------------------------------------------------------------------------------------------
# Model building
# ----------------------------------------------------------------------------------------------

PENALISED = ("hip", "thigh", "knee", "shin")  # a leg's spheres that the collision term counts
CONTACT_GEOMS = {
    "feet": ("foot",),
    "legs": ("foot", "knee", "thigh", "hip", "trunk"),
    "legs_shins": ("foot", "knee", "thigh", "hip", "shin", "trunk"),
}


def build_mj_model(cfg: EnvConfig, terrain: terrain_lib.Terrain) -> mujoco.MjModel:
    """assets/go1.xml + the terrain heightfield, with only `cfg.contacts` geoms colliding."""
    spec = mujoco.MjSpec.from_file(str(ASSET))
    spec.option.timestep = cfg.sim_dt
    active = CONTACT_GEOMS[cfg.contacts]
    for geom in spec.geoms:
        if geom.conaffinity and not any(geom.name.endswith(part) or geom.name.startswith(part)
                                        for part in active):
            geom.contype, geom.conaffinity = 0, 0
    terrain_lib.add_heightfield(spec, terrain)
    model = spec.compile()
    terrain_lib.write_heights(model, terrain)
    return model


# The parts of a batch of States that a resumed run needs: every mjx.Data field that `mjx.step`
# reads before it recomputes it, and the env's own bookkeeping. The rest of mjx.Data is rebuilt.
_DATA_FIELDS = ("qpos", "qvel", "qacc_warmstart", "ctrl", "time")
_STATE_FIELDS = ("obs", "final_obs", "reward", "terminated", "truncated", "command", "heading",
                 "last_action", "last_dof_vel", "feet_air_time", "last_contact", "torques",
                 "step_count", "tile", "spawn_xy", "ep_return", "noise_level", "key")
_DYNAMICS_FIELDS = tuple(f.name for f in dataclasses.fields(Dynamics))


def compact_state(state: State) -> dict:
    """A State (batched or not) as a small dict of arrays, for checkpoints."""
    out = {f"data.{f}": getattr(state.data, f) for f in _DATA_FIELDS}
    out.update({f: getattr(state, f) for f in _STATE_FIELDS})
    out.update({f"dynamics.{f}": getattr(state.dynamics, f) for f in _DYNAMICS_FIELDS})
    return out


def expand_state(params: EnvParams, compact: dict) -> State:
    """Inverse of `compact_state` for a batch: the next `step` gives the same result."""
    n = compact["obs"].shape[0]
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), params.data0)
    data = data.replace(**{f: jnp.asarray(compact[f"data.{f}"]) for f in _DATA_FIELDS})
    metrics = zero_metrics((n,))
    dynamics = Dynamics(**{f: jnp.asarray(compact[f"dynamics.{f}"]) for f in _DYNAMICS_FIELDS})
    return State(data=data, metrics=metrics, dynamics=dynamics,
                 **{f: jnp.asarray(compact[f]) for f in _STATE_FIELDS})


def make_env(cfg: EnvConfig, seed: Optional[int] = None) -> tuple[Go1Env, EnvParams]:
    """The env and the params of its map (cfg.terrain, or cfg.terrain with another seed)."""
    tcfg = cfg.terrain if seed is None else dataclasses.replace(cfg.terrain, seed=seed)
    terrain = terrain_lib.make_terrain(tcfg)
    env = Go1Env(cfg, terrain)
    return env, env.make_params(terrain)
