"""Run the exported dual layer (four ONNX speed experts under the ONNX speed selector) in MuJoCo.

    python deploy/run_onnx.py --export-dir runs/export              # 10 s on flat ground

Needs only numpy, onnxruntime and mujoco: no JAX and nothing else from this repository but
assets/go1.xml. It is the template to copy onto a robot computer. The files come from
`python deploy/export_onnx.py assets/experts/*/policy.msgpack
assets/selectors/four/selector.msgpack` (expert_<speed>.onnx + .json, one per expert, and
selector.onnx + .json); each .json sidecar lists what the graph expects: the observation
layout and scales, the default joint pose, the action scale and clip, the PD gains, the torque
limits and torque-speed curve, the joints' friction and armature, the rates and the height-scan
points; the selector's gives its decision period and the points of its own look-ahead height
scan.

What it does, in go1_env.py's and ddqn_speed.py's order (observation noise off):
  - every decision period (selector.json's decision_steps policy steps: 0.4 s for the shipped
    selectors) the selector's Q-values pick a speed command and with it the expert that runs
    until the next decision. The selector reads the experts' observation, then its look-ahead
    scan: the experts' height-scan formula at selector.json's look_ahead points (none for the
    shipped selectors, whose graph reads the 235 values alone);
  - every 0.02 s (50 Hz) the observation is built from the MuJoCo state exactly as go1_env builds
    it, the expert maps it to joint targets q* = q_default + action_scale * action;
  - every 0.004 s (250 Hz) tau = Kp (q* - q) - Kd qdot, clipped to the torque limits and, in the
    direction of motion, to the motors' torque-speed curve, steps physics (joint friction and
    armature are in assets/go1.xml, as in training).
`DualLayer` is the controller (one `act` per policy step); the rest simulates the robot. On a
robot, `observe` takes its values from the state estimator (trunk velocity, orientation), the
joint encoders and an elevation map (the height scans), and the PD law runs on the motor drivers
(deploy/README.md).

Physics differs from training: the policies were trained in MJX with one solver iteration, and
plain MuJoCo's C collider makes a different contact set; an unconverged plain-MuJoCo solve then
drifts. This runner sets a converged solver (SOLVER_ITERATIONS, LS_ITERATIONS below).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import mujoco
import numpy as np
import onnxruntime as ort

GO1_XML = Path(__file__).resolve().parent.parent / "assets" / "go1.xml"
SOLVER_ITERATIONS = 100
"""Constraint-solver iterations of plain MuJoCo (training: 1, in MJX)."""
LS_ITERATIONS = 50
"""Line-search iterations of plain MuJoCo (training: 5, in MJX)."""
TRUNK_GEOMS = ("trunk_fl", "trunk_fr", "trunk_rl", "trunk_rr")
"""Spheres under the trunk: one touching the ground is a fall (go1_env)."""


class DeployError(Exception):
    """Unusable input (a missing or mismatched file, a bad flag); the message is one line."""


# ----------------------------------------------------------------------------------------------
# Command line: argparse (stdlib), one `error: ...` line and exit 2 for a bad flag
# ----------------------------------------------------------------------------------------------

RANGES = {"seconds": (0.02, 3600.0), "start": (-1e4, 1e4), "speed": (0.0, 10.0), "threads": (1, 64)}
"""Inclusive valid range of each numeric flag (NaN never is)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """argparse's parse, then every range check; a bad flag prints one line `error: ...` to stderr
    and exits 2, before any work or file."""
    p = _Parser(description=__doc__.split("\n")[0])
    p.add_argument("--export-dir", required=True,
                   help="folder with selector.onnx/.json and expert_<speed>.onnx/.json")
    p.add_argument("--scene", default=None,
                   help="MuJoCo model (.mjb or .xml) of the Go1 on a heightfield geom named "
                        "'terrain'; default: assets/go1.xml on a flat ground plane")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated time (s)")
    p.add_argument("--start", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "YAW"),
                   help="spawn point (m) and heading (rad); the robot holds this heading")
    p.add_argument("--speed", type=float, default=None,
                   help="a fixed speed command (m/s), run by its expert, instead of the selector's")
    p.add_argument("--threads", type=int, default=1,
                   help="onnxruntime threads (the target is one core)")
    args = p.parse_args(argv)
    for name, (lo, hi) in RANGES.items():
        value = getattr(args, name)
        for v in value if isinstance(value, (list, tuple)) else () if value is None else (value,):
            if not (math.isfinite(v) and lo <= v <= hi):
                p.error(f"--{name} {v} must lie in [{lo:g}, {hi:g}]")
    return args


