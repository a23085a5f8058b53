"""go1_env.py: jitted reset/step on every terrain type, the observation's height scan against numpy,
each reward term against a hand-computed case, termination / truncation / auto-reset, commands and
the terrain curriculum."""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy import ndimage

import go1_env
import terrain as T
from go1_env import EnvError

N = 8


def _keys(seed, n=N):
    return jax.random.split(jax.random.key(seed), n)


def _quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _with_qpos(state, qpos):
    return state.replace(data=state.data.replace(qpos=jnp.asarray(qpos, jnp.float32)))


@pytest.fixture(scope="module")
def eval_start(eval_env, choose_tiles):
    """8 robots on the eval map, 2 on a tile of each paper type, and their reset state."""
    tiles = choose_tiles(eval_env.terrain.tile_types, T.PAPER_TYPES, 2)
    yaws = jnp.linspace(-3.0, 3.0, N)
    vxs = jnp.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, -1.0])
    state = eval_env.reset_to(eval_env.params, _keys(0), jnp.asarray(tiles), yaws, vxs)
    return tiles, state


# ----------------------------------------------------------------------------------------------
# reset / step
# ----------------------------------------------------------------------------------------------

def _check_state_shapes(state):
    """A batch of N robots: the documented shape of each State field, all of it finite."""
    chex.assert_shape([state.obs, state.final_obs], (N, go1_env.OBS_SIZE))
    chex.assert_shape([state.last_action, state.last_dof_vel, state.torques], (N, go1_env.NUM_ACTIONS))
    chex.assert_shape([state.reward, state.terminated, state.truncated, state.step_count,
                       state.noise_level], (N,))
    chex.assert_shape([state.feet_air_time, state.last_contact], (N, 4))
    chex.assert_shape([state.command], (N, 3))
    chex.assert_shape([state.tile, state.spawn_xy], (N, 2))
    chex.assert_shape([state.dynamics.friction, state.dynamics.kp, state.dynamics.delay], (N,))
    chex.assert_shape([state.dynamics.strength, state.dynamics.link_scale], (N, 12))
    chex.assert_tree_all_finite([state.obs, state.final_obs, state.reward, state.data.qpos])


def test_reset_to_spawns_on_each_terrain_type(eval_env, eval_start, np_height):
    tiles, state = eval_start
    env, t = eval_env.env, eval_env.terrain
    assert state.obs.shape == (N, go1_env.OBS_SIZE)
    assert np.all(np.isfinite(np.asarray(state.obs)))
    types = [int(t.tile_types[i, j]) for i, j in tiles]
    assert sorted(set(types)) == sorted(T.PAPER_TYPES)
    qpos = np.asarray(state.data.qpos)
    for k, (i, j) in enumerate(tiles):
        # within the jitter of the tile's centre, facing the commanded heading
        assert np.abs(qpos[k, :2] - t.tile_centers[i, j]).max() <= env.cfg.spawn_jitter + 1e-5
        np.testing.assert_allclose(qpos[k, :2], np.asarray(state.spawn_xy[k]), atol=1e-6)
        yaw = float(state.heading[k])
        np.testing.assert_allclose(qpos[k, 3:7], _quat(yaw), atol=1e-6)
        # spawn_height above the highest ground under the footprint
        c, s = math.cos(yaw), math.sin(yaw)
        fp = go1_env._FOOTPRINT
        under = qpos[k, :2] + np.stack([c * fp[:, 0] - s * fp[:, 1], s * fp[:, 0] + c * fp[:, 1]], -1)
        ground = np_height(t.heights, t.origin, t.scale, under).max()
        assert qpos[k, 2] - ground == pytest.approx(env.cfg.spawn_height, abs=1e-4)
        np.testing.assert_allclose(qpos[k, 7:], env.default_pose)
    assert np.all(np.asarray(state.step_count) == 0)
    assert not np.any(np.asarray(state.terminated) | np.asarray(state.truncated))


def test_step_on_each_terrain_type_is_finite(eval_env, eval_start):
    _, state = eval_start
    key = jax.random.key(5)
    for _ in range(10):
        key, k = jax.random.split(key)
        state = eval_env.step(eval_env.params, state, 0.5 * jax.random.normal(k, (N, go1_env.NUM_ACTIONS)))
        assert state.obs.shape == (N, go1_env.OBS_SIZE)
        assert np.all(np.isfinite(np.asarray(state.obs)))
        assert np.all(np.isfinite(np.asarray(state.reward))) and np.all(np.asarray(state.reward) >= 0)
        assert np.all(np.isfinite(np.asarray(state.data.qpos)))
    assert np.all(np.asarray(state.step_count) == 10)  # nobody fell in 0.2 s of small random actions


def test_step_metrics_are_the_weighted_terms(eval_env, eval_start):
    env = eval_env.env
    _, state = eval_start
    action = jnp.tile(jnp.linspace(-1.0, 1.0, 12), (N, 1))
    out = eval_env.step(eval_env.params, state, action)
    dt = env.cfg.ctrl_dt
    w = env.cfg.reward_scales
    assert w.tracking_lin_vel == 1.5  # tier 2.5's weights (TIER_REWARDS)
    m = {k: np.asarray(v) for k, v in out.metrics.items()}
    # last_action was 0 at reset
    np.testing.assert_allclose(m["reward/action_rate"], w.action_rate * dt * np.sum(np.asarray(action) ** 2, -1),
                               rtol=1e-5)
    np.testing.assert_allclose(m["reward/torques"], w.torques * dt * np.sum(np.asarray(out.torques) ** 2, -1),
                               rtol=1e-5)
    total = sum(m[f"reward/{n}"] for n in go1_env.REWARD_TERMS)
    np.testing.assert_allclose(np.asarray(out.reward), np.maximum(total, 0.0), rtol=1e-5, atol=1e-8)
    assert np.all(np.abs(np.asarray(out.torques)) <= env.torque_limit + 1e-5)
    np.testing.assert_allclose(np.asarray(out.last_action), np.asarray(action))
    np.testing.assert_allclose(np.asarray(out.obs)[:, 36:48], np.asarray(action))  # last action in obs


def test_a_compiled_step_runs_on_another_seed_without_recompiling(eval_env, eval_start):
    _, state = eval_start
    eval_env.step(eval_env.params, state, jnp.zeros((N, 12)))
    n_compiled = eval_env.step.jitted._cache_size()
    params1 = eval_env.env.make_params(T.make_terrain(T.TerrainConfig(layout="eval", seed=1)))
    out = eval_env.step(params1, state, jnp.zeros((N, 12)))
    assert eval_env.step.jitted._cache_size() == n_compiled
    assert np.all(np.isfinite(np.asarray(out.obs)))
    assert not np.array_equal(np.asarray(params1.heights), np.asarray(eval_env.params.heights))


