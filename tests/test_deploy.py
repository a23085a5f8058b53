"""The ONNX export (deploy/export_onnx.py) and deploy/run_onnx.py, the runner that needs no JAX:
the export tells experts from selectors and refuses other files in one line, the graphs
reproduce the JAX networks, the runner's numpy observation is go1_env's and its selector
observation dual_layer.policy's (with a look-ahead scan too), its controller takes a rollout's
decisions and actions, and it walks in plain MuJoCo."""

import json
import math
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import onnxruntime as ort
import pytest

import go1_env
from conftest import REPO
from deploy import export_onnx, run_onnx
from dual_layer import policy, routes
from dual_layer.run import file_sha256, write_blob
from terrain import TIERS

EXPERTS = REPO / "assets" / "experts"
SELECTOR = REPO / "assets" / "selectors" / "four" / "selector.msgpack"
N = 8  # robots: test_env.py's batch, so that a whole-suite run compiles env.step once
STEPS = 125  # N * STEPS = 1,000 recorded observations
HEADINGS = np.linspace(-0.5, 0.5, N)
FIXED = np.array([-1, -1, -1, -1, 0, 1, 2, 3])  # tier index of a fixed command, -1 = selector
FIELDS = ("obs", "qpos", "qvel", "command", "last_action", "action", "choice", "done")


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    """The four shipped experts and the four-expert selector, exported."""
    out = tmp_path_factory.mktemp("export")
    written = export_onnx.export([*(str(EXPERTS / f"{s}" / "policy.msgpack") for s in TIERS),
                                  str(SELECTOR)], out)
    assert [p.name for p in written] == [f"expert_{s}.onnx" for s in TIERS] + ["selector.onnx"]
    return out


@pytest.fixture(scope="module")
def look_ahead_export(export_dir, tmp_path_factory):
    """(folder, selector.msgpack): the four experts' export beside a selector that decides every
    10 steps on the experts' observation and a look-ahead scan of 18 points (0.2-1.2 m ahead on
    three lines), with a fresh 8-wide Q-network, trained over the shipped experts' files."""
    out = tmp_path_factory.mktemp("look_ahead")
    for path in export_dir.glob("expert_*"):
        shutil.copy(path, out)
    points = policy.look_ahead_points(1.2, 0.2, (-0.15, 0.0, 0.15))
    obs_size = go1_env.OBS_SIZE + len(points)
    q_params = policy.MLP((8,), len(TIERS)).init(jax.random.key(0),
                                                 jnp.zeros((1, obs_size)))["params"]
    shipped = policy.load_selector(SELECTOR)
    path = out / "selector.msgpack"
    policy.save_selector(path, policy.selector_description(obs_size, points, 10, (8,)), TIERS,
                         q_params, policy.normalizer_init(obs_size), shipped.trained_over,
                         json.dumps({"env": shipped.env_config}), {})
    export_onnx.export([str(path)], out)
    return out, path


@pytest.fixture(scope="module")
def recorded(eval_env):
    """1,000 states of robots walking the eval map (noise off) as evaluate.py runs them: every
    decision_steps steps the selector (robots 0-3) or a fixed command (robots 4-7, FIXED) picks
    the speed command and with it the expert. Per step, [T, N, ...]: obs (after the command is
    set), the qpos, qvel, command and last_action it was built from, the action taken, the
    command's tier index and whether the episode ended in that step."""
    experts, _ = policy.load_experts(EXPERTS, TIERS)
    sel = policy.load_selector(SELECTOR)
    choose = jax.jit(lambda obs: jnp.argmax(
        policy.q_values(sel.q_hidden, sel.params, sel.normalizer, obs), axis=-1))
    act = jax.jit(lambda which, obs: policy.expert_action(experts, which, obs))
    tiles = jnp.array([[0, j] for j in range(7)] + [[3, 3]], jnp.int32)
    keys = jax.random.split(jax.random.key(5), N)
    state = eval_env.reset_to(eval_env.params, keys, tiles, HEADINGS, jnp.zeros(N))
    out = {k: [] for k in FIELDS}
    for t in range(STEPS):
        if t % sel.decision_steps == 0:
            choice = jnp.where(FIXED >= 0, FIXED, choose(state.obs))
            state = eval_env.set_command(state, jnp.asarray(TIERS)[choice])
        action = act(choice, state.obs)
        for k, v in (("obs", state.obs), ("qpos", state.data.qpos), ("qvel", state.data.qvel),
                     ("command", state.command), ("last_action", state.last_action),
                     ("action", action), ("choice", choice)):
            out[k].append(np.asarray(v))
        state = eval_env.step(eval_env.params, state, action)
        out["done"].append(np.asarray(state.terminated | state.truncated))
    return {k: np.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def eval_scene(eval_env, export_dir, tmp_path_factory):
    """The runner's Spec and the eval map as a plain MuJoCo scene (.mjb), loaded by the runner."""
    path = tmp_path_factory.mktemp("scene") / "eval.mjb"
    model = go1_env.build_mj_model(eval_env.env.cfg, eval_env.terrain)
    mujoco.mj_saveModel(model, str(path), None)
    spec, _, _ = run_onnx.load_export(export_dir)
    return spec, run_onnx.load_scene(spec, str(path))


def runner_obs(spec, ground, recorded, t, i):
    return run_onnx.observe(spec, ground, recorded["qpos"][t, i].astype(np.float64),
                            recorded["qvel"][t, i].astype(np.float64),
                            recorded["command"][t, i], recorded["last_action"][t, i])


def test_onnx_expert_matches_jax(export_dir, recorded):
    obs = recorded["obs"].reshape(-1, go1_env.OBS_SIZE)
    assert obs.shape == (1000, go1_env.OBS_SIZE)
    for speed in TIERS:
        p = policy.load_policy(EXPERTS / f"{speed}" / "policy.msgpack")
        want = np.asarray(policy.policy_action(p.actor_hidden, p.params, p.normalizer, obs))
        graph = ort.InferenceSession(str(export_dir / f"expert_{speed}.onnx"))
        got = graph.run(None, {"obs": obs})[0]
        assert got.shape == (1000, go1_env.NUM_ACTIONS)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=f"expert {speed}")


