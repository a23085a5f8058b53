"""assets/go1.xml: loads in MuJoCo and MJX, has the paper's numbers, collides only where it should,
and stands at the default pose under the env's PD."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import go1_env

# the paper's Table 3 (rad), per leg: hip, thigh, calf
TABLE3 = {"hip": (-1.047, 1.047), "thigh": (-0.663, 2.967), "calf": (-2.723, -0.838)}
TORQUE_LIMITS = {"hip": 23.7, "thigh": 23.7, "calf": 35.55}  # N m, Unitree URDF effort limits


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(go1_env.ASSET))


def test_loads_in_mujoco_and_mjx(model):
    assert (model.nq, model.nv, model.nu) == (19, 18, 12)  # free joint + 12 hinges, 12 motors
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    mx = mjx.put_model(model, impl="jax")
    assert mx.nq == 19 and mx.nu == 12
    assert np.allclose(np.asarray(mx.body_mass), model.body_mass)


def test_env_model_with_heightfield_loads_in_mjx(eval_terrain):
    m = go1_env.build_mj_model(go1_env.EnvConfig(terrain=eval_terrain.config), eval_terrain)
    assert m.nhfield == 1
    assert (m.hfield_ncol[0], m.hfield_nrow[0]) == eval_terrain.heights.shape
    mx = mjx.put_model(m, impl="jax")
    assert mx.nhfield == 1


def test_total_mass(model):
    assert model.body_subtreemass[model.body("trunk").id] == pytest.approx(12.74, abs=0.01)
    assert model.body_mass.sum() == pytest.approx(12.74, abs=0.01)


def test_joint_ranges_are_table3(model):
    names = [model.joint(j).name for j in range(1, model.njnt)]
    assert len(names) == 12
    for leg in go1_env.LEGS:
        for part, (lo, hi) in TABLE3.items():
            j = model.joint(f"{leg}_{part}_joint")
            assert model.jnt_limited[j.id], j.name
            assert tuple(model.jnt_range[j.id]) == pytest.approx((lo, hi), abs=1e-9), j.name


def test_joint_dynamics(model):
    """Armature 0.005 / 0.005 / 0.01 kg m^2 and friction loss 0.3 / 0.3 / 1.0 N m (hip / thigh /
    knee), no damping (the PD's Kd), on the 12 hinges only."""
    np.testing.assert_allclose(model.dof_armature[6:], np.tile([0.005, 0.005, 0.01], 4))
    np.testing.assert_allclose(model.dof_frictionloss[6:], np.tile([0.3, 0.3, 1.0], 4))
    assert np.all(model.dof_damping == 0.0)
    assert np.all(model.dof_armature[:6] == 0.0) and np.all(model.dof_frictionloss[:6] == 0.0)


def test_default_pose_lies_inside_the_joint_ranges(model):
    q = model.key("home").qpos[7:]
    assert np.all(q > model.jnt_range[1:, 0]) and np.all(q < model.jnt_range[1:, 1])


def test_actuator_ctrlrange(model):
    assert model.nu == 12
    for leg in go1_env.LEGS:
        for part, limit in TORQUE_LIMITS.items():
            a = model.actuator(f"{leg}_{part}")
            assert model.actuator_ctrllimited[a.id]
            assert tuple(model.actuator_ctrlrange[a.id]) == pytest.approx((-limit, limit), abs=1e-9)
            # the motor drives the joint of the same name, with unit gear
            assert model.actuator_trnid[a.id, 0] == model.joint(f"{leg}_{part}_joint").id
            assert model.actuator_gear[a.id, 0] == 1.0


def test_asset_geoms_cannot_collide_with_each_other(model):
    """In assets/go1.xml alone every geom has contype 0, so no pair of robot geoms can collide;
    the ones that can touch a terrain (conaffinity 1) are all spheres."""
    assert model.ngeom > 12
    assert np.all(model.geom_contype == 0)
    colliding = np.flatnonzero(model.geom_conaffinity)
    assert len(colliding) == 24  # 4 feet, 4 knees, 4 shins, 4 thighs, 4 hips, 4 trunk spheres
    assert np.all(model.geom_type[colliding] == mujoco.mjtGeom.mjGEOM_SPHERE)


def _collides(m, g1, g2) -> bool:
    return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))