# ----------------------------------------------------------------------------------------------
# The exported files
# ----------------------------------------------------------------------------------------------

ROBOT_KEYS = ("observation", "height_scan", "joints", "default_joint_pos", "action_scale",
              "clip_actions", "kp", "kd", "torque_limits", "motor_speed_limits",
              "full_torque_speed", "joint_model", "policy_dt", "sim_dt", "heading", "spawn_height",
              "contact_geoms")
"""The parts of an expert's sidecar that describe the robot and its control (all experts agree)."""


@dataclass(frozen=True)
class Spec:
    """What the sidecars say, in the units the code uses."""

    obs_scales: dict  # block name -> scale (a number, or one per entry), the layout's "scale"
    obs_clip: float
    scan_points: np.ndarray  # [187, 2] m, x forward and y left of the trunk, turned by its yaw
    scan_offset: float  # m: the scan reads trunk z - offset - ground height
    scan_clip: float
    joints: tuple[str, ...]  # joint order of the action and of the observation's joint blocks
    default_pose: np.ndarray  # [12] rad
    action_scale: float  # rad per unit action
    clip_actions: float
    kp: float  # N m / rad
    kd: float  # N m s / rad
    torque_limits: np.ndarray  # [12] N m
    speed_limits: np.ndarray  # [12] rad/s: no torque in the direction of motion at this speed
    full_torque_speed: float  # share of the speed limit up to which the full torque is available
    joint_friction: np.ndarray  # [12] N m: friction loss of each joint (in the MuJoCo model)
    armature: np.ndarray  # [12] kg m^2: armature of each joint (in the MuJoCo model)
    policy_dt: float  # s
    sim_dt: float  # s
    heading_gain: float  # yaw-rate command per rad of heading error (1/s)
    max_yaw_rate: float  # rad/s
    spawn_height: float  # m above the highest ground under the robot
    contact_geoms: tuple[str, ...]  # robot geoms that touch the ground in training
    commands: tuple[float, ...]  # m/s: the speed command of each of the selector's Q-values
    experts: tuple[float, ...]  # m/s: the expert of each command, or one expert for all
    decision_steps: int  # policy steps per selector decision
    look_ahead_points: np.ndarray  # [K, 2] m, the selector's own scan in the same frame; K may be 0
    look_ahead_offset: float  # m, as scan_offset
    look_ahead_clip: float
    look_ahead_scale: float  # its scan's scale in the selector's observation

    def expert_for(self, k: int) -> float:
        """The expert that runs command k."""
        return self.experts[k] if len(self.experts) == len(self.commands) else self.experts[0]


def read_sidecar(path: Path) -> dict:
    if not path.is_file():
        raise DeployError(f"missing {path}: export it with deploy/export_onnx.py")
    return json.loads(path.read_text())


def make_spec(robot: dict, sel: dict) -> Spec:
    obs, scan, ahead = robot["observation"], robot["height_scan"], sel["look_ahead"]
    return Spec(
        obs_scales={part["name"]: part["scale"] for part in obs["layout"]}, obs_clip=obs["clip"],
        scan_points=np.asarray(scan["points"], np.float64), scan_offset=scan["offset"],
        scan_clip=scan["clip"], joints=tuple(robot["joints"]),
        default_pose=np.asarray(robot["default_joint_pos"]), action_scale=robot["action_scale"],
        clip_actions=robot["clip_actions"], kp=robot["kp"], kd=robot["kd"],
        torque_limits=np.asarray(robot["torque_limits"]),
        speed_limits=np.asarray(robot["motor_speed_limits"]),
        full_torque_speed=robot["full_torque_speed"],
        joint_friction=np.asarray(robot["joint_model"]["frictionloss"]),
        armature=np.asarray(robot["joint_model"]["armature"]), policy_dt=robot["policy_dt"],
        sim_dt=robot["sim_dt"], heading_gain=robot["heading"]["gain"],
        max_yaw_rate=robot["heading"]["max_yaw_rate"], spawn_height=robot["spawn_height"],
        contact_geoms=tuple(robot["contact_geoms"]),
        commands=tuple(float(c) for c in sel["commands"]),
        experts=tuple(float(e) for e in sel["experts"]), decision_steps=int(sel["decision_steps"]),
        look_ahead_points=np.asarray(ahead["points"], np.float64).reshape(-1, 2),
        look_ahead_offset=ahead["offset"], look_ahead_clip=ahead["clip"],
        look_ahead_scale=ahead["scale"])


