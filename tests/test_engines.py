"""evaluate.py's two physics engines: MJX and plain MuJoCo (`dual_layer.routes.MujocoEngine`,
`--engine mujoco`) build the same observation from the same state and walk alike on a plane; a
reset plain-MuJoCo engine walks as a new one; the flag and the engine refuse what they cannot
run."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import evaluate
import go1_env
import terrain as T
from conftest import REPO
from dual_layer import routes

N = 8  # robots: test_env.py's batch, so that a whole-suite run compiles the MJX step once
STEPS = 50  # 1 s
HEADINGS = np.linspace(-0.5, 0.5, N)
# Bounds of the largest MJX-vs-MuJoCo gap over STEPS steps of `sine_action`: trunk height, trunk
# xy (m), joint angles (rad). Measured: 5.5 mm, 4.9 mm, 0.036 rad; with the PD torques' sign
# flipped in the engine 0.21 m, 40 m, 3.0 rad; with 4 physics substeps per policy step instead
# of 5, 2.3 cm, 2.5 cm, 0.20 rad.
HEIGHT_TOL, XY_TOL, JOINT_TOL = 0.01, 0.01, 0.08


def with_map_axis(tree):
    """A batch of robots [N, ...] as the engine's [maps = 1, N, ...]."""
    return jax.tree.map(lambda x: x[None], tree)


@pytest.fixture(scope="module")
def plane(eval_env, flat_params, flat_terrain):
    """The eval env (nominal robot, no noise) on the flat map, and the mujoco engine on the same
    map: N robots standing in the default pose on the first column's tiles and one more, facing
    HEADINGS."""
    tiles = jnp.array([[0, j] for j in range(7)] + [[3, 3]], jnp.int32)
    start = eval_env.reset_to(flat_params, jax.random.split(jax.random.key(0), N), tiles,
                              HEADINGS, jnp.zeros(N))
    return {"start": start, "params": routes.stack_params([flat_params]),
            "engine": routes.MujocoEngine(eval_env.env, [flat_terrain], N, workers=2)}


def sine_action(k: int) -> jax.Array:
    """[N, 12]: thighs and calves swing in opposition at 1.5 Hz (the trunk bobs up and down),
    each robot at its own amplitude; the odd robots also rock their hips at 1 Hz."""
    t = k * 0.02
    amplitude = np.linspace(0.2, 0.6, N)[:, None]
    a = np.zeros((N, 12), np.float32)
    a[:, 1::3] = amplitude * np.sin(2 * np.pi * 1.5 * t)
    a[:, 2::3] = -amplitude * np.sin(2 * np.pi * 1.5 * t)
    a[1::2, 0::3] = 0.3 * np.sin(2 * np.pi * 1.0 * t)
    return jnp.asarray(a)


def test_both_engines_build_the_same_observation_from_the_same_state(eval_env, flat_params,
                                                                       plane):
    """An MJX step's qpos / qvel, put into the MjData and read back as the mujoco engine reads
    them, give finish_step the MJX step's observation, and MuJoCo's collider sees the same feet
    on the ground as MJX's."""
    engine = plane["engine"]
    before = plane["start"]
    for k in range(10):
        before = eval_env.step(flat_params, before, sine_action(k))
    action = sine_action(10)
    after = eval_env.step(flat_params, before, action)
    qpos, qvel = np.asarray(after.data.qpos, np.float64), np.asarray(after.data.qvel, np.float64)
    for n, data in enumerate(engine.datas):
        data.qpos[:], data.qvel[:] = qpos[n], qvel[n]
        mujoco.mj_forward(engine.models[0], data)
    read = lambda field: np.stack([getattr(d, field) for d in engine.datas])[None]  # noqa: E731
    touching = np.stack([engine.touching(d) for d in engine.datas])[None]
    mine = engine.finish(plane["params"], with_map_axis(before), action[None],
                         read("qpos").astype(np.float32), read("qvel").astype(np.float32),
                         np.asarray(after.torques)[None], touching)
    np.testing.assert_allclose(np.asarray(mine.obs[0]), np.asarray(after.obs), atol=1e-6)
    assert np.abs(np.asarray(after.obs)[:, 48:]).max() > 0.1  # the height scan is not all 0
    assert np.asarray(after.last_contact).all()  # standing: every foot down in MJX ...
    np.testing.assert_array_equal(np.asarray(mine.last_contact[0]),  # ... and in MuJoCo
                                  np.asarray(after.last_contact))
    assert not np.asarray(mine.terminated).any()