def test_train_reset_and_step(train_env):
    env = train_env.env
    state = train_env.reset(train_env.params, _keys(1))
    _check_state_shapes(state)
    tiles = np.asarray(state.tile)
    assert np.all((tiles[:, 0] >= 0) & (tiles[:, 0] <= env.cfg.max_init_level))
    assert np.all((tiles[:, 1] >= 0) & (tiles[:, 1] < 10))
    vx = np.asarray(state.command)[:, 0]
    lo, hi = env.cfg.commands
    assert np.all((vx >= lo) & (vx <= hi))
    assert np.all((vx == 0) | (np.abs(vx) >= env.cfg.min_command))
    assert np.all(np.asarray(state.command)[:, 1] == 0.0)  # vy = 0
    assert np.abs(np.asarray(state.command)[:, 2]).max() < 1e-6  # yaw rate 0 at the spawn heading
    out = train_env.step(train_env.params, state, jnp.zeros((N, 12)))
    _check_state_shapes(out)
    chex.assert_trees_all_equal_shapes_and_dtypes(out, state)  # step keeps the pytree's layout


def test_handover_starts(train_env):
    """start_speed_max: a share of the fresh episodes (reset and the auto-reset) start with the trunk
    moving forward along the heading; the other draws are those of a config without them. None is
    the tier's recipe (TIER_START_SPEED)."""
    n = 64
    assert go1_env.EnvConfig(tier=2.5).start_speed_max is None
    assert go1_env.EnvConfig(tier=2.5).start_speed_top == 3.5
    assert go1_env.EnvConfig(tier=3.5).start_speed_top == 0.0
    cfg = dataclasses.replace(train_env.env.cfg, start_speed_max=2.0, start_speed_fraction=0.5)
    env = go1_env.Go1Env(cfg, train_env.terrain)
    keys = jax.random.split(jax.random.key(11), n)
    rest = train_env.reset(train_env.params, keys)
    np.testing.assert_array_equal(np.asarray(rest.data.qvel), 0.0)
    moving = jax.jit(jax.vmap(env.reset, (None, 0)))(train_env.params, keys)
    for name in ("tile", "heading", "command"):
        np.testing.assert_array_equal(np.asarray(getattr(moving, name)), np.asarray(getattr(rest, name)))
    again = jax.jit(jax.vmap(env.reset_where, (None, 0, 0)))(train_env.params, moving, jnp.ones(n, bool))
    for state in (moving, again):
        v = np.asarray(state.data.qvel)[:, :2]
        yaw = np.asarray(state.heading)
        forward = v[:, 0] * np.cos(yaw) + v[:, 1] * np.sin(yaw)
        np.testing.assert_allclose(v[:, 0] * -np.sin(yaw) + v[:, 1] * np.cos(yaw), 0.0, atol=1e-5)  # no sideways speed
        assert np.all((forward >= 0) & (forward <= 2.0))
        assert 0.25 < np.mean(forward > 0) < 0.75  # about half of the episodes
        # the observation shows the motion: base linear velocity x2 in the body frame
        np.testing.assert_allclose(np.asarray(state.obs)[:, 0], 2.0 * forward, atol=0.25)
    # reset_to (evaluation's handover report) takes the speed as given
    placed = jax.jit(lambda k: env.reset_to(train_env.params, k, jnp.array([1, 2]), 0.7, 0.5, v0=1.5))(keys[0])
    np.testing.assert_allclose(np.asarray(placed.data.qvel)[:2], [1.5 * np.cos(0.7), 1.5 * np.sin(0.7)], rtol=1e-6)
    with pytest.raises(go1_env.EnvError, match="start-speed-fraction"):
        go1_env.check_ranges(dataclasses.replace(cfg, start_speed_fraction=1.5))


def test_observation_noise_is_legged_gyms(train_env, np_scan, unbatch):
    """Default noise_level 1: uniform noise of legged_gym's scales; commands and actions clean."""
    env = train_env.env
    state = train_env.reset(train_env.params, _keys(2))
    obs = np.asarray(state.obs)
    np.testing.assert_array_equal(obs[:, 9:12], np.asarray(state.command) * env.command_scale)
    np.testing.assert_array_equal(obs[:, 36:48], 0.0)
    # the robot is at rest at the default pose: what is left is noise of legged_gym's scales
    # (times the observation scales)
    for part, bound in [(slice(0, 3), 0.1 * 2.0), (slice(3, 6), 0.2 * 0.25), (slice(12, 24), 0.01),
                        (slice(24, 36), 1.5 * 0.05)]:
        dev = np.abs(obs[:, part])
        assert 0.3 * bound < dev.max() <= bound + 1e-6, (part, dev.max())
    dev = np.abs(obs[:, 6:9] - [0.0, 0.0, -1.0])  # gravity, noise 0.05
    assert 0.3 * 0.05 < dev.max() <= 0.05 + 1e-6
    t = train_env.terrain
    clean = np.stack([np_scan(t.heights, t.origin, t.scale, q) for q in np.asarray(state.data.qpos)])
    dev = obs[:, 48:] / 5.0 - clean
    assert np.abs(dev).max() <= 0.1 + 1e-5  # heights: 0.1 m
    assert np.abs(dev).max() > 0.05 and abs(dev.mean()) < 0.01  # there is noise, and it is centred


def test_noise_level_drawn_per_episode(train_env, np_scan):
    """noise_level_min: each episode (reset and reset_where) draws its own noise scale in
    [noise_level_min, noise_level], and its observations carry noise of that scale; the default
    config gives every episode noise_level and leaves the other draws as they were."""
    n = 64
    keys = jax.random.split(jax.random.key(5), n)
    fixed = train_env.reset(train_env.params, keys)
    np.testing.assert_array_equal(np.asarray(fixed.noise_level), 1.0)
    cfg = dataclasses.replace(train_env.env.cfg, noise_level_min=0.0)
    env = go1_env.Go1Env(cfg, train_env.terrain)
    drawn = jax.jit(jax.vmap(env.reset, (None, 0)))(train_env.params, keys)
    again = jax.jit(jax.vmap(env.reset_where, (None, 0, 0)))(train_env.params, drawn, jnp.ones(n, bool))
    t = train_env.terrain
    for state in (drawn, again):
        level = np.asarray(state.noise_level)
        assert level.min() >= 0.0 and level.max() <= 1.0 and level.min() < 0.2 and level.max() > 0.8
        clean = np.stack([np_scan(t.heights, t.origin, t.scale, q) for q in np.asarray(state.data.qpos)])
        dev = np.abs(np.asarray(state.obs)[:, 48:] / 5.0 - clean).max(axis=1)  # height noise: 0.1 m x level
        assert np.all(dev <= 0.1 * level + 1e-5)
        assert np.all(dev >= 0.05 * level - 1e-5)  # 187 uniform draws: the largest is near the bound
    np.testing.assert_array_equal(np.asarray(drawn.tile), np.asarray(fixed.tile))
    np.testing.assert_array_equal(np.asarray(drawn.data.qpos), np.asarray(fixed.data.qpos))
    with pytest.raises(EnvError, match="noise_level_min 1.5 must not exceed noise_level 1.0"):
        dataclasses.replace(train_env.env.cfg, noise_level_min=1.5)
    for bad in (dict(noise_level_min=-0.1), dict(noise_level=-1.0), dict(noise_level=float("nan"))):
        with pytest.raises(EnvError, match="--noise-level"):
            go1_env.check_ranges(dataclasses.replace(train_env.env.cfg, **bad))