def load_graph(path: Path, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def load_export(export_dir, threads: int = 1):
    """(Spec, {expert speed: graph}, selector graph) from an export folder.

    Refuses a selector sidecar without its look-ahead scan, experts that are not the files the
    selector was trained over (the sha256 of each policy.msgpack), experts that disagree on the
    robot description and a selector graph that reads another observation size."""
    folder = Path(export_dir)
    sel = read_sidecar(folder / "selector.json")
    if "look_ahead" not in sel:
        raise DeployError(f"{folder / 'selector.json'} has no look_ahead (the selector's own "
                          "height scan): export it again with deploy/export_onnx.py")
    trained = {float(t["speed"]): t["sha256"] for t in sel["trained_over"]}
    experts, robot = {}, None
    for speed in (float(s) for s in sel["experts"]):
        path = folder / f"expert_{speed}.json"
        side = read_sidecar(path)
        if side["source"]["sha256"] != trained.get(speed):
            raise DeployError(f"{path} was exported from another {speed} m/s expert than the "
                              "one the selector was trained over")
        if robot is not None and {k: side[k] for k in ROBOT_KEYS} != robot:
            raise DeployError(f"{path} describes another robot or control than the other experts")
        robot = {k: side[k] for k in ROBOT_KEYS}
        experts[speed] = load_graph(folder / side["onnx"], threads)
    spec, selector = make_spec(robot, sel), load_graph(folder / sel["onnx"], threads)
    size = sum(part["size"] for part in robot["observation"]["layout"])
    width = selector.get_inputs()[0].shape[1]
    if width != size + len(spec.look_ahead_points):
        raise DeployError(f"{folder / sel['onnx']} reads {width} observations, not the experts' "
                          f"{size} + selector.json's {len(spec.look_ahead_points)} look-ahead "
                          "points")
    return spec, experts, selector


# ----------------------------------------------------------------------------------------------
# Observation: a numpy copy of go1_env.Go1Env.observe (noise off)
# ----------------------------------------------------------------------------------------------

def quat_to_mat(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z); columns are the trunk axes in world."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Ground:
    """Ground heights: the vertex grid of the scene's heightfield, or a flat plane at z = 0."""

    heights: Optional[np.ndarray]  # [nx, ny] m, heights[i, j] at origin + (i, j) * scale
    origin: tuple[float, float]
    scale: float

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Height under world points xy [n, 2] on MuJoCo's heightfield surface: each cell is
        split along its (i, j)-(i+1, j+1) diagonal into two triangles (terrain.height_at)."""
        if self.heights is None:
            return np.zeros(len(xy))
        nx, ny = self.heights.shape
        u = (xy[:, 0] - self.origin[0]) / self.scale
        v = (xy[:, 1] - self.origin[1]) / self.scale
        i = np.clip(np.floor(u), 0, nx - 2).astype(np.int64)
        j = np.clip(np.floor(v), 0, ny - 2).astype(np.int64)
        fu, fv = np.clip(u - i, 0.0, 1.0), np.clip(v - j, 0.0, 1.0)
        h = self.heights
        h00, h10, h01, h11 = h[i, j], h[i + 1, j], h[i, j + 1], h[i + 1, j + 1]
        upper = h00 + fu * (h11 - h01) + fv * (h01 - h00)  # triangle (0,0) (1,1) (0,1)
        lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)  # triangle (0,0) (1,0) (1,1)
        return np.where(fv > fu, upper, lower)


def ground_of(model: mujoco.MjModel) -> Ground:
    """The heights of the heightfield geom 'terrain', read back from the compiled model
    (elevation = geom z + size_z * data); a scene whose 'terrain' is a plane is flat."""
    geom = model.geom("terrain")
    if geom.type[0] != mujoco.mjtGeom.mjGEOM_HFIELD:
        return Ground(heights=None, origin=(0.0, 0.0), scale=1.0)
    hf = model.hfield(int(geom.dataid[0]))
    nrow, ncol = int(hf.nrow[0]), int(hf.ncol[0])
    sx, sy, sz = hf.size[:3]
    data = model.hfield_data[hf.adr[0]:hf.adr[0] + nrow * ncol].reshape(nrow, ncol)  # [y, x]
    heights = geom.pos[2] + sz * data.T.astype(np.float64)  # [x, y]
    return Ground(heights=heights, origin=(geom.pos[0] - sx, geom.pos[1] - sy),
                  scale=2 * sx / (ncol - 1))


def height_scan(ground: Ground, qpos, points: np.ndarray, offset: float, clip: float) -> np.ndarray:
    """clip(trunk z - offset - ground height, +-clip) at points [P, 2] of the trunk's frame (x
    forward, y left) turned by the trunk's yaw (not its roll or pitch), [P]."""
    yaw = yaw_of(qpos[3:7])
    c, s = math.cos(yaw), math.sin(yaw)
    p = points
    world = qpos[:2] + np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], -1)
    scan = qpos[2] - offset - ground.height_at(world)
    return np.clip(scan, -clip, clip)


