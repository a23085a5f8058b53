"""play.py: a route video of a few frames is written and decodes, the frame timing and the overlay
are right, the routes run in evaluate.py's env, the selector decides on its own period and
observation, and --viewer without a display refuses in one line."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from conftest import REPO

import go1_env  # noqa: E402  (after conftest: sys.path holds the repository)
import play  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from dual_layer import policy, render, routes  # noqa: E402
from terrain import TIERS  # noqa: E402


@pytest.mark.filterwarnings("ignore:os.fork")  # subprocess.run forks and execs at once
def test_video_is_written_and_decodes(tmp_path, cache_env):
    """0.4 s (one decision) at 10 fps, 64 x 48 panels: an MP4 of 4 frames two panels wide, and a
    GIF of 2 frames; the panels differ (their titles do) and are not blank."""
    import imageio.v3 as iio

    gif = tmp_path / "media" / "route.gif"
    env = cache_env()
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    out = subprocess.run(
        [sys.executable, str(REPO / "play.py"), "--video", "--routes", "2", "--seconds", "0.4",
         "--fps", "10", "--width", "64", "--height", "48", "--out-dir", str(tmp_path / "videos"),
         "--gif", str(gif), "--gif-seconds", "0.4", "--gif-fps", "5", "--gif-width", "96"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    path = tmp_path / "videos" / "route2_map1005.mp4"
    assert path.is_file() and "route 2: dual layer" in out.stdout, out.stdout
    frames = iio.imread(path, index=None)
    assert frames.shape == (4, 48, 128, 3), frames.shape
    assert frames.std() > 10  # a rendered scene, not a blank
    left, right = frames[:, :, :64].astype(int), frames[:, :, 64:].astype(int)
    assert np.abs(left - right).mean() > 1.0
    gif_frames = iio.imread(gif, index=None)
    assert gif_frames.shape[:3] == (2, 36, 96), gif_frames.shape


def test_default_route_is_figure5s():
    """play.py's default route is the one evaluate.py's rule picked for Figure 5 in the shipped
    Table 4 run (results/table4.json), not one chosen by hand."""
    picked = json.loads((REPO / "results" / "table4.json").read_text())["meta"]["figure5_route"]
    args = play.Args()
    assert (args.map_seed, args.routes, args.noise_seed) == (picked["map_seed"],
                                                              (picked["route"],),
                                                              picked["noise_seed"])


def test_frame_qpos_interpolates_policy_steps():
    """30 fps from 50 Hz: frames on a policy step take its qpos, those between are interpolated,
    the quaternion stays unit."""
    steps = 11
    qpos = np.zeros((steps, 19))
    qpos[:, 0] = np.arange(steps) * 0.1  # 0.1 m per 0.02 s step
    yaw = np.linspace(0, 1.0, steps)
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    frames = render.frame_qpos(qpos, 0.02, 30, 0.2)
    assert frames.shape == (6, 19)
    np.testing.assert_allclose(frames[:, 0], np.arange(6) / 30 * 5.0, atol=1e-12)  # 5 m/s
    np.testing.assert_allclose(frames[3], qpos[5], atol=1e-12)  # t = 0.1 s is step 5
    np.testing.assert_allclose(np.linalg.norm(frames[:, 3:7], axis=1), 1.0)


def test_the_scene_of_a_route_is_its_strip_of_the_map():
    """render.scene with a route's points holds the map's heights around the route, in place,
    and no more; without points the whole map."""
    terrain = terrain_lib.make_terrain(routes.eval_env_config().terrain)
    route = np.stack([np.linspace(4.0, 30.0, 50), np.full(50, 20.0)], -1)
    part = render.strip(terrain, route, 4.0)
    lo = np.round((np.asarray(part.origin) - terrain.origin) / terrain.scale).astype(int)
    n = np.asarray(part.heights.shape)
    np.testing.assert_array_equal(part.heights,
                                  terrain.heights[lo[0]:lo[0] + n[0], lo[1]:lo[1] + n[1]])
    low, high = np.asarray(part.origin), np.asarray(part.origin) + (n - 1) * terrain.scale
    assert (low <= route.min(0) - 4.0).all() and (high >= route.max(0) + 4.0).all()
    assert (n < np.asarray(terrain.heights.shape) / 2).any()  # a strip, not the map
    whole, cropped = render.scene(terrain), render.scene(terrain, route, draft=True)
    assert whole.hfield_nrow[0] * whole.hfield_ncol[0] == terrain.heights.size
    assert cropped.hfield_nrow[0] * cropped.hfield_ncol[0] == part.heights.size
    assert cropped.vis.quality.offsamples == 0 and whole.vis.quality.shadowsize == 4096
    # a posed frame has its lights placed (mj_camlight), not only the headlight: the low sun
    data = mujoco.MjData(cropped)
    render.pose(cropped, data, np.concatenate([[4.0, 20.0, 0.4, 1, 0, 0, 0], np.zeros(12)]))
    sun = np.array([0.5, 0.8, -0.6])
    np.testing.assert_allclose(data.light_xdir[cropped.light("low_sun").id],
                               sun / np.linalg.norm(sun), atol=1e-6)
    np.testing.assert_allclose(data.xpos[1], [4.0, 20.0, 0.4])  # the trunk where qpos puts it


def test_panel_text_reports_the_fall():
    """The overlay names the command, the expert, the distance frozen where the robot fell."""
    t = 30
    trace = {"command": np.full((t, 2), 2.5), "choice": np.full((t, 2), 2),
             "speed": np.full((t, 2), 2.4), "alive": np.ones((t, 2), bool),
             "fell": np.zeros((t, 2), bool), "qpos": np.zeros((t + 1, 2, 19))}
    trace["qpos"][:, :, 0] = np.arange(t + 1)[:, None] * 0.05
    trace["alive"][9:, 1] = False  # fell in the tenth step: at x = 0.5 m, t = 0.2 s
    trace["fell"][9:, 1] = True
    walking = [text for text, _ in play.panel_text("dual", trace, 0, 29, 0.02)]
    fallen = [text for text, _ in play.panel_text("fixed", trace, 1, 29, 0.02)]
    assert walking[1] == "command 2.5 m/s, expert 2.5 m/s" and walking[3] == "distance   1.5 m"
    assert fallen[3] == "distance   0.5 m" and fallen[-1] == "fell at 0.2 s"
    assert not any("fell" in text for text in walking)


def test_env_is_evaluations():
    """The routes run in evaluate.py's env (the nominal robot: no domain randomisation or pushes;
    the starts, no resets); only the map seed and the route's length are play.py's own."""
    args = play.parse_args(["--map-seed", "1003", "--seconds", "4", "--noise-level", "0.5"])
    want = routes.eval_env_config(0.5, args.difficulty)
    want = dataclasses.replace(want, episode_length_s=4.0,
                               terrain=dataclasses.replace(want.terrain, seed=1003))
    assert play.env_config(args) == want and want.randomize == "off"


def test_rollout_decides_on_the_selectors_period_and_observation():
    """A selector that decides every 10 policy steps (not the default 20) on the experts'
    observation and an 18-point look-ahead scan, its Q linear in the scan alone: over 1 s the
    dual layer's command holds between decisions, and each decision is the greedy command of Q on
    policy.selector_obs of the state at that step; on map 1008's stepping stones it changes."""
    args = play.parse_args(["--seconds", "1", "--map-seed", "1008"])
    cfg = play.env_config(args)
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    params = env.make_params(terrain)
    experts, shipped = play.load_policies(args)
    points = policy.look_ahead_points(1.2, 0.2, (-0.15, 0.0, 0.15))
    size = go1_env.OBS_SIZE + len(points)
    kernel = np.zeros((size, len(TIERS)), np.float32)
    kernel[go1_env.OBS_SIZE:] = np.random.default_rng(2).normal(size=(len(points), len(TIERS)))
    sel = dataclasses.replace(
        shipped, params={"Dense_0": {"kernel": kernel, "bias": np.zeros(len(TIERS), np.float32)}},
        normalizer=policy.normalizer_init(size), q_hidden=(), look_ahead=points,
        decision_steps=10)
    rollout = play.make_rollout(env, TIERS.index(3.5))
    state = play.start_states(env, params, 1, args.noise_seed)
    trace = jax.device_get(rollout(params, experts, sel.net, state))
    choice = trace["choice"][:, 0]
    assert choice.shape == (50,)  # 5 decisions of 10 steps, not 3 of 20
    before = np.concatenate([np.asarray(state.data.qpos)[None], trace["qpos"][:-1]])  # [50, 2, 19]
    want = [int(np.argmax(policy.q_values((), sel.params, sel.normalizer, policy.selector_obs(
                env, points, params, np.zeros(go1_env.OBS_SIZE), before[t, 0]))))
            for t in range(0, 50, 10)]
    assert np.array_equal(choice, np.repeat(want, 10)), (choice, want)
    assert len(set(want)) > 1, want  # the scan, not a constant, decides
    assert (trace["choice"][:, 1] == TIERS.index(3.5)).all()


def test_viewer_without_display_exits_2(monkeypatch, capsys, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    if sys.platform == "darwin":
        pytest.skip("macOS windows need no DISPLAY")
    with pytest.raises(SystemExit) as e:
        play.parse_args(["--viewer"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("error: --viewer needs a display"), lines
    assert not os.listdir(tmp_path)