# ----------------------------------------------------------------------------------------------
# height scan
# ----------------------------------------------------------------------------------------------

def test_height_scan_in_reset_obs_matches_numpy(eval_env, eval_start, np_scan):
    """The spawn points look onto pyramid faces, cuboids and stones of the real map."""
    _, state = eval_start
    t = eval_env.terrain
    obs = np.asarray(state.obs)
    for k, q in enumerate(np.asarray(state.data.qpos)):
        np.testing.assert_allclose(obs[k, 48:235] / 5.0, np_scan(t.heights, t.origin, t.scale, q),
                                   atol=2e-5)


def _observe(compiled, params, qpos):
    return np.asarray(compiled.observe(params, jnp.asarray(qpos, jnp.float32), jnp.zeros(18), jnp.zeros(3),
                                       jnp.zeros(12), jax.random.key(0), compiled.env.cfg.noise_level))


def test_height_scan_on_a_known_slope(eval_env):
    """A plane h = 0.2 x - 0.1 y + c replaces the map: the scan is analytic, and its x-major order and
    yaw rotation are pinned by the two different gradients."""
    env, params = eval_env.env, eval_env.params
    nx, ny = params.heights.shape
    ox, oy = np.asarray(params.origin, np.float64)
    xs, ys = ox + np.arange(nx) * env.scale, oy + np.arange(ny) * env.scale
    x0, y0, yaw, z = 20.3, 30.1, 0.7, 0.55
    c0 = -(0.2 * x0 - 0.1 * y0)
    plane = (0.2 * xs[:, None] - 0.1 * ys[None, :] + c0).astype(np.float32)
    qpos = np.r_[x0, y0, z, _quat(yaw), env.default_pose]
    scan = _observe(eval_env, params.replace(heights=jnp.asarray(plane)), qpos)[48:]
    px, py = np.meshgrid(np.linspace(-0.8, 0.8, 17), np.linspace(-0.5, 0.5, 11), indexing="ij")
    px, py = px.ravel(), py.ravel()
    wx = x0 + np.cos(yaw) * px - np.sin(yaw) * py
    wy = y0 + np.sin(yaw) * px + np.cos(yaw) * py
    expected = np.clip(z - 0.5 - (0.2 * wx - 0.1 * wy + c0), -1, 1)
    assert np.ptp(expected) > 0.2
    np.testing.assert_allclose(scan / 5.0, expected, atol=2e-5)
    # the point straight ahead at +0.8 m (index 16 * 11 + 5) sees the ground 0.8 m along the heading
    ahead = 0.2 * (x0 + 0.8 * np.cos(yaw)) - 0.1 * (y0 + 0.8 * np.sin(yaw)) + c0
    assert scan[16 * 11 + 5] / 5.0 == pytest.approx(z - 0.5 - ahead, abs=2e-5)


def test_height_scan_at_an_obstacle_edge(eval_env, np_scan):
    """A robot 0.3 m in front of a cuboid's -x face, on the real map."""
    env, params, t = eval_env.env, eval_env.params, eval_env.terrain
    i, j = map(int, np.argwhere(t.tile_types == T.OBSTACLES)[0])
    n = 80
    b = 60
    block = t.heights[b + i * n:b + (i + 1) * n, b + j * n:b + (j + 1) * n]
    labels, _ = ndimage.label(block > 0)
    sx, sy = ndimage.find_objects(labels)[0]
    face_x = t.origin[0] + (b + i * n + sx.start) * t.scale  # first raised vertex
    mid_y = t.origin[1] + (b + j * n + (sy.start + sy.stop - 1) / 2) * t.scale
    top = float(block[sx.start, sy.start])
    qpos = np.r_[face_x - 0.3, mid_y, 0.34, _quat(0.2), env.default_pose]
    scan = _observe(eval_env, params, qpos)[48:] / 5.0
    expected = np_scan(t.heights, t.origin, t.scale, qpos)
    assert np.ptp(expected) > 0.5 * top - 1e-6  # the scan does cross the edge
    np.testing.assert_allclose(scan, expected, atol=2e-5)


# ----------------------------------------------------------------------------------------------
# reward terms (unscaled), hand-computed
# ----------------------------------------------------------------------------------------------

def test_reward_tracking_lin_vel():
    r = go1_env.reward_tracking_lin_vel(jnp.array([1.0, 0.5, 0.2]), jnp.array([0.8, 0.1, 7.0]), 0.25)
    assert float(r) == pytest.approx(math.exp(-(0.2 ** 2 + 0.4 ** 2) / 0.25), rel=1e-6)  # v_z ignored


def test_reward_tracking_ang_vel():
    r = go1_env.reward_tracking_ang_vel(jnp.array([1.0, 0.0, 0.2]), jnp.array([3.0, -2.0, -0.3]), 0.25)
    assert float(r) == pytest.approx(math.exp(-1.0), rel=1e-6)  # (0.2 + 0.3)^2 / 0.25 = 1


def test_reward_lin_vel_z_and_ang_vel_xy():
    assert float(go1_env.reward_lin_vel_z(jnp.array([5.0, 5.0, 0.3]))) == pytest.approx(0.09, rel=1e-6)
    assert float(go1_env.reward_ang_vel_xy(jnp.array([0.1, -0.2, 5.0]))) == pytest.approx(0.05, rel=1e-6)


def test_reward_torques():
    tau = jnp.array([1.0, -2.0, 3.0] + [0.0] * 9)
    assert float(go1_env.reward_torques(tau)) == pytest.approx(14.0)


def test_reward_dof_acc():
    last = jnp.zeros(12).at[0].set(1.0).at[5].set(-0.5)
    now = jnp.zeros(12).at[0].set(0.8)
    # ((1 - 0.8) / 0.02)^2 + ((-0.5 - 0) / 0.02)^2 = 100 + 625
    assert float(go1_env.reward_dof_acc(last, now, 0.02)) == pytest.approx(725.0, rel=1e-5)


def test_reward_feet_air_time():
    air = jnp.array([0.3, 0.6, 0.1, 0.7])
    first = jnp.array([True, True, False, False])
    r = go1_env.reward_feet_air_time(air, first, jnp.array([1.0, 0.0, 0.0]), 0.5)
    assert float(r) == pytest.approx((0.3 - 0.5) + (0.6 - 0.5), abs=1e-6)
    # zero when |cmd_xy| <= 0.1, whatever the yaw command
    r0 = go1_env.reward_feet_air_time(air, first, jnp.array([0.05, 0.05, 1.0]), 0.5)
    assert float(r0) == 0.0
    r1 = go1_env.reward_feet_air_time(air, first, jnp.array([0.0, 0.2, 0.0]), 0.5)
    assert float(r1) == pytest.approx(-0.1, abs=1e-6)


