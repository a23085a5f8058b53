"""Watch the dual layer walk: route videos side by side with a fixed command, or MuJoCo's viewer.

    python play.py --video                 # runs/play/route5_map1005.mp4 (+ --gif PATH for a GIF)
    python play.py --viewer                # interactive: Up/Down change the speed, Home: selector

--video rolls each evaluation route out in MJX the way evaluate.py does (the paper's Table 4
setting: an unseen 7x7 mixed map, the start on the grid's first column facing +x) for two robots
at once, each policy step dual_layer.policy's dual-layer step: the dual layer (the selector picks
the speed command and its expert, the paper's method 6, once per its decision period: 0.4 s for
the shipped selectors) and a fixed command with its own expert (3.5 m/s, method 4). Both are then
rendered offscreen in plain MuJoCo (dual_layer/render.py's scene, Figure 5's), a camera following
each trunk, with the commanded and actual speed and the running expert drawn on every frame, and
encoded with imageio-ffmpeg.

--viewer steps one robot in MJX on a route and shows it in MuJoCo's passive viewer; the arrow keys
fix its speed command (and so its expert), Home hands the command back to the selector.

Without a display MuJoCo renders with OSMesa (EGL where an NVIDIA GPU is present); set MUJOCO_GL to
choose. Not in the paper: the paper shows no videos; the renders use a cropped copy of the map (the
strip the route crosses) because a software renderer draws the whole 68 x 68 m heightfield slowly.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# MuJoCo picks its OpenGL backend when it is imported: offscreen unless there is a display
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl" if Path("/dev/nvidiactl").exists() else "osmesa")

import dataclasses  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import ClassVar, Optional, Sequence  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import go1_env  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from dual_layer import render  # noqa: E402
from dual_layer.policy import (Experts, Selector, SelectorNet, checked_selector,  # noqa: E402
                               dual_layer_step, greedy_command, load_experts, same_experts)
from dual_layer.routes import (EXPERT_DIR, SELECTOR_FOUR, eval_env_config,  # noqa: E402
                               route_distance)
from dual_layer.run import CheckpointError, parse_flags  # noqa: E402
from go1_env import EnvConfig, EnvError  # noqa: E402
from terrain import TIERS, TerrainError  # noqa: E402


@dataclass(frozen=True)
class Args:
    """Videos of the dual layer beside a fixed command (--video, the default), or the viewer."""

    video: bool = False
    """Render each route to an MP4 (what play.py does when --viewer is not given)."""
    viewer: bool = False
    """Open MuJoCo's interactive viewer on the first route instead (needs a display). Keys: Up /
    Down a faster / slower fixed command (0.5 / 1.5 / 2.5 / 3.5 m/s, each with its expert), Home
    the selector chooses again, End back to the start (the viewer's own keys keep their use)."""
    routes: tuple[int, ...] = (5,)
    """Routes: the tile row (0-6) of the start on the map's first column, as in evaluate.py."""
    map_seed: int = 1005
    """Terrain seed of the map (evaluate.py's maps: 1000-1009, unseen in training). The default
    route is Figure 5's, which evaluate.py picks by a rule (results/table4.json's
    meta.figure5_route; docs/implementation.md, item 32): there, in Table 4's run with the shipped
    policies, the fixed 3.5 m/s command falls and the dual layer, slowing down just before, does
    not. The noise draws here are play.py's own, so the outcome may differ from the table's."""
    seconds: float = 10.0
    """Length of a route (s); evaluate.py's routes are 10 s."""
    compare_speed: float = 3.5
    """Fixed speed command (m/s) of the right-hand robot, driven by that speed's expert."""
    expert_dir: str = EXPERT_DIR
    """Folder with <speed>/policy.msgpack for the four experts."""
    selector: str = SELECTOR_FOUR
    """The selector over the four experts (ddqn_speed.py --experts four)."""
    noise_level: float = 1.0
    """Observation noise in units of the training noise, as evaluate.py's --noise-level."""
    noise_seed: int = 0
    """Seed of the observation noise (both robots of a route meet the same draws)."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the map's tile difficulty, as evaluate.py's --difficulty."""
    out_dir: str = "runs/play"
    """Folder for the MP4s."""
    fps: int = 30
    """Frames per second of the MP4s."""
    width: int = 480
    """Width of one robot's panel (pixels, a multiple of 8); the video is two panels wide."""
    height: int = 360
    """Height of the video (pixels, a multiple of 8)."""
    gif: Optional[str] = None
    """Also write a short GIF of the first route here (the README's: docs/media/dual_layer.gif)."""
    gif_start: float = 0.0
    """Start of the GIF within the route (s)."""
    gif_seconds: float = 4.0
    """Length of the GIF (s)."""
    gif_fps: int = 12
    """Frames per second of the GIF."""
    gif_width: int = 512
    """Width of the GIF (pixels, both panels); its height follows the video's aspect ratio."""

    RANGES: ClassVar[dict] = dict(
        routes=(0, 6), map_seed=(0, 2**31 - 1), seconds=(0.1, 15.0), compare_speed=(0.5, 3.5),
        noise_level=(0.0, 10.0), noise_seed=(0, 2**31 - 1), difficulty=(0.0, 1.0), fps=(1, 120),
        width=(64, 1920), height=(48, 1080), gif_start=(0.0, 15.0), gif_seconds=(0.1, 15.0),
        gif_fps=(1, 50), gif_width=(64, 1920))


def check_args(args: Args) -> None:
    """The checks across flags and of the display (EnvError), and the env's own."""
    if args.video and args.viewer:
        raise EnvError("--video and --viewer exclude each other: pick one")
    if args.compare_speed not in TIERS:
        raise EnvError(f"--compare-speed {args.compare_speed} has no expert; pick one of "
                       f"{list(TIERS)}")
    for name in ("width", "height"):
        if getattr(args, name) % 8:
            raise EnvError(f"--{name} {getattr(args, name)} must be a multiple of 8 (the "
                           "encoder's blocks)")
    if args.gif is not None and args.gif_start + args.gif_seconds > args.seconds + 1e-9:
        raise EnvError(f"--gif-start {args.gif_start} + --gif-seconds {args.gif_seconds} must "
                       f"not exceed --seconds {args.seconds}")
    display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if args.viewer and sys.platform != "darwin" and not display:
        raise EnvError("--viewer needs a display (DISPLAY and WAYLAND_DISPLAY are unset); "
                       "--video renders offscreen")
    env_config(args)  # the env's own consistency checks


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    return parse_flags(Args, argv, check_args)


# ----------------------------------------------------------------------------------------------
# The route, rolled out in MJX
# ----------------------------------------------------------------------------------------------

def env_config(args: Args) -> EnvConfig:
    """evaluate.py's setting (dual_layer.routes.eval_env_config: the eval layout, the nominal
    robot, no resets or curricula, facing +x at the tile centre) on the map of --map-seed, one
    episode the length of the route."""
    cfg = eval_env_config(args.noise_level, args.difficulty)
    return dataclasses.replace(cfg, episode_length_s=args.seconds,
                               terrain=dataclasses.replace(cfg.terrain, seed=args.map_seed))


def load_policies(args: Args) -> tuple[Experts, Selector]:
    """The four experts (stacked) and the selector over them; refuses a selector over other
    experts or trained over other files."""
    experts, files = load_experts(args.expert_dir, TIERS)
    selector = checked_selector(args.selector, TIERS,
                                f"python ddqn_speed.py --out-dir {Path(args.selector).parent}")
    if not same_experts(selector.trained_over, files):
        raise CheckpointError(f"{args.selector} was trained over other expert files than those in "
                              f"{args.expert_dir}")
    return experts, selector


def make_rollout(env: go1_env.Go1Env, compare: int):
    """Jitted (params, experts, sel: SelectorNet, state [2]) -> trace [T, 2], T the route's
    policy steps rounded up to whole decisions: every sel.decision_steps steps robot 0 takes the
    selector's command (`greedy_command`, on its own observation: the experts' and its
    look-ahead scan) and robot 1 the fixed tier `compare`; each robot then runs its command's
    expert (`dual_layer_step`)."""
    fixed = jnp.array([-1, compare])

    @jax.jit
    def rollout(params, experts: Experts, sel: SelectorNet, state):
        def decision(carry, _):
            state, alive, fell = carry
            choice = jnp.where(fixed >= 0, fixed, greedy_command(env, sel, params, state))

            def policy_step(carry, t):
                state, alive, fell = carry
                state = dual_layer_step(env, params, experts, state, choice, choice, t == 0)
                fell = fell | (alive & state.terminated)
                alive = alive & ~(state.terminated | state.truncated)
                trace = {"qpos": state.data.qpos, "command": state.command[:, 0], "choice": choice,
                         "speed": state.metrics["speed/forward"], "alive": alive, "fell": fell}
                return (state, alive, fell), trace

            return jax.lax.scan(policy_step, (state, alive, fell), jnp.arange(sel.decision_steps))

        init = (state, jnp.ones(2, bool), jnp.zeros(2, bool))
        decisions = -(-env.cfg.max_steps // sel.decision_steps)
        _, trace = jax.lax.scan(decision, init, None, length=decisions)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)  # [T, 2, ...]

    return rollout


def start_states(env: go1_env.Go1Env, params, route: int, noise_seed: int):
    """Both robots at the centre of tile (0, route), facing +x, at rest; the same noise key."""
    key = jax.random.fold_in(jax.random.PRNGKey(noise_seed), route)
    one = env.reset_to(params, key, jnp.array([0, route]), 0.0, 0.0)
    return jax.tree.map(lambda x: jnp.stack([x, x]), one)


def roll_route(args: Args, rollout, env, params, experts, selector, route: int) -> dict:
    """The route's trace on the host: qpos [T + 1, 2, 19] (the start first), and per step
    [T, 2]: command, choice (tier index), speed, alive, fell."""
    state = start_states(env, params, route, args.noise_seed)
    trace = jax.device_get(rollout(params, experts, selector.net, state))
    t = env.cfg.max_steps
    trace = {k: np.asarray(v[:t]) for k, v in trace.items()}
    trace["qpos"] = np.concatenate([np.asarray(state.data.qpos)[None], trace["qpos"]])
    return trace


# ----------------------------------------------------------------------------------------------
# Rendering in plain MuJoCo
# ----------------------------------------------------------------------------------------------

def distance(trace: dict, robot: int, k: int) -> float:
    """evaluate.py's distance (route_distance) after policy step k: along +x from the start,
    frozen at the step in which the episode ended (a fall, the time limit, the map's edge)."""
    return float(route_distance(trace["qpos"][0, robot, 0], trace["qpos"][1:k + 2, robot, 0],
                                trace["alive"][:k + 1, robot]))


def panel_text(title: str, trace: dict, robot: int, k: int, dt: float) -> list:
    """The overlay of robot `robot` at policy step k: command, expert, speed, distance, falls."""
    white, grey, red = (255, 255, 255), (200, 200, 200), (255, 90, 90)
    window = slice(max(0, k - 9), k + 1)  # the trunk's forward speed over the last 0.2 s
    speed = float(trace["speed"][window, robot].mean())
    expert = TIERS[trace["choice"][k, robot]]
    lines = [(title, white),
             (f"command {trace['command'][k, robot]:.1f} m/s, expert {expert} m/s", white),
             (f"speed {speed:4.2f} m/s    t {(k + 1) * dt:4.1f} s", grey),
             (f"distance {distance(trace, robot, k):5.1f} m", grey)]
    if trace["fell"][k, robot]:
        fall = np.flatnonzero(trace["fell"][:, robot])[0]
        lines.append((f"fell at {(fall + 1) * dt:.1f} s", red))
    return lines


def render_route(args: Args, cfg: EnvConfig, terrain, trace: dict) -> np.ndarray:
    """Frames [n, height, 2 * width, 3] uint8: the dual layer left, the fixed command right, on
    the strip of the map the route crosses (a draft scene: hundreds of frames)."""
    from PIL import ImageFont

    model = render.scene(terrain, trace["qpos"][:, :, :2].reshape(-1, 2), draft=True)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, args.height, args.width)
    cam = render.camera(2.4, 115.0, -18.0)
    dt = cfg.ctrl_dt
    qpos = render.frame_qpos(trace["qpos"], dt, args.fps, args.seconds)  # [frames, 2, 19]
    titles = ("dual layer: selector + 4 experts", f"fixed {args.compare_speed} m/s command")
    font = ImageFont.load_default(size=max(10, args.height // 20))
    frames = np.empty((len(qpos), args.height, 2 * args.width, 3), np.uint8)
    lookat_z = qpos[0, :, 2].copy()
    for f, q in enumerate(qpos):
        k = min(int(f / args.fps / dt), len(trace["command"]) - 1)
        for r in range(2):
            render.pose(model, data, q[r])
            lookat_z[r] += 0.1 * (q[r, 2] - lookat_z[r])  # follow the trunk's height smoothly
            image = render.draw(renderer, data, cam, [q[r, 0], q[r, 1], lookat_z[r] - 0.1])
            frames[f, :, r * args.width:(r + 1) * args.width] = render.overlay(
                image, panel_text(titles[r], trace, r, k, dt), font)
    renderer.close()
    return frames


def setup(args: Args):
    """(cfg, terrain, env, params, experts, selector) of the map of --map-seed."""
    cfg = env_config(args)
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    return (cfg, terrain, env, env.make_params(terrain), *load_policies(args))


def video(args: Args) -> list[Path]:
    """Each route's MP4 into --out-dir (and the first's GIF with --gif)."""
    cfg, terrain, env, params, experts, selector = setup(args)
    rollout = make_rollout(env, TIERS.index(args.compare_speed))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i, route in enumerate(args.routes):
        t0 = time.time()
        trace = roll_route(args, rollout, env, params, experts, selector, route)
        t1 = time.time()
        frames = render_route(args, cfg, terrain, trace)
        t2 = time.time()
        path = out / f"route{route}_map{args.map_seed}.mp4"
        render.write_video(path, frames, args.fps)
        if args.gif is not None and i == 0:
            render.write_gif(Path(args.gif), frames, args.fps, args.gif_start, args.gif_seconds,
                             args.gif_fps, args.gif_width)
        last = len(trace["alive"]) - 1
        walked = [f"{distance(trace, r, last):.1f} m" + (", fell" if trace["fell"][-1, r] else "")
                  for r in range(2)]
        compile_note = " incl. compile" if i == 0 else ""
        print(f"route {route}: dual layer {walked[0]}, fixed {args.compare_speed} m/s "
              f"{walked[1]}; {path} ({len(frames)} frames; rollout {t1 - t0:.1f} s{compile_note}, "
              f"render {t2 - t1:.1f} s, encode {time.time() - t2:.1f} s)", flush=True)
        written.append(path)
    if args.gif is not None:
        print(f"GIF: {args.gif} ({Path(args.gif).stat().st_size / 1e6:.2f} MB)")
    return written


# ----------------------------------------------------------------------------------------------
# Interactive viewer
# ----------------------------------------------------------------------------------------------

def viewer(args: Args) -> None:
    import glfw  # the viewer's window library: its key codes
    import mujoco.viewer

    cfg, terrain, env, params, experts, selector = setup(args)
    model = env.mj_model_for(terrain)
    data = mujoco.MjData(model)
    sel = selector.net
    batch = lambda state: jax.tree.map(lambda x: x[None], state)  # noqa: E731  one robot, [1]

    route = args.routes[0]
    noise_key = jax.random.fold_in(jax.random.PRNGKey(args.noise_seed), route)

    @jax.jit  # jit's outputs are committed arrays, as policy_step's: one compile serves both
    def restart():
        return env.reset_to(params, noise_key, jnp.array([0, route]), 0.0, 0.0)

    @jax.jit
    def choose(state):
        return greedy_command(env, sel, params, batch(state))[0]

    @jax.jit
    def policy_step(state, tier):  # the command `tier` and its expert, every step
        new = dual_layer_step(env, params, experts, batch(state), tier[None], tier[None], True)
        return jax.tree.map(lambda x: x[0], new)

    # set by the keys (digits and letters are the viewer's own): "fixed" is a tier index, or -1
    # for the selector; "tier" the running command's
    mode = {"fixed": -1, "tier": 0, "restart": True}

    def on_key(key: int) -> None:
        if key in (glfw.KEY_UP, glfw.KEY_DOWN):
            faster = 1 if key == glfw.KEY_UP else -1
            mode["fixed"] = int(np.clip(mode["tier"] + faster, 0, len(TIERS) - 1))
        elif key == glfw.KEY_HOME:
            mode["fixed"] = -1
        elif key == glfw.KEY_END:
            mode["restart"] = True

    print("keys: Up / Down a faster / slower fixed command, Home the selector chooses, End "
          "restart; compiling the step (a minute on a CPU) ...", flush=True)
    with mujoco.viewer.launch_passive(model, data, key_callback=on_key) as handle:
        handle.cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        handle.cam.trackbodyid = env.trunk_body
        handle.cam.distance, handle.cam.elevation = 2.5, -18.0
        while handle.is_running():
            if mode["restart"]:
                state, t, tier = restart(), 0, 0
                mode["restart"] = False
            tick = time.time()
            if t % sel.decision_steps == 0 or mode["fixed"] >= 0:
                tier = int(choose(state)) if mode["fixed"] < 0 else mode["fixed"]
            mode["tier"] = tier
            state = policy_step(state, jnp.asarray(tier))
            t += 1
            if bool(state.terminated | state.truncated):
                mode["restart"] = True
            with handle.lock():
                data.qpos[:] = np.asarray(state.data.qpos)
                mujoco.mj_kinematics(model, data)
            if t % 10 == 1:  # the text 5 times a second: set_texts waits for the viewer to draw
                who = "selector" if mode["fixed"] < 0 else "key"
                speed = float(state.metrics["speed/forward"])
                handle.set_texts((None, None, f"command ({who})\nspeed\nt",
                                  f"{TIERS[tier]} m/s\n{speed:.2f} m/s\n{t * cfg.ctrl_dt:.1f} s"))
            handle.sync()
            time.sleep(max(0.0, cfg.ctrl_dt - (time.time() - tick)))  # no faster than real time


def main(args: Args) -> None:
    try:
        if args.viewer:
            viewer(args)
        else:
            video(args)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


if __name__ == "__main__":
    main(parse_args())
