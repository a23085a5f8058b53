"""Export experts and selectors as ONNX graphs with JSON sidecars, for deploy/run_onnx.py.

    python deploy/export_onnx.py assets/experts/*/policy.msgpack \
        assets/selectors/four/selector.msgpack [--out-dir runs/export]

Each file is recognised by its format: an expert's policy.msgpack (ppo_expert.py) becomes
expert_<speed>.onnx (obs [n, 235] -> action [n, 12]) and expert_<speed>.json, a selector's
selector.msgpack (ddqn_speed.py) becomes selector.onnx (obs [n, 235 + K] -> q_values [n, 4]) and
selector.json. Both graphs are the same builder's (`mlp_graph`): the observation normaliser
(subtract the mean, divide by the standard deviation, clip to +-10) inside the graph, then the
ELU network's Gemm layers. The sidecars hold what a runner needs around the graphs
(deploy/README.md). Every file is read and checked before anything is written: a missing file or
one of another kind (a training checkpoint, say) is one line `error: ...`, exit 2, no file.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Sequence

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import go1_env  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from dual_layer import run as run_lib  # noqa: E402
from dual_layer.policy import (POLICY_FORMAT, SELECTOR_FORMAT, Normalizer, Policy,  # noqa: E402
                               Selector, load_policy, load_selector)
from dual_layer.run import CheckpointError, file_sha256  # noqa: E402
from go1_env import NUM_ACTIONS, OBS_SIZE, EnvConfig  # noqa: E402
from terrain import TIERS  # noqa: E402

OPSET = 17
"""The ONNX operator set of the graphs."""


@dataclass(frozen=True)
class Args:
    """Export experts (policy.msgpack) and selectors (selector.msgpack) for deploy/run_onnx.py."""

    files: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="FILE")]
    """The policy.msgpack and selector.msgpack files to export, each recognised by its format."""
    out_dir: str = "runs/export"
    """Folder of the ONNX graphs and their JSON sidecars (made when they are written)."""


def mlp_graph(name: str, params: dict, normalizer: Normalizer, hidden, in_size: int,
              out_size: int, output: str):
    """The ONNX model of normalize then the ELU MLP of `params` (flax's Dense_0 ... Dense_n,
    x @ kernel + bias, ELU between them): input "obs" [batch, in_size] -> `output`
    [batch, out_size]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    const = lambda key, x: numpy_helper.from_array(np.asarray(x, np.float32), key)  # noqa: E731
    norm = jax.tree.map(np.asarray, normalizer)
    inits = [const("mean", norm.mean), const("std", np.sqrt(norm.var + 1e-8)),
             const("lo", -10.0), const("hi", 10.0)]  # normalize's clip
    nodes = [helper.make_node("Sub", ["obs", "mean"], ["centred"]),
             helper.make_node("Div", ["centred", "std"], ["scaled"]),
             helper.make_node("Clip", ["scaled", "lo", "hi"], ["x0"])]
    n = len(hidden)
    for k in range(n + 1):
        layer = params[f"Dense_{k}"]
        inits += [const(f"w{k}", layer["kernel"]), const(f"b{k}", layer["bias"])]
        out = output if k == n else f"z{k}"
        nodes.append(helper.make_node("Gemm", [f"x{k}", f"w{k}", f"b{k}"], [out]))
        if k < n:
            nodes.append(helper.make_node("Elu", [out], [f"x{k + 1}"]))
    io = lambda key, size: helper.make_tensor_value_info(  # noqa: E731
        key, TensorProto.FLOAT, ["batch", size])
    graph = helper.make_graph(nodes, name, [io("obs", in_size)], [io(output, out_size)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    onnx.checker.check_model(model)
    return model


def expert_export(path, policy: Policy) -> tuple[str, object, dict]:
    """(name, graph, sidecar) of an expert: the sidecar holds the observation layout and scales,
    the height scan's points, the joint order and default pose, the action scale and clip, the
    PD gains, the torque limits and the motors' torque-speed curve, the joints' friction loss and
    armature (which MuJoCo applies from assets/go1.xml, so a runner's model must carry them) and
    the rates."""
    name = f"expert_{policy.tier}"
    graph = mlp_graph(name, policy.params, policy.normalizer, policy.actor_hidden, OBS_SIZE,
                      NUM_ACTIONS, "action")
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
        "source": {"file": str(path), "sha256": file_sha256(path)},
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
            "frictionloss": m.dof_frictionloss[6:].tolist(),
            "armature": m.dof_armature[6:].tolist(),
            "where": "assets/go1.xml (N m and kg m^2 per joint): MuJoCo applies them, they are "
                     "not part of the PD law; a simulator's model must carry them"},
        "policy_dt": cfg["ctrl_dt"], "sim_dt": cfg["sim_dt"],
        "heading": {"gain": cfg["heading_gain"], "max_yaw_rate": cfg["max_yaw_rate"]},
        "spawn_height": cfg["spawn_height"],
        "contact_geoms": [m.geom(g).name for g in range(m.ngeom)
                          if m.geom_conaffinity[g] and m.geom_bodyid[g]],
    }
    return name, graph, sidecar


def selector_export(path, sel: Selector) -> tuple[str, object, dict]:
    """(name, graph, sidecar) of a selector: the sidecar holds the command of each Q-value, the
    experts that run them, the decision period, the look-ahead scan's K points and the sha256 of
    each expert file it was trained over."""
    graph = mlp_graph("selector", sel.params, sel.normalizer, sel.q_hidden,
                      OBS_SIZE + len(sel.look_ahead), len(TIERS), "q_values")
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
        "source": {"file": str(path), "sha256": file_sha256(path)},
        "meta": sel.meta,
    }
    return "selector", graph, sidecar


def read_export(path) -> tuple[str, object, dict]:
    """(name, graph, sidecar) of an expert or selector file, told apart by its format; any other
    file is refused (CheckpointError)."""
    fmt = run_lib.read_blob(path).get("format")
    if fmt == POLICY_FORMAT:
        return expert_export(path, load_policy(path))
    if fmt == SELECTOR_FORMAT:
        return selector_export(path, load_selector(path))
    what = ("a training checkpoint (for --resume): export the policy.msgpack or selector.msgpack "
            "written beside it" if str(fmt).endswith("checkpoint/1") else f"of format {fmt!r}")
    raise CheckpointError(f"{path} is neither an expert policy file nor a selector file: it is "
                          f"{what}")


def export(files: Sequence[str], out_dir) -> list[Path]:
    """Every file's graph and sidecar into out_dir, once all of them have been read; returns the
    graphs' paths."""
    import onnx

    exports = [read_export(path) for path in files]
    names = [name for name, _, _ in exports]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CheckpointError(f"more than one file would be written as {', '.join(twice)}.onnx")
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, graph, sidecar in exports:
        onnx.save(graph, folder / f"{name}.onnx")
        (folder / f"{name}.json").write_text(json.dumps(sidecar, indent=1) + "\n")
        size = (folder / f"{name}.onnx").stat().st_size / 1e6
        print(f"wrote {folder / name}.onnx ({size:.1f} MB) and {name}.json")
        written.append(folder / f"{name}.onnx")
    return written


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse; a bad flag prints one line `error: ...` to stderr and exits 2."""
    return run_lib.parse_flags(Args, argv)


def main(args: Args) -> None:
    try:
        if not args.files:
            raise CheckpointError("no file to export: give policy.msgpack and selector.msgpack "
                                  "files")
        export(args.files, args.out_dir)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


if __name__ == "__main__":
    main(parse_args())