def test_reward_collision_and_action_rate():
    assert float(go1_env.reward_collision(jnp.array([True, False, True, True]))) == 3.0
    a0 = jnp.zeros(12).at[3].set(0.5)
    a1 = jnp.zeros(12).at[3].set(-0.5).at[11].set(2.0)
    assert float(go1_env.reward_action_rate(a0, a1)) == pytest.approx(1.0 + 4.0)


def test_update_air_time():
    air = jnp.array([0.0, 0.1, 0.2, 0.3])
    last = jnp.array([False, False, True, False])
    contact = jnp.array([True, False, False, False])
    air_now, first, air_next, new_last = go1_env.update_air_time(air, last, contact, 0.02)
    np.testing.assert_allclose(np.asarray(air_now), [0.02, 0.12, 0.22, 0.32], rtol=1e-6)
    # contact filter: touches now (foot 0) or touched last step (foot 2); first contact needs air time
    np.testing.assert_array_equal(np.asarray(first), [False, False, True, False])
    np.testing.assert_allclose(np.asarray(air_next), [0.0, 0.12, 0.0, 0.32], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(new_last), np.asarray(contact))  # the raw contact


def test_pd_torque_is_clipped(eval_env):
    env = eval_env.env
    qpos = jnp.concatenate([jnp.zeros(7), jnp.asarray(env.default_pose)])
    qvel = jnp.zeros(18).at[6].set(2.0)
    target = jnp.asarray(env.default_pose).at[0].add(0.1).at[2].add(-5.0)
    tau = np.asarray(env.pd_torque(target, qpos, qvel, env.nominal_dynamics()))
    assert tau[0] == pytest.approx(20.0 * 0.1 - 0.5 * 2.0, rel=1e-5)
    assert tau[2] == pytest.approx(-35.55)  # -100 N m clipped to the calf limit
    np.testing.assert_allclose(tau[3:], 0.0, atol=1e-6)


def test_pd_torque_follows_the_torque_speed_curve(eval_env):
    """In the direction of motion the torque limit is full up to full_torque_speed of the joint's
    speed limit, then falls linearly to 0 at the limit; braking torque keeps the full limit; the
    episode's Kp, Kd and strength factors scale the law and strength the limits."""
    env = eval_env.env
    limit, wmax, f = env.torque_limit, env.speed_limit, env.cfg.full_torque_speed
    assert list(wmax[:3]) == pytest.approx([30.1, 30.1, 20.06])
    qpos = jnp.concatenate([jnp.zeros(7), jnp.asarray(env.default_pose)])
    nominal = env.nominal_dynamics()

    def tau(speed_share, push):  # every joint moving at +speed_share of its limit, pushed hard
        qvel = jnp.zeros(18).at[6:].set(speed_share * wmax)
        target = jnp.asarray(env.default_pose) + push
        return np.asarray(env.pd_torque(target, qpos, qvel, nominal))

    np.testing.assert_allclose(tau(0.0, 10.0), limit, rtol=1e-6)  # at rest: the full limit
    np.testing.assert_allclose(tau(f, 10.0), limit, rtol=1e-5)  # full up to f of the limit
    np.testing.assert_allclose(tau(0.75, 10.0), limit * (1 - 0.75) / (1 - f), rtol=1e-4)
    np.testing.assert_allclose(tau(1.0, 10.0), 0.0, atol=1e-5)  # no torque at the speed limit
    np.testing.assert_allclose(tau(1.2, 10.0), 0.0, atol=1e-5)
    np.testing.assert_allclose(tau(1.0, -10.0), -limit, rtol=1e-6)  # braking: the full limit
    np.testing.assert_allclose(tau(-1.0, 10.0), limit, rtol=1e-6)
    weak = nominal.replace(strength=jnp.full(12, 0.9), kp=jnp.asarray(1.1), kd=jnp.asarray(0.8))
    qvel = jnp.zeros(18).at[6].set(1.0)
    target = jnp.asarray(env.default_pose).at[0].add(0.1)
    got = np.asarray(env.pd_torque(target, qpos, qvel, weak))
    assert got[0] == pytest.approx(0.9 * (20.0 * 1.1 * 0.1 - 0.5 * 0.8 * 1.0), rel=1e-5)
    got = np.asarray(env.pd_torque(jnp.asarray(env.default_pose) + 10.0, qpos, jnp.zeros(18), weak))
    np.testing.assert_allclose(got, 0.9 * limit, rtol=1e-6)


def test_substep_torque_keeps_the_last_targets_during_the_delay(eval_env, eval_start):
    """An episode with a delay of d substeps drives its motors with the last step's targets in
    substeps 0..d-1 and with the new ones from substep d on."""
    env = eval_env.env
    state = jax.tree.map(lambda x: x[0], eval_start[1])
    state = state.replace(last_action=jnp.full(12, 0.4),
                          dynamics=state.dynamics.replace(delay=jnp.asarray(2, jnp.int32)))
    _, target = env.motor_targets(jnp.full(12, -0.4))
    q, qd = state.data.qpos, state.data.qvel
    old = env.pd_torque(jnp.asarray(env.default_pose) + 0.25 * 0.4, q, qd, state.dynamics)
    new = env.pd_torque(target, q, qd, state.dynamics)
    for i, want in ((0, old), (1, old), (2, new), (4, new)):
        np.testing.assert_allclose(np.asarray(env.substep_torque(state, target, i, q, qd)), want)
    assert not np.allclose(np.asarray(old), np.asarray(new))