def heading_command(spec: Spec, heading: float, qpos) -> float:
    """Yaw-rate command that turns the trunk back to the held heading (legged_gym)."""
    err = wrap_angle(heading - yaw_of(qpos[3:7]))
    return float(np.clip(spec.heading_gain * err, -spec.max_yaw_rate, spec.max_yaw_rate))


def observe(spec: Spec, ground: Ground, qpos, qvel, command, last_action) -> np.ndarray:
    """The 235-dim observation, float32 [235], from MuJoCo's free-joint state (qvel[:3] the
    trunk's linear velocity in world, qvel[3:6] its angular velocity in the trunk frame)."""
    rot = quat_to_mat(qpos[3:7])
    sc = spec.obs_scales
    obs = np.concatenate([
        rot.T @ qvel[:3] * sc["base_lin_vel"],
        qvel[3:6] * sc["base_ang_vel"],
        rot.T @ np.array([0.0, 0.0, -1.0]) * sc["projected_gravity"],
        np.asarray(command) * np.asarray(sc["command"]),
        (qpos[7:] - spec.default_pose) * sc["dof_pos"],
        qvel[6:] * sc["dof_vel"],
        np.asarray(last_action) * sc["last_action"],
        height_scan(ground, qpos, spec.scan_points, spec.scan_offset, spec.scan_clip)
        * sc["height_scan"],
    ])
    return np.clip(obs, -spec.obs_clip, spec.obs_clip).astype(np.float32)


def selector_obs(spec: Spec, ground: Ground, qpos, obs) -> np.ndarray:
    """The selector's observation, float32 [235 + K] (dual_layer.policy.selector_obs): the experts'
    observation obs [235], then its look-ahead scan, scale * height_scan at its K points."""
    scan = height_scan(ground, qpos, spec.look_ahead_points, spec.look_ahead_offset,
                       spec.look_ahead_clip)
    return np.concatenate([obs, scan * spec.look_ahead_scale]).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# The two layers
# ----------------------------------------------------------------------------------------------