def test_onnx_selector_matches_jax(export_dir, recorded):
    obs = recorded["obs"].reshape(-1, go1_env.OBS_SIZE)
    sel = policy.load_selector(SELECTOR)
    want = np.asarray(policy.q_values(sel.q_hidden, sel.params, sel.normalizer, obs))
    got = ort.InferenceSession(str(export_dir / "selector.onnx")).run(None, {"obs": obs})[0]
    assert got.shape == (1000, len(TIERS))
    # float32 sums of 512 products: 1e-5 absolute, or 1e-6 of Q-values that reach about 18
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    assert np.array_equal(got.argmax(-1), want.argmax(-1))


def test_sidecars_describe_the_env(export_dir, eval_env):
    """What the runner reads from the sidecars is go1_env's: layout, pose, gains, rates, scan."""
    env = eval_env.env
    expert = json.loads((export_dir / "expert_3.5.json").read_text())
    layout = expert["observation"]["layout"]
    sizes = [part["size"] for part in layout]
    assert [part["start"] for part in layout] == list(np.cumsum([0] + sizes[:-1]))
    assert sum(sizes) == go1_env.OBS_SIZE
    np.testing.assert_array_equal(expert["height_scan"]["points"], go1_env.SCAN_POINTS)
    np.testing.assert_allclose(expert["default_joint_pos"], env.default_pose)
    np.testing.assert_allclose(expert["torque_limits"], env.torque_limit)
    np.testing.assert_allclose(expert["motor_speed_limits"], env.speed_limit)
    assert expert["full_torque_speed"] == env.cfg.full_torque_speed == 0.5
    joints = expert["joint_model"]
    np.testing.assert_allclose(joints["frictionloss"], env.mj_model.dof_frictionloss[6:])
    np.testing.assert_allclose(joints["armature"], env.mj_model.dof_armature[6:])
    assert min(joints["frictionloss"]) > 0 and min(joints["armature"]) > 0
    m = env.mj_model  # both 'legs': the feet, knees, thighs, hips and 4 trunk spheres
    touching = [m.geom(g).name for g in range(m.ngeom)
                if m.geom_conaffinity[g] and m.geom_bodyid[g]]
    assert expert["contact_geoms"] == touching and len(touching) == 20, expert["contact_geoms"]
    assert expert["joints"] == [env.mj_model.joint(j).name for j in range(1, 13)]
    gains = (expert["kp"], expert["kd"], expert["policy_dt"], expert["sim_dt"])
    assert gains == (20.0, 0.5, 0.02, 0.004)
    sha = file_sha256(EXPERTS / "3.5" / "policy.msgpack")
    assert expert["source"]["sha256"] == sha
    selector = json.loads((export_dir / "selector.json").read_text())
    assert selector["commands"] == selector["experts"] == list(TIERS)
    assert selector["decision_steps"] == routes.DECISION_STEPS
    ahead, scan = selector["look_ahead"], expert["height_scan"]
    assert ahead["points"] == []  # the shipped selector reads the experts' observation alone
    assert (ahead["offset"], ahead["clip"]) == (scan["offset"], scan["clip"])
    assert ahead["scale"] == next(p["scale"] for p in layout if p["name"] == "height_scan")