def test_dynamics_draws(train_env, eval_env):
    """'uniform' draws every field inside its EnvConfig range, independently per episode; 'off' is
    the nominal robot; 'edges' the harder end of every range, pushes on."""
    env = train_env.env
    cfg = env.cfg
    assert cfg.randomize == "uniform"
    d = jax.vmap(env.sample_dynamics)(jax.random.split(jax.random.key(0), 512))
    for field, (lo, hi) in (("friction", cfg.ground_friction), ("trunk_mass", cfg.trunk_added_mass),
                            ("link_scale", cfg.link_mass_scale), ("kp", cfg.kp_scale),
                            ("kd", cfg.kd_scale), ("strength", cfg.motor_strength),
                            ("joint_friction", cfg.joint_friction_scale),
                            ("armature", cfg.armature_scale)):
        x = np.asarray(getattr(d, field))
        assert x.min() >= lo and x.max() <= hi, field
        assert x.max() - x.min() > 0.8 * (hi - lo), field  # spread over the range
    com = np.asarray(d.trunk_com)
    assert np.abs(com).max() <= cfg.trunk_com_offset and com.std(0).min() > 0.02
    delay = np.asarray(d.delay)
    assert set(delay.tolist()) == set(range(cfg.n_substeps + 1))  # 0..5 substeps = 0..0.02 s
    assert np.asarray(d.push).all()
    assert abs(np.corrcoef(np.asarray(d.friction), np.asarray(d.trunk_mass))[0, 1]) < 0.15
    # reset draws them per episode
    state = train_env.reset(train_env.params, _keys(5))
    assert len(set(np.asarray(state.dynamics.friction).tolist())) == N
    nominal = eval_env.env.sample_dynamics(jax.random.key(0))
    chex.assert_trees_all_equal(nominal, eval_env.env.nominal_dynamics())
    edges = go1_env.Go1Env(dataclasses.replace(cfg, randomize="edges"), train_env.terrain)
    e = edges.sample_dynamics(jax.random.key(0))
    assert float(e.friction) == pytest.approx(cfg.ground_friction[0])
    assert float(e.trunk_mass) == pytest.approx(cfg.trunk_added_mass[1])
    assert np.all(np.asarray(e.strength) == np.float32(cfg.motor_strength[0]))
    assert float(e.kp) == pytest.approx(cfg.kp_scale[0]) and int(e.delay) == cfg.n_substeps
    assert bool(e.push) and bool(e.edges) and not bool(nominal.edges) and not np.asarray(d.edges).any()


def test_edges_share_mixes_the_edges_robot_into_uniform_draws(train_env):
    """With edges_share p, a share p of 'uniform' episodes gets the 'edges' robot, whole; the others
    keep the draws they get with p = 0."""
    cfg = train_env.env.cfg
    keys = jax.random.split(jax.random.key(1), 2000)
    plain = jax.vmap(train_env.env.sample_dynamics)(keys)
    mixed_env = go1_env.Go1Env(dataclasses.replace(cfg, edges_share=0.25), train_env.terrain)
    mixed = jax.vmap(mixed_env.sample_dynamics)(keys)
    e = mixed_env.edges_dynamics()
    at_edges = np.asarray(mixed.friction) == np.float32(cfg.ground_friction[0])
    assert 0.21 < at_edges.mean() < 0.29
    np.testing.assert_array_equal(np.asarray(mixed.edges), at_edges)
    for field in ("trunk_mass", "kp", "kd", "joint_friction", "armature", "delay"):
        np.testing.assert_array_equal(np.asarray(getattr(mixed, field))[at_edges],
                                      np.asarray(getattr(e, field)), err_msg=field)
        np.testing.assert_array_equal(np.asarray(getattr(mixed, field))[~at_edges],
                                      np.asarray(getattr(plain, field))[~at_edges], err_msg=field)
    np.testing.assert_array_equal(np.asarray(mixed.strength)[at_edges],
                                  np.broadcast_to(np.asarray(e.strength), (at_edges.sum(), 12)))
    # each step reports whether its robot is the edges one (the command curriculum leaves it out)
    state = train_env.reset(train_env.params, _keys(7))
    flags = np.arange(N) % 2 == 0
    state = state.replace(dynamics=state.dynamics.replace(edges=jnp.asarray(flags)))
    out = train_env.step(train_env.params, state, jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(out.metrics["episode/edges"]), flags.astype(np.float32))
    with pytest.raises(go1_env.EnvError, match="--edges-share 1.5 must lie in"):
        go1_env.check_ranges(dataclasses.replace(cfg, edges_share=1.5), "--")


def test_episode_model_writes_the_dynamics(eval_env, flat_params):
    """episode_model puts an episode's friction, masses, centre of mass, joint friction and
    armature into the MJX model, and a heavier, slipperier robot moves differently."""
    env = eval_env.env
    m0 = flat_params.model
    dyn = env.nominal_dynamics().replace(
        friction=jnp.asarray(0.4), trunk_mass=jnp.asarray(2.0), trunk_com=jnp.array([0.05, 0.0, -0.02]),
        link_scale=jnp.full(12, 1.1), joint_friction=jnp.asarray(1.2), armature=jnp.asarray(0.9))
    m = env.episode_model(m0, dyn)
    t = env.trunk_body
    assert float(m.body_mass[t]) == pytest.approx(float(m0.body_mass[t]) + 2.0)
    np.testing.assert_allclose(np.asarray(m.body_ipos[t]), np.asarray(m0.body_ipos[t]) + [0.05, 0.0, -0.02], atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.body_mass[env.leg_bodies]), 1.1 * np.asarray(m0.body_mass[env.leg_bodies]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.geom_friction[env.friction_geoms, 0]), 0.4)
    assert env.friction_geoms.size == 5  # the four feet and the heightfield (MuJoCo uses the max)
    np.testing.assert_allclose(np.asarray(m.dof_frictionloss[6:]), 1.2 * np.tile([0.3, 0.3, 1.0], 4), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.dof_armature[6:]), 0.9 * np.tile([0.005, 0.005, 0.01], 4), rtol=1e-6)
    nominal = env.episode_model(m0, env.nominal_dynamics())
    for f in ("geom_friction", "body_mass", "body_ipos", "body_inertia", "dof_frictionloss", "dof_armature"):
        np.testing.assert_array_equal(np.asarray(getattr(nominal, f)), np.asarray(getattr(m0, f)), err_msg=f)


def test_pushes_kick_the_trunk_every_interval(train_env):
    """At every push_interval_s of an episode (and only then) the trunk's horizontal velocity gets
    a kick within +-push_speed; with pushes off the same step gives no kick."""
    env = train_env.env
    every = int(round(env.cfg.push_interval_s / env.cfg.ctrl_dt))
    state = train_env.reset(train_env.params, _keys(6))
    on = state.dynamics.replace(push=jnp.ones(N, bool))
    off = state.dynamics.replace(push=jnp.zeros(N, bool))
    due = state.replace(step_count=jnp.full(N, every - 1, jnp.int32))
    a = train_env.step(train_env.params, due.replace(dynamics=on), jnp.zeros((N, 12)))
    b = train_env.step(train_env.params, due.replace(dynamics=off), jnp.zeros((N, 12)))
    kick = np.asarray(a.data.qvel[:, :2] - b.data.qvel[:, :2])
    assert np.abs(kick).max() <= env.cfg.push_speed + 1e-5 and np.abs(kick).min() > 1e-4
    np.testing.assert_array_equal(np.asarray(a.data.qvel[:, 2:]), np.asarray(b.data.qvel[:, 2:]))
    early = state.replace(step_count=jnp.full(N, every - 2, jnp.int32))
    a = train_env.step(train_env.params, early.replace(dynamics=on), jnp.zeros((N, 12)))
    b = train_env.step(train_env.params, early.replace(dynamics=off), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(a.data.qvel), np.asarray(b.data.qvel))