def test_both_engines_walk_alike_on_a_plane(eval_env, flat_params, plane):
    """The same start and actions for 1 s: trunk and joints stay within HEIGHT_TOL, XY_TOL and
    JOINT_TOL of each other (the solvers differ: 1 MJX iteration, 100 in plain MuJoCo)."""
    engine, params = plane["engine"], plane["params"]
    mjx_state, mujoco_state = plane["start"], with_map_axis(plane["start"])
    gap = np.zeros(3)
    for k in range(STEPS):
        mjx_state = eval_env.step(flat_params, mjx_state, sine_action(k))
        mujoco_state = engine.step(params, mujoco_state, sine_action(k)[None])
        a, b = np.asarray(mjx_state.data.qpos), np.asarray(mujoco_state.data.qpos[0])
        gap = np.maximum(gap, [np.abs(a[:, 2] - b[:, 2]).max(), np.abs(a[:, :2] - b[:, :2]).max(),
                               np.abs(a[:, 7:] - b[:, 7:]).max()])
    print(f"largest gap: trunk height {gap[0]:.4f} m, xy {gap[1]:.4f} m, joints {gap[2]:.4f} rad")
    assert gap[0] < HEIGHT_TOL and gap[1] < XY_TOL and gap[2] < JOINT_TOL, gap
    assert (np.asarray(mujoco_state.data.qpos[..., 2]) > 0.2).all()  # still standing after 1 s
    assert not np.asarray(mujoco_state.terminated).any()
    assert np.asarray(mujoco_state.step_count).tolist() == [[STEPS] * N]


def test_a_reset_engine_walks_as_a_new_one(plane):
    """engine.reset() leaves no trace of the last episode (the solver's warm start included): the
    same start and actions after a reset give the same states bit for bit, as the noise seeds of
    one routes.run_rollout need."""
    engine, params = plane["engine"], plane["params"]
    fresh = mujoco.MjData(engine.models[0])
    walks = []
    for _ in range(2):
        engine.reset()
        for data in engine.datas:
            np.testing.assert_array_equal(data.qacc_warmstart, fresh.qacc_warmstart)
            assert data.time == fresh.time
        state = with_map_axis(plane["start"])
        for k in range(3):
            state = engine.step(params, state, sine_action(k)[None])
        walks.append(np.asarray(state.data.qpos))
        assert np.abs(np.stack([d.qacc_warmstart for d in engine.datas])).max() > 0
    np.testing.assert_array_equal(walks[0], walks[1])


def test_the_mujoco_engine_refuses_a_randomised_robot():
    cfg = go1_env.EnvConfig(tier=2.5, terrain=T.TerrainConfig(layout="flat"), randomize="uniform")
    terrain = T.make_terrain(cfg.terrain)
    with pytest.raises(go1_env.EnvError, match="randomize 'off'.*not randomize 'uniform'"):
        routes.MujocoEngine(go1_env.Go1Env(cfg, terrain), [terrain], 1)


def test_engine_flag(capsys):
    args = evaluate.parse_args(["--engine", "mujoco", "--workers", "3"])
    assert args.engine == "mujoco" and args.workers == 3
    assert str(evaluate.out_dir(args)) == "results/mujoco"
    assert str(evaluate.out_dir(evaluate.parse_args([]))) == "results"
    assert str(evaluate.out_dir(evaluate.parse_args(["--engine", "mujoco", "--out", "x"]))) == "x"
    with pytest.raises(SystemExit) as e:
        evaluate.parse_args(["--engine", "bogus"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("error: ") and "--engine" in err[0] and "'mujoco'" in err[0]


def test_engine_flag_refused_in_a_real_process(tmp_path):
    run = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--engine", "bogus"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert run.returncode == 2 and len(lines) == 1, run.stderr
    assert lines[0] == ("error: invalid choice 'bogus' for argument '--engine'. Expected one of "
                        "('mjx', 'mujoco').")
    assert not list(tmp_path.iterdir())