def export_cli(tmp_path, *files):
    """deploy/export_onnx.py FILES --out-dir <tmp_path>/out as a process: (result, out dir)."""
    out = tmp_path / "out"
    cmd = [sys.executable, str(REPO / "deploy" / "export_onnx.py"), *map(str, files),
           "--out-dir", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    return run, out


def test_export_cli_tells_the_files_apart(tmp_path, export_dir):
    """One command for experts and selectors, each recognised by its format: the same graphs
    and sidecars as the module's export."""
    run, out = export_cli(tmp_path, SELECTOR, EXPERTS / "2.5" / "policy.msgpack")
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in out.iterdir()) == ["expert_2.5.json", "expert_2.5.onnx",
                                                     "selector.json", "selector.onnx"]
    for name in ("expert_2.5", "selector"):
        assert (out / f"{name}.onnx").read_bytes() == (export_dir / f"{name}.onnx").read_bytes()
        got, want = (json.loads((d / f"{name}.json").read_text()) for d in (out, export_dir))
        assert got["format"].endswith(("onnx-expert/1", "onnx-selector/1"))
        assert {k: v for k, v in got.items() if k != "source"} == \
            {k: v for k, v in want.items() if k != "source"}
        assert got["source"]["sha256"] == want["source"]["sha256"]


@pytest.mark.parametrize("bad", ["missing", "checkpoint", "corrupt"])
def test_export_cli_refuses_bad_input_in_one_line(tmp_path, bad):
    """A missing file, a training checkpoint or a corrupt file among good ones: exit 2, one
    `error:` line naming it, nothing written."""
    path = tmp_path / f"{bad}.msgpack"
    if bad == "checkpoint":
        write_blob(path, {"format": "dual-layer-go1/ppo-expert-checkpoint/1"})
    elif bad == "corrupt":
        path.write_bytes(b"not a file of this project")
    run, out = export_cli(tmp_path, EXPERTS / "0.5" / "policy.msgpack", path)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1, run.stderr
    assert lines[0].startswith("error: ") and str(path) in lines[0], lines
    if bad == "checkpoint":
        assert "training checkpoint" in lines[0]
    assert not out.exists()