def test_reward_limit_terms():
    lower, upper = jnp.array([-1.0, 0.0]), jnp.array([1.0, 2.0])
    assert float(go1_env.reward_dof_pos_limits(jnp.array([0.0, 1.0]), lower, upper)) == 0.0
    assert float(go1_env.reward_dof_pos_limits(jnp.array([-1.5, 2.25]), lower, upper)) == pytest.approx(0.75)
    assert float(go1_env.reward_dof_vel_limits(jnp.array([5.0, -10.5, 30.0]), 10.0)) == pytest.approx(0.5 + 1.0)
    assert float(go1_env.reward_torque_limits(jnp.array([3.0, -5.0]), jnp.array([4.0, 4.0]))) == pytest.approx(1.0)


def test_soft_limits_are_inside_table3(eval_env):
    env = eval_env.env
    half = (env.upper_limit - env.lower_limit) / 2
    np.testing.assert_allclose(env.soft_upper, env.upper_limit - 0.1 * half, rtol=1e-5)
    np.testing.assert_allclose(env.soft_lower, env.lower_limit + 0.1 * half, rtol=1e-5)


def _quat_rpy(roll, pitch, yaw):
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def test_touching_geoms_match_mujoco(eval_env, flat_params, flat_terrain):
    """Which feet, penalised leg spheres and trunk spheres touch the ground, read from MJX contacts by
    touching_geoms, equals plain MuJoCo's contact list for the same poses on flat ground.

    go1.xml's contact cap (max_contact_points: the 16 deepest of MJX's slots per condim group, the
    feet's 16 and 16 of the other spheres' 64) against the same model without it: where at most
    16 condim-1 slots touch (knees in the ground, the robot on its side) touching geoms and
    accelerations are the uncapped model's, since the slots left out carry no force; where more
    touch (the trunk in the ground) the 16 deepest are kept, the trunk's among them."""
    env = eval_env.env
    home = np.asarray(env.default_pose, np.float64)
    # trunk origin to the bottom of the rear feet / of the rear knees at the default pose (m); the
    # front ones hang about 1 cm / 3 cm lower (thigh 0.8 front, 1.0 rear)
    foot_drop, knee_drop = 0.29251 + 0.023, 0.10652 + 0.025
    poses = [  # (z, roll, pitch, yaw)
        (foot_drop - 0.004, 0.0, 0.0, 0.3),  # all feet at least 4 mm into the ground
        (foot_drop + 0.02, 0.0, 0.0, 0.0),  # 1 cm above the front feet: nothing touches
        (knee_drop - 0.01, 0.0, 0.0, 1.0),  # all knees at least 1 cm in (feet deep), trunk clear
        (0.04, 0.0, 0.0, 2.0),  # trunk spheres in
        (0.06, math.pi / 2, 0.0, 0.0),  # on its side
        (0.2, 0.0, 0.5, -1.0),  # nose down
        (0.06, math.pi, 0.0, 0.5),  # upside down
        (foot_drop - 0.004, 0.0, 0.0, -2.5),
    ]
    qpos = np.stack([np.r_[20.0 + k, 20.0, z, _quat_rpy(r, p, y), home] for k, (z, r, p, y) in enumerate(poses)])

    groups = (env.foot_geoms, env.penalised_geoms, env.trunk_geoms)

    def probe(model, data0):
        def one(q):
            data = mjx.forward(model, data0.replace(qpos=q))
            c = data._impl.contact
            return env.touching_geoms(data), data.qacc, jnp.sum((c.dist < 0) & (c.dim == 1))
        return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(qpos, jnp.float32)))

    touch, qacc, n_touch = probe(flat_params.model, flat_params.data0)
    got = [touch[:, g] for g in groups]

    m = go1_env.build_mj_model(env.cfg, flat_terrain)
    terrain_id = m.geom("terrain").id
    for k, q in enumerate(qpos):
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        touching = {int(c.geom[0] + c.geom[1] - terrain_id) for c in d.contact[:d.ncon] if c.dist < 0}
        for name, g, arr in zip(("feet", "legs", "trunk"), groups, got):
            mujoco_touching = np.isin(g, list(touching))
            if k == 3:  # trunk in the ground: the cap keeps a subset, the trunk's slots among them
                assert not np.any(arr[k] & ~mujoco_touching), f"pose {k}"
                if name == "trunk":
                    np.testing.assert_array_equal(arr[k], mujoco_touching, err_msg=f"pose {k}")
            else:
                np.testing.assert_array_equal(arr[k], mujoco_touching, err_msg=f"pose {k}")
    feet, legs, trunk = got
    assert feet[0].all() and not feet[1].any() and not legs[0].any() and not trunk[0].any()
    assert legs[2].any(axis=-1).all() and not trunk[2].any()
    assert trunk[3].any()

    dims = np.asarray(flat_params.data0._impl.contact.dim)
    assert (dims == 3).sum() == 16 and (dims == 1).sum() == 16
    m.numeric_data[m.numeric("max_contact_points").id] = -1  # no cap (MJX reads it in put_model)
    uncapped = mjx.put_model(m, impl="jax")
    uncapped_data0 = mjx.make_data(uncapped, impl="jax")
    assert np.asarray(uncapped_data0._impl.contact.dim).shape == (80,)
    touch_u, qacc_u, n_touch_u = probe(uncapped, uncapped_data0)
    assert 0 < n_touch_u[2] < n_touch_u[4] <= 16  # knees in; on its side
    assert n_touch_u[3] > 16 and n_touch[3] == 16  # the trunk in the ground
    for k in range(len(poses)):
        if k == 3:
            assert not np.any(touch[k] & ~touch_u[k]) and touch[k][env.trunk_geoms].all()
        else:
            assert n_touch[k] == n_touch_u[k], f"pose {k}"
            np.testing.assert_array_equal(touch[k], touch_u[k], err_msg=f"pose {k}")
            np.testing.assert_allclose(qacc[k], qacc_u[k], rtol=1e-4, atol=1e-3, err_msg=f"pose {k}")


# ----------------------------------------------------------------------------------------------
# termination, truncation, auto-reset
# ----------------------------------------------------------------------------------------------

def test_flip_terminates(eval_env, flat_params):
    tiles = jnp.tile(jnp.array([[3, 3]], jnp.int32), (N, 1))
    state = eval_env.reset_to(flat_params, _keys(3), tiles, jnp.zeros(N), jnp.ones(N))
    qpos = np.asarray(state.data.qpos).copy()
    qpos[:4, 3:7] = [0.0, 1.0, 0.0, 0.0]  # upside down (180 deg about x)
    out = eval_env.step(flat_params, _with_qpos(state, qpos), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(out.terminated), [True] * 4 + [False] * 4)
    np.testing.assert_array_equal(np.asarray(out.truncated), [False] * N)
    np.testing.assert_array_equal(np.asarray(out.metrics["episode/fell"]), [1.0] * 4 + [0.0] * 4)
    np.testing.assert_array_equal(np.asarray(out.step_count), [0] * 4 + [1] * 4)  # auto-reset