@pytest.mark.parametrize("contacts, expected", [
    ("legs", 20), ("legs_shins", 24), ("feet", 4),
])
def test_no_self_collision_and_only_spheres_touch_terrain(eval_terrain, contacts, expected):
    cfg = go1_env.EnvConfig(terrain=eval_terrain.config, contacts=contacts)
    m = go1_env.build_mj_model(cfg, eval_terrain)
    terrain_geom = m.geom("terrain").id
    robot = [g for g in range(m.ngeom) if g != terrain_geom]
    assert m.npair == 0 and m.nexclude == 0  # no explicit pairs that would bypass the masks
    for a in robot:
        for b in robot:
            assert not _collides(m, a, b), (m.geom(a).name, m.geom(b).name)
    touching = [g for g in robot if _collides(m, g, terrain_geom)]
    assert len(touching) == expected
    for g in touching:
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE, m.geom(g).name
    names = {m.geom(g).name for g in touching}
    assert {f"{leg}_foot" for leg in go1_env.LEGS} <= names
    if contacts == "feet":
        assert not any(n.startswith("trunk") or n.endswith("knee") for n in names)
    else:  # thighs and hips can hit obstacles
        assert {f"{leg}_{part}" for leg in go1_env.LEGS for part in ("thigh", "hip")} <= names


def test_stands_at_default_pose_on_flat_ground(eval_env, flat_params, unbatch):
    """100 policy steps (2 s) of zero action under the env's PD on a 'flat' layout map."""
    n = 8  # the batch size of test_env.py, so that the compiled step is reused
    env = eval_env.env
    tiles = jnp.array([[0, 0], [3, 3], [6, 2], [1, 5], [2, 6], [5, 5], [4, 0], [6, 6]], jnp.int32)
    yaws = jnp.linspace(-3.0, 3.0, n)
    state = eval_env.reset_to(flat_params, jax.random.split(jax.random.key(3), n), tiles, yaws, jnp.zeros(n))
    action = jnp.zeros((n, go1_env.NUM_ACTIONS))
    for k in range(100):
        state = eval_env.step(flat_params, state, action)
        assert not np.any(state.terminated), f"fell at step {k}"
        assert not np.any(state.truncated)
        qpos = np.asarray(state.data.qpos)
        assert np.all(qpos[:, 2] > 0.2), f"trunk {qpos[:, 2]} m above the flat ground at step {k}"
        up_z = 1 - 2 * (qpos[:, 4] ** 2 + qpos[:, 5] ** 2)  # R[2, 2] of the quaternion (w, x, y, z)
        assert np.all(up_z > 0.9), f"up-vector z {up_z} at step {k}"
    assert np.all(np.asarray(state.step_count) == 100)  # never reset
    assert np.all(np.asarray(state.last_contact)), "not all four feet on the ground"
    # standing still: the trunk has settled, the joints sag a little under the weight (Kp 20), and
    # the torques are the PD law's at rest
    qpos, qvel = np.asarray(state.data.qpos), np.asarray(state.data.qvel)
    assert np.abs(qvel[:, :3]).max() < 0.05  # trunk m/s
    assert np.abs(qvel[:, 3:6]).max() < 0.1  # trunk rad/s
    assert np.abs(qvel[:, 6:]).max() < 0.25  # joints rad/s
    drift = np.linalg.norm(qpos[:, :2] - np.asarray(state.spawn_xy), axis=1)
    assert drift.max() < 0.15  # no walking away or sliding off (m)
    assert np.abs(qpos[:, 7:] - env.default_pose).max() < 0.35
    pd = env.cfg.kp * (env.default_pose - qpos[:, 7:]) - env.cfg.kd * qvel[:, 6:]
    np.testing.assert_allclose(np.asarray(state.torques), pd, atol=0.05)
    # no calf or trunk touches the ground
    assert np.all(np.asarray(state.metrics["reward/collision"]) == 0.0)