def test_runner_pd_torque_is_go1_envs(export_dir, eval_env):
    """The runner's PD law with the torque-speed curve equals go1_env's for the nominal robot:
    joint speeds from rest to past the motors' limits, both signs, motoring and braking."""
    env = eval_env.env
    spec, _, _ = run_onnx.load_export(export_dir)
    rng = np.random.default_rng(0)
    share = np.concatenate([np.linspace(-1.3, 1.3, 27), [-1.0, -0.75, -0.5, 0.5, 0.75, 1.0]])
    error = np.linspace(-2.0, 2.0, 9)  # rad: Kp 20 x 2 rad is past every torque limit
    qd = np.repeat(share[:, None] * env.speed_limit, len(error), 0)  # [n, 12] rad/s
    n = len(qd)
    qpos = np.tile(np.concatenate([[0, 0, 0.3, 1, 0, 0, 0], env.default_pose]), (n, 1))
    qpos[:, 7:] += rng.uniform(-0.2, 0.2, (n, 12))
    qvel = np.concatenate([rng.normal(0, 0.5, (n, 6)), qd], 1)
    target = qpos[:, 7:] + np.tile(error, len(share))[:, None] * rng.uniform(0.5, 1.0, (n, 12))
    want = np.asarray(jax.vmap(env.pd_torque, (0, 0, 0, None))(
        jnp.asarray(target, jnp.float32), jnp.asarray(qpos, jnp.float32),
        jnp.asarray(qvel, jnp.float32), env.nominal_dynamics()))
    got = np.stack([run_onnx.pd_torque(spec, target[k], qpos[k], qvel[k]) for k in range(n)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    # the cases cover the curve: motoring torque cut below the limit (to 0 past the speed limit),
    # braking torque at the full limit past the speed limit
    raw = spec.kp * (target - qpos[:, 7:]) - spec.kd * qd
    limit = spec.torque_limits
    motoring = np.sign(raw) == np.sign(qd)
    cut = motoring & (np.abs(got) < np.minimum(np.abs(raw), limit) - 0.1)
    assert cut.sum() > 100 and (cut & (np.abs(qd) > 0.75 * spec.speed_limits)).sum() > 50
    assert (got[motoring & (np.abs(qd) > 1.01 * spec.speed_limits)] == 0).all()
    braking = ~motoring & (np.abs(qd) > spec.speed_limits) & (np.abs(raw) > limit)
    assert braking.sum() > 50
    np.testing.assert_allclose(np.abs(got[braking]), np.broadcast_to(limit, got.shape)[braking])
    # by hand: at 3/4 of the speed limit, half the torque limit
    tau = run_onnx.pd_torque(spec, qpos[0, 7:] + 2.0, qpos[0],
                             np.concatenate([np.zeros(6), 0.75 * spec.speed_limits]))
    np.testing.assert_allclose(tau, 0.5 * limit)


def test_runner_refuses_other_joint_friction(export_dir, tmp_path):
    """A scene whose Go1 has other joint friction than the policy's sidecar is refused."""
    spec, _, _ = run_onnx.load_export(export_dir)
    mj = mujoco.MjSpec.from_file(str(run_onnx.GO1_XML))
    mj.worldbody.add_geom(name="terrain", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1])
    model = mj.compile()
    path = tmp_path / "scene.mjb"
    mujoco.mj_saveModel(model, str(path), None)
    run_onnx.load_scene(spec, str(path))  # go1.xml's joints: accepted
    model.dof_frictionloss[8] *= 2  # FR knee
    mujoco.mj_saveModel(model, str(path), None)
    with pytest.raises(run_onnx.DeployError, match="friction loss"):
        run_onnx.load_scene(spec, str(path))


def test_runner_observation_is_go1_envs(eval_scene, recorded):
    """The runner's numpy observation of a plain-MuJoCo state equals go1_env's (noise off)."""
    spec, model = eval_scene
    ground = run_onnx.ground_of(model)
    worst = max(np.abs(runner_obs(spec, ground, recorded, t, i) - recorded["obs"][t, i]).max()
                for t in range(0, STEPS, 5) for i in range(N))
    assert worst < 2e-5, worst  # float32 in go1_env: the height scan's world xy reach 50 m
    assert recorded["obs"][..., 48:].std() > 0.05  # uneven ground: the scan is compared, not zeros


def test_runner_reproduces_the_rollout(export_dir, eval_scene, recorded):
    """The runner's controller, fed the rollout's states, takes the rollout's decisions and
    actions: the numpy observation, the ONNX selector and experts, the command bookkeeping."""
    spec, model = eval_scene
    ground = run_onnx.ground_of(model)
    _, experts, selector = run_onnx.load_export(export_dir)
    whole = [i for i in range(N) if not recorded["done"][:, i].any()]  # no reset in between
    assert len(whole) >= 6 and {0, 1, 2, 3} & set(whole), whole
    worst = 0.0
    for i in whole:
        fixed = None if FIXED[i] < 0 else TIERS[FIXED[i]]
        controller = run_onnx.DualLayer(spec, experts, selector, fixed=fixed)
        controller.reset(heading=float(HEADINGS[i]))
        for t in range(STEPS):
            target = controller.act(ground, recorded["qpos"][t, i].astype(np.float64),
                                    recorded["qvel"][t, i].astype(np.float64))
            action = controller.last_action
            worst = max(worst, float(np.abs(action - recorded["action"][t, i]).max()))
            np.testing.assert_allclose(target, spec.default_pose + spec.action_scale * action)
        want = [TIERS[c] for c in recorded["choice"][::spec.decision_steps, i]]
        assert controller.chosen == want, (i, controller.chosen, want)
    assert worst < 1e-4, worst


class Recording:
    """A selector graph that keeps every observation it is given."""

    def __init__(self, graph):
        self.graph, self.inputs = graph, []

    def run(self, names, feeds):
        self.inputs.append(feeds["obs"][0].copy())
        return self.graph.run(names, feeds)


def test_runner_selector_obs_has_the_look_ahead(look_ahead_export, eval_scene, eval_env,
                                                recorded):
    """With a look-ahead scan in selector.json, the runner's selector observation equals
    policy.selector_obs on uneven ground (so the points' order and signs count), its ONNX
    Q-values the JAX ones, and the controller asks the selector every 10 steps with it."""
    folder, path = look_ahead_export
    spec, experts, graph = run_onnx.load_export(folder)
    sel = policy.load_selector(path)
    k = len(sel.look_ahead)
    assert k == 18 and spec.decision_steps == sel.decision_steps == 10
    np.testing.assert_allclose(spec.look_ahead_points, sel.look_ahead)
    ground = run_onnx.ground_of(eval_scene[1])
    jax_obs = jax.jit(jax.vmap(lambda obs, qpos: policy.selector_obs(
        eval_env.env, sel.look_ahead, eval_env.params, obs, qpos)))
    want = np.asarray(jax_obs(recorded["obs"].reshape(-1, go1_env.OBS_SIZE),
                              recorded["qpos"].reshape(-1, 19))).reshape(STEPS, N, -1)
    got = np.stack([[run_onnx.selector_obs(spec, ground, recorded["qpos"][t, i].astype(np.float64),
                                           runner_obs(spec, ground, recorded, t, i))
                     for i in range(N)] for t in range(STEPS)])
    assert got.shape == want.shape == (STEPS, N, go1_env.OBS_SIZE + k)
    assert np.abs(got - want).max() < 2e-5, np.abs(got - want).max()  # as the experts' scan
    ahead = want[..., go1_env.OBS_SIZE:]
    assert ahead.std(-1).mean() > 0.05  # uneven ground under the points, not one height
    flat = got.reshape(-1, got.shape[-1])
    q_jax = np.asarray(policy.q_values(sel.q_hidden, sel.params, sel.normalizer, flat))
    np.testing.assert_allclose(graph.run(None, {"obs": flat})[0], q_jax, rtol=1e-6, atol=1e-5)
    i = next(i for i in range(N) if not recorded["done"][:25, i].any())
    recording = Recording(graph)
    controller = run_onnx.DualLayer(spec, experts, recording)
    controller.reset(heading=float(HEADINGS[i]))
    for t in range(25):
        controller.act(ground, recorded["qpos"][t, i].astype(np.float64),
                       recorded["qvel"][t, i].astype(np.float64))
    assert len(recording.inputs) == len(controller.chosen) == 3  # steps 0, 10 and 20
    for inputs, t in zip(recording.inputs, (0, 10, 20)):
        assert inputs.shape == (go1_env.OBS_SIZE + k,)
        np.testing.assert_allclose(inputs[go1_env.OBS_SIZE:], ahead[t, i], rtol=0, atol=2e-5)


def test_runner_refuses_a_selector_without_look_ahead(export_dir, tmp_path, capsys):
    """A selector.json without its look-ahead scan is refused, in one line."""
    bad = tmp_path / "export"
    shutil.copytree(export_dir, bad)
    side = json.loads((bad / "selector.json").read_text())
    del side["look_ahead"]
    (bad / "selector.json").write_text(json.dumps(side))
    with pytest.raises(SystemExit) as e:
        run_onnx.main(run_onnx.parse_args(["--export-dir", str(bad)]))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "look_ahead" in err[0], err


def test_runner_walks_in_plain_mujoco(export_dir):
    """The whole runner on flat ground: two fixed commands and the selector walk 2 s without a
    fall, at about the commanded speed."""
    for speed in (["--speed", "1.5"], ["--speed", "3.5"], []):
        out = run_onnx.run(run_onnx.parse_args(["--export-dir", str(export_dir), "--seconds", "2",
                                                *speed]))
        assert out["fell_at_s"] is None and math.isclose(out["seconds"], 2.0), out
        assert len(out["chosen_mps"]) == 5  # a decision every 0.4 s
        command = np.mean(out["chosen_mps"])
        assert 0.5 * command * 2.0 < out["distance_m"] < 1.2 * command * 2.0, out


def test_runner_refuses_other_experts(export_dir, tmp_path, capsys):
    """An expert that is not the file the selector was trained over is refused, in one line."""
    bad = tmp_path / "export"
    shutil.copytree(export_dir, bad)
    side = json.loads((bad / "expert_1.5.json").read_text())
    side["source"]["sha256"] = "0" * 64
    (bad / "expert_1.5.json").write_text(json.dumps(side))
    with pytest.raises(SystemExit) as e:
        run_onnx.main(run_onnx.parse_args(["--export-dir", str(bad)]))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "expert_1.5.json" in err[0], err


@pytest.mark.parametrize("argv", [["--seconds", "0"], ["--seconds", "nan"], ["--threads", "0"],
                                  ["--speed", "-1"], ["--start", "0", "0"]])
def test_runner_bad_flag_is_one_line(argv, tmp_path):
    """From the command line: exit 2, one `error:` line naming the flag, and no JAX imported."""
    script = str(REPO / "deploy" / "run_onnx.py")
    code = ("import runpy, sys\nsys.argv = ['run_onnx.py'] + sys.argv[1:]\n"
            f"try:\n    runpy.run_path({script!r}, run_name='__main__')\n"
            "finally:\n    assert 'jax' not in sys.modules\n")
    out = subprocess.run([sys.executable, "-c", code, "--export-dir", str(tmp_path), *argv],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert lines[0].startswith("error: ") and argv[0] in lines[0], lines