def test_time_limit_truncates_at_10_s(eval_env, eval_start):
    env = eval_env.env
    assert env.cfg.max_steps == 500
    _, state = eval_start
    steps = np.array([env.cfg.max_steps - 1] * 4 + [env.cfg.max_steps - 2] * 4, np.int32)
    out = eval_env.step(eval_env.params, state.replace(step_count=jnp.asarray(steps)), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(out.truncated), [True] * 4 + [False] * 4)
    np.testing.assert_array_equal(np.asarray(out.terminated), [False] * N)
    np.testing.assert_array_equal(np.asarray(out.metrics["episode/length"]), steps + 1.0)
    np.testing.assert_array_equal(np.asarray(out.step_count), [0] * 4 + [env.cfg.max_steps - 1] * 4)


def test_leaving_the_map_truncates(eval_env, eval_start):
    _, state = eval_start
    xmin, xmax, ymin, ymax = np.asarray(eval_env.params.bounds)
    qpos = np.asarray(state.data.qpos).copy()
    z = 0.34  # the border is flat at 0
    places = [(xmax + 0.3, 30.0), (xmin - 0.3, 30.0), (30.0, ymax + 0.3), (30.0, ymin - 0.3),
              (xmax - 0.3, 30.0), (30.0, ymin + 0.3)]
    for k, (x, y) in enumerate(places):
        qpos[k, :3] = [x, y, z]
        qpos[k, 3:7] = [1.0, 0.0, 0.0, 0.0]
    assert eval_env.terrain.extent[1] > xmax + 0.3  # still on the heightfield
    out = eval_env.step(eval_env.params, _with_qpos(state, qpos), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(out.truncated)[:6], [True] * 4 + [False] * 2)
    assert not np.any(np.asarray(out.terminated)[:6])


def test_auto_reset_resamples(eval_env, eval_start, np_scan):
    env = eval_env.env
    _, state = eval_start
    done = np.array([True] * 6 + [False] * 2)
    steps = np.where(done, env.cfg.max_steps - 1, 0).astype(np.int32)
    before = state.replace(step_count=jnp.asarray(steps))
    out = eval_env.step(eval_env.params, before, jnp.zeros((N, 12)))
    np.testing.assert_array_equal(np.asarray(out.truncated), done)
    np.testing.assert_array_equal(np.asarray(out.step_count), np.where(done, 0, 1))
    tile0, tile1 = np.asarray(before.tile), np.asarray(out.tile)
    head0, head1 = np.asarray(before.heading), np.asarray(out.heading)
    cmd0, cmd1 = np.asarray(before.command)[:, 0], np.asarray(out.command)[:, 0]
    xy0, xy1 = np.asarray(before.spawn_xy), np.asarray(out.spawn_xy)
    # the done robots got a new tile, heading, command and spawn point (all of them here: a repeat
    # of all four is a probability-zero event for the continuous draws)
    assert np.any(np.any(tile0 != tile1, axis=1)[done])
    assert np.all(head0[done] != head1[done])
    assert np.any(cmd0[done] != cmd1[done])
    assert np.all(np.any(xy0 != xy1, axis=1)[done])
    # the others carry on unchanged
    assert np.all(tile0[~done] == tile1[~done]) and np.all(head0[~done] == head1[~done])
    assert np.all(xy0[~done] == xy1[~done])
    # a reset robot stands at its new spawn point, with a fresh observation of it
    qpos = np.asarray(out.data.qpos)
    np.testing.assert_allclose(qpos[done, :2], xy1[done], atol=1e-6)
    np.testing.assert_allclose(qpos[done, 3:7], np.stack([_quat(h) for h in head1[done]]), atol=1e-6)
    assert np.all(np.asarray(out.data.qvel)[done] == 0)
    obs, final = np.asarray(out.obs), np.asarray(out.final_obs)
    assert np.all(np.any(obs != final, axis=1)[done])
    np.testing.assert_array_equal(obs[~done], final[~done])
    np.testing.assert_array_equal(obs[done, 36:48], 0.0)  # last action cleared
    t = eval_env.terrain
    for k in np.flatnonzero(done):
        np.testing.assert_allclose(obs[k, 48:] / 5.0, np_scan(t.heights, t.origin, t.scale, qpos[k]), atol=2e-5)
    np.testing.assert_allclose(obs[done, 9], 2.0 * cmd1[done])
    # the final observation is the one of the step that ended: the robot still where it was
    np.testing.assert_allclose(final[done, 9], 2.0 * cmd0[done])
    assert np.all(np.asarray(out.ep_return)[done] == 0.0)


# ----------------------------------------------------------------------------------------------
# commands
# ----------------------------------------------------------------------------------------------

def test_set_command_changes_obs_and_command(eval_env, eval_start):
    _, state = eval_start
    vx = jnp.full(N, 1.7)
    out = eval_env.set_command(state, vx)
    np.testing.assert_allclose(np.asarray(out.command)[:, 0], 1.7)
    np.testing.assert_allclose(np.asarray(out.obs)[:, 9], 3.4, rtol=1e-6)
    obs0, obs1 = np.asarray(state.obs), np.asarray(out.obs)
    np.testing.assert_array_equal(np.delete(obs1, 9, axis=1), np.delete(obs0, 9, axis=1))
    np.testing.assert_array_equal(np.asarray(out.command)[:, 1:], np.asarray(state.command)[:, 1:])
    # the command holds through the next step (no resampling mid-episode)
    after = eval_env.step(eval_env.params, out, jnp.zeros((N, 12)))
    np.testing.assert_allclose(np.asarray(after.command)[:, 0], 1.7)
    np.testing.assert_allclose(np.asarray(after.obs)[:, 9], 3.4, rtol=1e-6)
    # masked: the robots where it is False keep their command and observation, bit for bit
    mask = jnp.arange(N) % 2 == 0
    half = jax.vmap(eval_env.env.set_command)(state, vx, mask)
    for field in ("command", "obs"):
        new, old, full = (np.asarray(getattr(s, field)) for s in (half, state, out))
        np.testing.assert_array_equal(new[0::2], full[0::2], err_msg=field)
        np.testing.assert_array_equal(new[1::2], old[1::2], err_msg=field)


def test_check_command_range(eval_env):
    env = eval_env.env
    assert env.cfg.commands == (-1.0, 3.0)  # tier 2.5, Table 2
    assert env.check_command(3.0) == 3.0 and env.check_command(-1.0) == -1.0
    for bad in (3.5, -1.5, 10.0):
        with pytest.raises(EnvError) as e:
            env.check_command(bad)
        assert "-1.0" in str(e.value) and "3.0" in str(e.value)