class DualLayer:
    """The controller, one call per policy step: the selector every `decision_steps` steps, the
    chosen expert at every step. On a robot, call `act` at 50 Hz with the state estimate and send
    the joint targets it returns to the motor drivers' PD loop."""

    def __init__(self, spec: Spec, experts: dict, selector: ort.InferenceSession,
                 fixed: Optional[float] = None):
        self.spec, self.experts, self.selector = spec, experts, selector
        self.fixed = None if fixed is None else spec.commands.index(fixed)
        self.reset(heading=0.0)

    def reset(self, heading: float) -> None:
        """A new walk that holds `heading` (rad), standing still."""
        self.heading, self.t = heading, 0
        self.command = np.zeros(3)  # vx (m/s), vy (m/s), yaw rate (rad/s)
        self.last_action = np.zeros(len(self.spec.joints))
        self.expert, self.chosen = None, []

    def act(self, ground: Ground, qpos, qvel) -> np.ndarray:
        """Joint targets q* [12] (rad) for the next policy period."""
        spec = self.spec
        self.command[2] = heading_command(spec, self.heading, qpos)
        obs = observe(spec, ground, qpos, qvel, self.command, self.last_action)
        if self.t % spec.decision_steps == 0:  # the upper layer: a speed, and so an expert
            q = self.selector.run(None, {"obs": selector_obs(spec, ground, qpos, obs)[None]})[0][0]
            k = int(np.argmax(q)) if self.fixed is None else self.fixed
            self.command[0] = spec.commands[k]
            obs[9] = self.command[0] * spec.obs_scales["command"][0]  # go1_env's set_command
            self.expert = self.experts[spec.expert_for(k)]
            self.chosen.append(spec.commands[k])
        action = self.expert.run(None, {"obs": obs[None]})[0][0]  # normaliser inside the graph
        self.last_action = np.clip(action, -spec.clip_actions, spec.clip_actions)
        self.t += 1
        return spec.default_pose + spec.action_scale * self.last_action


def pd_torque(spec: Spec, target, qpos, qvel) -> np.ndarray:
    """tau = Kp (q* - q) - Kd qdot, clipped to the torque limits and, in the direction of motion,
    to the torque-speed curve: the full torque up to full_torque_speed of the speed limit, then
    linearly to 0 at the limit; braking torque is never reduced (go1_env.Go1Env.pd_torque of the
    nominal robot). On a robot the motor drivers and the motors themselves do this."""
    qd = qvel[6:]
    tau = spec.kp * (target - qpos[7:]) - spec.kd * qd
    f = spec.full_torque_speed
    speed = np.clip((1.0 - np.abs(qd) / spec.speed_limits) / (1.0 - f), 0.0, 1.0)
    limit = spec.torque_limits
    high = np.where(qd > 0, limit * speed, limit)  # largest positive torque
    low = np.where(qd < 0, -limit * speed, -limit)
    return np.clip(tau, low, high)


# ----------------------------------------------------------------------------------------------
# The simulated robot
# ----------------------------------------------------------------------------------------------

def load_scene(spec: Spec, path: Optional[str]) -> mujoco.MjModel:
    """The scene with training's contact set (only `spec.contact_geoms` of the robot touch the
    ground) and a converged solver; refuses a Go1 of other joints, joint friction or armature."""
    if path is None:
        mj = mujoco.MjSpec.from_file(str(GO1_XML))
        mj.worldbody.add_geom(name="terrain", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                              contype=1, conaffinity=0, condim=1, rgba=[0.55, 0.6, 0.65, 1])
        model = mj.compile()
    elif path.endswith(".mjb"):
        model = mujoco.MjModel.from_binary_path(path)
    else:
        model = mujoco.MjModel.from_xml_path(path)
    ground_id = model.geom("terrain").id
    for g in range(model.ngeom):
        if g != ground_id and model.geom(g).name not in spec.contact_geoms:
            model.geom_contype[g], model.geom_conaffinity[g] = 0, 0
    names = tuple(model.joint(j).name for j in range(1, model.njnt))
    if names != spec.joints:
        raise DeployError(f"the scene's joints {names} are not the policy's {spec.joints}")
    for what, have, want in (("friction loss", model.dof_frictionloss[6:], spec.joint_friction),
                             ("armature", model.dof_armature[6:], spec.armature)):
        if not np.allclose(have, want, rtol=1e-6, atol=1e-9):
            raise DeployError(f"the scene's joint {what} {have.tolist()} is not the policy's "
                              f"{want.tolist()} (assets/go1.xml's)")
    model.opt.timestep = spec.sim_dt
    model.opt.iterations, model.opt.ls_iterations = SOLVER_ITERATIONS, LS_ITERATIONS
    return model


def spawn(spec: Spec, model, data, ground: Ground, x: float, y: float, yaw: float) -> None:
    """Standing in the default pose, spawn_height above the highest ground under its footprint
    (a 0.6 x 0.4 m rectangle, as go1_env spawns)."""
    c, s = math.cos(yaw), math.sin(yaw)
    foot = np.array([[fx, fy] for fx in (-0.3, 0.0, 0.3) for fy in (-0.2, 0.0, 0.2)])
    under = np.array([x, y]) + foot @ np.array([[c, s], [-s, c]])
    mujoco.mj_resetData(model, data)
    data.qpos[:3] = x, y, ground.height_at(under).max() + spec.spawn_height
    data.qpos[3:7] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
    data.qpos[7:] = spec.default_pose
    mujoco.mj_forward(model, data)


def fell(data, trunk_ids: set, ground_id: int) -> bool:
    """A trunk sphere touches the ground, or the trunk is upside down (go1_env)."""
    for k in range(data.ncon):
        con = data.contact[k]
        pair = {int(con.geom1), int(con.geom2)}
        if con.dist < 0 and ground_id in pair and pair & trunk_ids:
            return True
    return quat_to_mat(data.qpos[3:7])[2, 2] < 0.0


def run(args) -> dict:
    """Walk for args.seconds (stopping at a fall); returns the distance along the heading, the
    fall time, the chosen speed commands and the step rates."""
    spec, experts, selector = load_export(args.export_dir, args.threads)
    if args.speed is not None and args.speed not in spec.commands:
        raise DeployError(f"--speed {args.speed} is none of the commands {list(spec.commands)} m/s")
    model = load_scene(spec, args.scene)
    data = mujoco.MjData(model)
    ground = ground_of(model)
    x, y, yaw = args.start
    spawn(spec, model, data, ground, x, y, yaw)
    controller = DualLayer(spec, experts, selector, fixed=args.speed)
    controller.reset(heading=yaw)  # the heading controller holds the spawn heading
    substeps = int(round(spec.policy_dt / spec.sim_dt))
    trunk_ids = {model.geom(n).id for n in TRUNK_GEOMS}
    ground_id = model.geom("terrain").id
    steps, fall_time, control_s = int(round(args.seconds / spec.policy_dt)), None, 0.0
    start = time.perf_counter()
    for t in range(steps):
        tick = time.perf_counter()
        target = controller.act(ground, data.qpos, data.qvel)
        control_s += time.perf_counter() - tick
        for _ in range(substeps):  # the PD law at the physics rate
            data.ctrl[:] = pd_torque(spec, target, data.qpos, data.qvel)
            mujoco.mj_step(model, data)
        if fell(data, trunk_ids, ground_id):
            fall_time = (t + 1) * spec.policy_dt
            break
    wall = time.perf_counter() - start
    done = t + 1
    distance = float(np.dot(data.qpos[:2] - np.array([x, y]), [math.cos(yaw), math.sin(yaw)]))
    return {"seconds": done * spec.policy_dt, "distance_m": distance, "fell_at_s": fall_time,
            "chosen_mps": controller.chosen, "steps_per_s": done / wall,
            "control_steps_per_s": done / control_s}


def main(args) -> None:
    try:
        out = run(args)
    except DeployError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    chosen = out["chosen_mps"]
    share = {s: chosen.count(s) / len(chosen) for s in sorted(set(chosen))}
    fall = ", no fall" if out["fell_at_s"] is None else f", fell at {out['fell_at_s']:.2f} s"
    print(f"walked {out['distance_m']:.2f} m along the heading in {out['seconds']:.2f} s{fall}")
    print("speed commands: " + ", ".join(f"{s} m/s {f:.0%}" for s, f in share.items()))
    print(f"{out['steps_per_s']:.0f} policy steps/s with physics, {out['control_steps_per_s']:.0f} "
          f"controller steps/s (observation + networks) on {args.threads} thread(s)")


if __name__ == "__main__":
    main(parse_args())