def test_env_config_rejects_bad_randomisation():
    """Out-of-range randomisation is refused in one line naming the setting and its range."""
    for bad, text in ((dict(ground_friction=(-0.1, 1.0)), "--ground-friction (-0.1, 1.0) must lie in [0.01, 5]"),
                      (dict(push_speed=6.0), "--push-speed 6.0 must lie in [0, 5]"),
                      (dict(randomize="edges", trunk_added_mass=(-5.0, 2.0)), "--trunk-added-mass")):
        with pytest.raises(EnvError) as e:
            go1_env.check_ranges(go1_env.EnvConfig(**bad))
        assert str(e.value).startswith(text) and "\n" not in str(e.value)
    for bad, text in ((dict(action_delay=(0.0, 11.0)), "action_delay 11.0 s must lie in [0, 0.02]"),
                      (dict(action_delay=(0.015, 0.01)), "action_delay (0.015, 0.01): low must not exceed high")):
        with pytest.raises(EnvError, match=text.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
            go1_env.EnvConfig(**bad)


def test_env_config_rejects_bad_values(flat_terrain):
    with pytest.raises(T.TerrainError):
        go1_env.EnvConfig(tier=2.0)
    # out-of-range values are refused by check_ranges (every script's parse_args runs it, and so
    # does the env), with the flag and its range; consistency checks run on construction
    for bad, flag in ((dict(kp=-1.0), "--kp -1.0 must lie in [0, 1000]"),
                      (dict(sim_dt=float("nan")), "--sim-dt nan must lie in"),
                      (dict(command_range=(0.0, 9.0)), "--command-range (0.0, 9.0) must lie in [-5, 5]"),
                      (dict(terrain=T.TerrainConfig(seed=-3)), "--terrain.seed -3 must lie in")):
        cfg = go1_env.EnvConfig(**bad)
        with pytest.raises(EnvError) as e:
            go1_env.check_ranges(cfg)
        assert str(e.value).startswith(flag) and "\n" not in str(e.value)
        with pytest.raises(EnvError):
            go1_env.Go1Env(cfg, flat_terrain)
    go1_env.check_ranges(go1_env.EnvConfig())  # the defaults are valid
    with pytest.raises(EnvError):
        go1_env.EnvConfig(ctrl_dt=0.021)
    with pytest.raises(EnvError):
        go1_env.EnvConfig(command_range=(1.0, -1.0))
    assert go1_env.EnvConfig(tier=0.5).terrain.tier == 0.5  # the train map follows the tier
    with pytest.raises(EnvError, match="terrain_tier"):
        go1_env.EnvConfig(tier=3.5, terrain_tier=2.0)


def test_terrain_tier_builds_another_rows_ground_only():
    """terrain_tier swaps the training ground for another tier's Table 2 row and nothing else: the
    command range and rewards stay the expert's own, and the eval layout ignores it."""
    fast, own = go1_env.EnvConfig(tier=3.5, terrain_tier=2.5), go1_env.EnvConfig(tier=2.5)
    assert fast.terrain == own.terrain
    np.testing.assert_array_equal(T.make_terrain(fast.terrain).heights, T.make_terrain(own.terrain).heights)
    assert fast.commands == T.TABLE2[3.5].command_range and fast.reward_scales == go1_env.TIER_REWARDS[3.5]
    # by default every expert trains on its own row, as in the paper
    assert go1_env.EnvConfig(tier=3.5).terrain.tier == 3.5
    assert go1_env.EnvConfig(tier=3.5, terrain_tier=3.5).terrain.tier == 3.5
    evaluation = go1_env.EnvConfig(tier=3.5, terrain_tier=2.5, terrain=T.TerrainConfig(layout="eval"))
    assert evaluation.terrain == T.TerrainConfig(layout="eval")


def test_make_params_rejects_other_layout(eval_env, train_env):
    with pytest.raises(EnvError):
        eval_env.env.make_params(train_env.terrain)


# ----------------------------------------------------------------------------------------------
# terrain curriculum
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def train_robot(train_env, unbatch):
    return unbatch(train_env.reset(train_env.params, _keys(4)), 0)


@pytest.fixture(scope="module")
def next_tile(train_env):
    return jax.jit(train_env.env._next_tile)


def _crafted(robot, level, vx, dist, fell):
    qpos = robot.data.qpos.at[:2].set(robot.spawn_xy + jnp.array([dist, 0.0]))
    return robot.replace(data=robot.data.replace(qpos=qpos), tile=jnp.array([level, 7], jnp.int32),
                         command=robot.command.at[0].set(vx), terminated=jnp.asarray(fell))


@pytest.mark.parametrize("level, vx, dist, fell, expected", [
    (2, 1.0, 5.0, False, 3),  # walked > tile_size / 2: up
    (2, 1.0, 5.0, True, 1),  # a fall: down, however far
    (2, 1.0, 2.0, False, 1),  # < 0.4 of the commanded 10 m: down
    (2, 0.5, 3.0, False, 2),  # between 0.4 x 5 m and 0.8 x 5 m: stays
    (2, 0.0, 0.0, False, 2),  # no command, no fall: stays
    (0, 1.0, 0.0, True, 0),  # the easiest level cannot go lower
    (1, -2.0, 4.5, False, 2),  # a backward walk counts too
])
def test_curriculum_next_tile(next_tile, train_robot, level, vx, dist, fell, expected):
    tile = next_tile(_crafted(train_robot, level, vx, dist, fell), 7, jax.random.key(0))
    assert tile.tolist() == [expected, 7]


def test_curriculum_top_level_goes_to_a_random_level(next_tile, train_robot):
    robot = _crafted(train_robot, 4, 1.0, 5.0, False)
    levels = {int(next_tile(robot, 3, k)[0]) for k in jax.random.split(jax.random.key(1), 12)}
    assert levels <= set(range(5)) and len(levels) > 1


def test_auto_reset_applies_the_curriculum(train_env):
    """In the train layout a robot that fell restarts one level lower; one that stood still
    without a command keeps its level."""
    env = train_env.env
    n = N
    keys = _keys(6)
    tiles = jnp.array([[2, j] for j in range(n)], jnp.int32)
    vx = jnp.array([1.0] * 4 + [0.0] * 4)
    state = train_env.reset_to(train_env.params, keys, tiles, jnp.zeros(n), vx)
    qpos = np.asarray(state.data.qpos).copy()
    qpos[:4, 3:7] = [0.0, 1.0, 0.0, 0.0]  # robots 0-3 flip
    steps = np.array([0] * 4 + [env.cfg.max_steps - 1] * 4, np.int32)  # robots 4-7 time out
    out = train_env.step(train_env.params, _with_qpos(state, qpos).replace(step_count=jnp.asarray(steps)),
                         jnp.zeros((n, 12)))
    np.testing.assert_array_equal(np.asarray(out.terminated), [True] * 4 + [False] * 4)
    np.testing.assert_array_equal(np.asarray(out.truncated), [False] * 4 + [True] * 4)
    np.testing.assert_array_equal(np.asarray(out.tile)[:, 0], [1] * 4 + [2] * 4)
    np.testing.assert_array_equal(np.asarray(out.metrics["episode/level"]), [2.0] * n)
