"""ddqn_speed.py: the DQN maths against hand arithmetic, the replay ring, the stacked experts, the
0.4 s decision window, a tiny run (save -> load -> the same Q values, an exact resume), the
selector file, run safety (stop signals, run folders, the CPU refusal) and bad input.

The experts are small random policy.msgpack files (actor 32x32). Compiling a training iteration
takes about a minute on CPU, so one run (TINY) is shared; the resumed run and the script
subprocesses load its compiled programs from the test run's persistent compilation cache. The
signal tests that must catch the run inside a long call change --batch-size, so that the
iteration has to compile anew while the signal comes."""

import csv
import dataclasses
import hashlib
import json
import math
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ddqn_speed
import go1_env
from conftest import check_tier_error, with_predated_fields
from ddqn_speed import DECISION_STEPS
from dual_layer import policy
from dual_layer import run as run_lib
from dual_layer.policy import expert_path, load_experts, load_selector
from dual_layer.run import CheckpointError, read_blob, write_csv
from go1_env import OBS_SIZE
from terrain import TERRAIN_TYPES, TIERS

REPO = Path(__file__).resolve().parents[1]
TINY = dict(num_envs=8, num_maps=2, iterations=2, updates_per_iteration=2, batch_size=16,
            buffer_size=1000, q_hidden=(32, 32), report_episodes=8, learning_starts=1,
            look_ahead_m=0.3, decision_steps=10, fall_penalty=5.0)
"""A tiny run of a selector variant (a look-ahead scan of 9 points, 5 Hz, a price on falls), so
that one compiled program serves every training test; the paper's window has tests of its own."""
K = 9  # TINY's look-ahead points


def tiny_flags(**changes) -> list[str]:
    """TINY as command-line flags (the script's own rendering), with --allow-cpu."""
    args = ddqn_speed.Args(**{**TINY, **changes})
    return shlex.split(ddqn_speed.command_line(args))[2:] + ["--allow-cpu"]


@pytest.fixture(scope="package")
def expert_dir(tmp_path_factory) -> Path:
    """<dir>/<speed>/policy.msgpack: four random experts, each with its own weights and its own
    (non-trivial) observation normaliser."""
    d = tmp_path_factory.mktemp("experts")
    actor = policy.MLP((32, 32), 12, out_scale=0.01)
    rng = np.random.default_rng(0)
    for k, speed in enumerate(TIERS):
        params = actor.init(jax.random.PRNGKey(100 + k), jnp.zeros((1, OBS_SIZE)))["params"]
        obs = rng.normal(k - 1.0, 1.0 + k, size=(64, OBS_SIZE)).astype(np.float32)
        norm = policy.normalizer_update(policy.normalizer_init(), jnp.asarray(obs))
        env = dataclasses.asdict(go1_env.EnvConfig(tier=speed))
        policy.save_policy(expert_path(d, speed), speed, (32, 32), params, norm,
                           json.dumps({"env": env}), {"runs": []})
    return d


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def in_process(argv, capsys):
    """main(parse_args(argv)) here; returns (exit code, stderr lines)."""
    with pytest.raises(SystemExit) as e:
        ddqn_speed.main(ddqn_speed.parse_args(argv))
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return e.value.code, err


# -- DQN maths --------------------------------------------------------------------------------

def test_double_q_target_by_hand():
    reward = jnp.array([1.0, 0.5, 2.0])
    terminal = jnp.array([0.0, 0.0, 1.0])
    q_online = jnp.array([[1.0, 3.0], [2.0, 1.0], [5.0, 0.0]])
    q_target = jnp.array([[10.0, 2.0], [4.0, 8.0], [7.0, 7.0]])
    got = ddqn_speed.double_q_target(reward, terminal, q_online, q_target, 0.9)
    # row 0: online argmax 1, target's value of it 2 -> 1 + 0.9 * 2 (plain DQN: 1 + 0.9 * 10)
    # row 1: online argmax 0 -> 0.5 + 0.9 * 4 (plain DQN: 0.5 + 0.9 * 8)
    # row 2: a fall, no bootstrap
    np.testing.assert_allclose(got, [2.8, 4.1, 2.0], rtol=1e-6)
    dqn = reward + 0.9 * (1.0 - terminal) * q_target.max(-1)
    assert not np.allclose(got[:2], dqn[:2])


def test_huber():
    x = jnp.array([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_allclose(ddqn_speed.huber(x, 1.0), [2.5, 0.125, 0.0, 0.125, 2.5], rtol=1e-6)


def _batch(ids):
    ids = np.asarray(ids, np.float32)
    return (jnp.asarray(np.repeat(ids[:, None], OBS_SIZE, 1)),
            jnp.asarray(ids.astype(np.int32) % 4), jnp.asarray(ids * 10),
            jnp.asarray(np.repeat(-ids[:, None], OBS_SIZE, 1)),
            jnp.asarray(ids % 2))


def test_replay_wraps_around_and_overwrites_the_oldest():
    buf = ddqn_speed.replay_init(5)
    buf = ddqn_speed.replay_add(buf, *_batch([1, 2, 3]))
    assert int(buf.ptr) == 3 and int(buf.size) == 3
    buf = ddqn_speed.replay_add(buf, *_batch([4, 5, 6, 7]))  # slots 3, 4, then 0, 1 again
    assert int(buf.ptr) == 2 and int(buf.size) == 5  # capped at the capacity
    want = np.array([6, 7, 3, 4, 5], np.float32)  # 1 and 2, the oldest, are gone; 3 stays
    np.testing.assert_array_equal(buf.obs[:, 0], want)
    np.testing.assert_array_equal(buf.obs[:, -1], want)
    np.testing.assert_array_equal(buf.action, want.astype(np.int32) % 4)
    np.testing.assert_array_equal(buf.reward, want * 10)
    np.testing.assert_array_equal(buf.next_obs[:, 7], -want)
    np.testing.assert_array_equal(buf.terminal, want % 2)


def test_replay_samples_only_filled_slots():
    buf = ddqn_speed.replay_add(ddqn_speed.replay_init(10), *_batch([1, 2, 3]))
    s = ddqn_speed.replay_sample(buf, jax.random.PRNGKey(0), 500)
    assert set(np.asarray(s["obs"][:, 0]).tolist()) == {1.0, 2.0, 3.0}  # never an empty slot
    np.testing.assert_array_equal(s["reward"], s["obs"][:, 0] * 10)  # a transition stays whole
    np.testing.assert_array_equal(s["next_obs"][:, 0], -s["obs"][:, 0])
    full = ddqn_speed.replay_add(buf, *_batch(range(4, 11)))
    s = ddqn_speed.replay_sample(full, jax.random.PRNGKey(1), 500)
    assert set(np.asarray(s["obs"][:, 0]).tolist()) == set(range(1, 11))


@pytest.mark.parametrize("iteration, expected", [
    (0, 1.0), (25, 0.525), (50, 0.05), (75, 0.05), (99, 0.05),
])
def test_epsilon_schedule(iteration, expected):
    # 100 iterations, decaying over the first half from 1.0 to 0.05
    got = float(ddqn_speed.epsilon_at(iteration, 100, 1.0, 0.05, 0.5))
    assert got == pytest.approx(expected, abs=1e-6)


def test_epsilon_schedule_of_a_tiny_run():
    # fraction * total below one iteration: the decay takes one iteration, not a division by ~0
    assert float(ddqn_speed.epsilon_at(0, 1, 1.0, 0.05, 0.5)) == pytest.approx(1.0)
    assert float(ddqn_speed.epsilon_at(1, 1, 1.0, 0.05, 0.5)) == pytest.approx(0.05)


def test_eq4_reward():
    def r(v1, v2):
        return float(ddqn_speed.eq4_reward(jnp.float32(v1), jnp.float32(v2), 8.0))

    assert r(3.5, 3.5) == pytest.approx(1.0)
    # the values the --sigma docstring quotes for steady 3.5 / 2.5 / 1.5 / 0.5 m/s
    assert [round(r(v, v), 2) for v in TIERS[::-1]] == [1.0, 0.78, 0.37, 0.11]
    assert r(2.5, 2.5) == pytest.approx(math.exp(-2 / 8), rel=1e-6)
    assert r(1.5, 3.0) == pytest.approx(math.exp(-(4 + 0.25) / 8), rel=1e-6)
    assert r(1.5, 3.0) == pytest.approx(r(3.0, 1.5))  # the two halves count alike
    v = np.linspace(0.0, 3.5, 36)
    rewards = np.asarray(ddqn_speed.eq4_reward(jnp.asarray(v), jnp.asarray(v), 8.0))
    assert np.all(np.diff(rewards) > 0)  # faster is better up to 3.5 m/s ...
    assert r(4.5, 4.5) < 1.0  # ... and no better beyond it


def test_normalizer_matches_numpy_over_batches():
    rng = np.random.default_rng(3)
    data = rng.normal(2.0, 3.0, size=(3, 50, OBS_SIZE)).astype(np.float32)
    norm = policy.normalizer_init()
    for batch in data:
        norm = policy.normalizer_update(norm, jnp.asarray(batch))
    flat = data.reshape(-1, OBS_SIZE)
    np.testing.assert_allclose(norm.mean, flat.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(norm.var, flat.var(0), rtol=1e-3)
    x = jnp.asarray(flat[:4])
    np.testing.assert_allclose(policy.normalize(norm, x),
                               np.clip((flat[:4] - norm.mean) / np.sqrt(norm.var + 1e-8), -10, 10),
                               rtol=1e-5, atol=1e-5)


# -- experts and the decision window -----------------------------------------------------------

def test_stacked_action_is_each_robots_own_expert(expert_dir):
    experts, files = load_experts(expert_dir, TIERS)
    assert experts.hidden == (32, 32) and [f["speed"] for f in files] == list(TIERS)
    assert [f["sha256"] for f in files] == [sha256(expert_path(expert_dir, s)) for s in TIERS]
    assert jax.tree.leaves(experts.params)[0].shape[0] == 4  # a leading expert axis
    rng = np.random.default_rng(4)
    obs = jnp.asarray(rng.normal(1.0, 2.0, size=(6, OBS_SIZE)).astype(np.float32))
    which = jnp.array([0, 1, 2, 3, 1, 3])
    got = policy.expert_action(experts, which, obs)
    assert got.shape == (6, 12)
    direct = {}
    for k, speed in enumerate(TIERS):
        p = policy.load_policy(expert_path(expert_dir, speed), expect_tier=speed)
        direct[k] = np.asarray(policy.policy_action(p.actor_hidden, p.params, p.normalizer, obs))
    for i, k in enumerate(np.asarray(which)):
        np.testing.assert_allclose(got[i], direct[k][i], rtol=1e-5, atol=1e-7, err_msg=f"robot {i}")
    # the experts really differ, so a wrong row would show
    assert min(np.abs(direct[a] - direct[b]).max() for a in range(4) for b in range(a)) > 1e-4


class RecordingEnv:
    """A Go1Env whose `step` reports the step count and forward command it is called with."""

    def __init__(self, env):
        self._env, self.calls = env, []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, params, state, action):
        jax.debug.callback(lambda n, vx: self.calls.append((int(np.ravel(n)[0]),
                                                            float(np.ravel(vx)[0]))),
                           state.step_count, state.command[0])
        return self._env.step(params, state, action)


def test_command_changes_only_at_decisions(expert_dir):
    args = ddqn_speed.Args(expert_dir=str(expert_dir))
    env, params = go1_env.make_env(args.env, seed=0)
    experts, _ = load_experts(expert_dir, TIERS)
    rec = RecordingEnv(env)
    choices = jnp.array([[1], [3]])  # one robot: 1.5 m/s, then 3.5 m/s

    @jax.jit
    def two_decisions(params, experts, key):
        state = jax.tree.map(lambda x: x[None], env.reset(params, key))  # a map of one robot

        def decide(state, action):
            start = state.data.qpos[0, :2], go1_env.yaw_of(state.data.qpos[0, 3:7])
            state, out = ddqn_speed.decision_window(rec, params, experts, state, action, action,
                                                    args)
            return state, (jax.tree.map(lambda x: x[0], out), start)

        return jax.lax.scan(decide, state, choices)

    state, ((reward, next_obs, terminal, ended, speed), (xy0, yaw0)) = two_decisions(
        params, experts, jax.random.PRNGKey(0))
    state = jax.tree.map(lambda x: x[0], state)
    jax.effects_barrier()
    calls = sorted(rec.calls)
    assert [n for n, _ in calls] == list(range(2 * DECISION_STEPS))  # 20 policy steps per decision
    assert [vx for _, vx in calls] == [1.5] * DECISION_STEPS + [3.5] * DECISION_STEPS
    assert float(state.command[0]) == 3.5 and int(state.step_count) == 2 * DECISION_STEPS
    assert not bool(ended.any()) and not bool(terminal.any())
    np.testing.assert_array_equal(next_obs[1], state.obs)
    # the window's speed is its displacement along the start heading over 0.4 s
    xy_end = np.concatenate([np.asarray(xy0[1:]), np.asarray(state.data.qpos[None, :2])])
    heading = np.stack([np.cos(yaw0), np.sin(yaw0)], -1)
    want = np.sum((xy_end - np.asarray(xy0)) * heading, -1) / (DECISION_STEPS * env.cfg.ctrl_dt)
    np.testing.assert_allclose(speed, want, rtol=1e-4, atol=1e-5)
    assert np.all((np.asarray(reward) > 0) & (np.asarray(reward) <= 1))


def test_look_ahead_points_lie_ahead_along_the_heading(expert_dir):
    pts = policy.look_ahead_points(0.3, 0.1, (-0.15, 0.0, 0.15))
    np.testing.assert_allclose(pts, [[x, y] for x in (0.1, 0.2, 0.3) for y in (-0.15, 0.0, 0.15)],
                               atol=1e-6)
    assert policy.look_ahead_points(0.0, 0.1, (0.0,)).shape == (0, 2)
    assert ddqn_speed.Args(look_ahead_m=3.0).obs_size == OBS_SIZE + 90
    env, params = go1_env.make_env(ddqn_speed.Args().env, seed=0)
    state = env.reset(params, jax.random.PRNGKey(0))
    qpos = state.data.qpos.at[3:7].set(go1_env.yaw_quat(jnp.float32(np.pi / 2)))  # facing +y
    obs = policy.selector_obs(env, pts, params, state.obs, qpos)
    assert obs.shape == (OBS_SIZE + 9,)
    np.testing.assert_array_equal(obs[:OBS_SIZE], state.obs)
    # point (x ahead, y left) of a robot facing +y lies at world (-y, +x) from the trunk
    world = np.asarray(qpos[:2]) + np.stack([-pts[:, 1], pts[:, 0]], -1)
    ground = np.asarray(env.terrain_height(params, jnp.asarray(world)))
    want = np.clip(float(qpos[2]) - 0.5 - ground, -1.0, 1.0) * go1_env.OBS_SCALES["height"]
    np.testing.assert_allclose(obs[OBS_SIZE:], want, atol=1e-5)
    assert policy.selector_obs(env, pts[:0], params, state.obs, qpos) is state.obs


def test_window_length_fall_penalty_and_next_observation(expert_dir):
    """--decision-steps sets the window; only a fall's decision pays --fall-penalty (Eq. 4 is in
    (0, 1]); next_obs is the selector observation (with its look-ahead) where the window ended."""
    args = ddqn_speed.Args(expert_dir=str(expert_dir), decision_steps=10, look_ahead_m=0.2,
                           fall_penalty=4.0)
    env, params = go1_env.make_env(args.env, seed=0)
    experts, _ = load_experts(expert_dir, TIERS)
    rec = RecordingEnv(env)
    state = env.reset(params, jax.random.PRNGKey(1))
    upside_down = state.replace(data=state.data.replace(  # the trunk rolled over: it falls at once
        qpos=state.data.qpos.at[3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0]))))

    @jax.jit
    def both(params, experts, walk, fall):
        def run(s):  # one robot on its map
            two = jnp.array([2])
            s, out = ddqn_speed.decision_window(rec, params, experts,
                                                jax.tree.map(lambda x: x[None], s), two, two, args)
            return jax.tree.map(lambda x: x[0], (s, out))
        return run(walk), run(fall)

    (end, walked), (_, fell) = both(params, experts, state, upside_down)
    jax.effects_barrier()
    assert len(rec.calls) == 2 * 10
    reward, next_obs, terminal, ended, _ = walked
    assert 0.0 < float(reward) <= 1.0 and float(terminal) == 0.0 and not bool(ended)
    assert next_obs.shape == (OBS_SIZE + 6,)
    np.testing.assert_array_equal(next_obs, policy.selector_obs(
        env, args.look_ahead_points, params, end.obs, end.data.qpos))
    reward, _, terminal, ended, _ = fell
    assert float(terminal) == 1.0 and bool(ended)
    assert -4.0 < float(reward) <= -3.0


# -- a tiny training run ------------------------------------------------------------------------

@pytest.fixture(scope="package")
def ddqn_run(expert_dir, tmp_path_factory, run_train, compile_cache):
    """TINY, checkpointed after each iteration, with --overwrite into a folder that holds an
    older run's files."""
    out = tmp_path_factory.mktemp("ddqn") / "run"
    out.mkdir()
    for name in ("log.csv", "selector.msgpack", "curve.png", "choices.md"):
        (out / name).write_text("an older run\n")
    args = ddqn_speed.Args(**TINY, expert_dir=str(expert_dir), out_dir=str(out),
                           checkpoint_every_s=0.0, overwrite=True)
    record = []
    stdout = run_train(ddqn_speed, args, record)
    return SimpleNamespace(args=args, out=out, stdout=stdout, states=record)


def test_end_to_end(ddqn_run, expert_dir):
    out = ddqn_run.out
    assert sorted(p.name for p in out.iterdir()) == sorted(ddqn_speed.OUTPUTS)
    for name in ("curve.png", "choices.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(open(out / "log.csv")))  # the older run's log is gone
    steps = TINY["num_envs"] * 500  # a 10 s episode of every robot per iteration
    assert [(r["iteration"], int(r["env_steps"])) for r in rows] == [("0", steps), ("1", 2 * steps)]
    # no update in iteration 0 (learning_starts 1); epsilon decays over the first half (one
    # iteration)
    assert math.isnan(float(rows[0]["losses/td_loss"]))
    assert np.isfinite(float(rows[1]["losses/td_loss"]))
    assert [float(r["charts/epsilon"]) for r in rows] == pytest.approx([1.0, 0.05])
    for r in rows:
        assert 0.0 < float(r["charts/decision_reward"]) <= 1.0
        shares = [sum(float(r[f"choice/{name}/{s}"]) for s in TIERS) for name in TERRAIN_TYPES]
        assert all(x == pytest.approx(1.0) or x == 0.0 for x in shares)
        assert max(shares) == pytest.approx(1.0)
    # the greedy report: every robot decides 25 times (every 20 steps of 0.02 s over 10 s)
    table = [line.split("|")[1:-1] for line in (out / "choices.md").read_text().splitlines()
             if line.startswith("| ") and "terrain type" not in line]
    assert sum(int(row[1]) for row in table) == TINY["report_episodes"] * 50  # 5 Hz
    for row in table:
        assert sum(float(c.strip().rstrip("%")) for c in row[2:6]) == pytest.approx(100.0, abs=0.3)
    assert [int(s.iteration) for s in ddqn_run.states] == [1, 2]  # a checkpoint per iteration
    assert "done at iteration 2/2: 8,000 env steps" in ddqn_run.stdout
    resume = [line for line in ddqn_run.stdout.splitlines() if line.startswith("resume")]
    assert len(resume) == 1 and f"--resume {out / 'checkpoint.msgpack'}" in resume[0]


def test_the_variant_run_sees_its_look_ahead_and_decides_at_5_hz(ddqn_run):
    """TINY's look-ahead, 5 Hz, fall-priced selector: 50 decisions per episode, a 244-wide
    Q-network input, and a selector file that says so."""
    ts, out = ddqn_run.states[-1], ddqn_run.out
    assert ts.replay.obs.shape[1] == OBS_SIZE + K and int(ts.replay.size) == 2 * 8 * 50
    assert ts.normalizer.mean.shape == (OBS_SIZE + K,)
    assert np.abs(np.asarray(ts.replay.obs[:8, OBS_SIZE:])).max() > 0  # the scan is filled in
    sel = load_selector(out / "selector.msgpack")
    assert sel.decision_steps == 10
    np.testing.assert_allclose(sel.look_ahead, ddqn_run.args.look_ahead_points)
    assert sel.params["Dense_0"]["kernel"].shape == (OBS_SIZE + K, 32)


def test_selector_episodes_draw_their_noise_level(ddqn_run):
    """By default each selector episode observes with its own noise scale in [0, 1] x the
    experts' training noise."""
    assert ddqn_run.args.env.noise_level_min == 0.0 and ddqn_run.args.env.noise_level == 1.0
    level = np.asarray(ddqn_run.states[-1].env_state.noise_level).ravel()
    assert level.size == TINY["num_envs"]
    assert level.min() >= 0.0 and level.max() <= 1.0 and np.unique(level).size == level.size


def test_selector_file_alone_gives_identical_q_values(ddqn_run, expert_dir, tmp_path):
    ts = ddqn_run.states[-1]
    assert float(ts.normalizer.count) > 100  # fitted to the rollouts: part of what is compared
    alone = tmp_path / "selector.msgpack"
    shutil.copy(ddqn_run.out / "selector.msgpack", alone)  # nothing else beside it
    sel = load_selector(alone)
    assert sel.q_hidden == (32, 32) and sel.speeds == TIERS
    assert sel.trained_over == [{"speed": s, "sha256": sha256(expert_path(expert_dir, s))}
                                for s in TIERS]
    assert sel.env_config == json.loads(json.dumps(dataclasses.asdict(ddqn_run.args.env)))
    assert sel.meta["iteration"] == 2 and sel.meta["env_steps"] == 8000
    assert sel.meta["map_seeds"] == [0, 1]
    (run,) = sel.meta["runs"]
    assert run["command"] == ddqn_speed.command_line(ddqn_run.args) and run["device"] == run_lib.machine()
    assert re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?|unknown", run["commit"])
    assert run["wall_time_s"] == sel.meta["wall_time_s"] > 0
    assert alone.stat().st_size < 100_000  # the light file: Q-network and normaliser only
    rng = np.random.default_rng(5)
    obs = np.concatenate([np.asarray(ts.replay.obs[:8]),
                          rng.normal(size=(4, OBS_SIZE + K))]).astype(np.float32)
    want = policy.MLP((32, 32), 4).apply({"params": ts.q_params},
                                         policy.normalize(ts.normalizer, obs))
    got = policy.q_values(sel.q_hidden, sel.params, sel.normalizer, jnp.asarray(obs))
    assert got.shape == (12, 4)
    np.testing.assert_array_equal(got, want)
    assert float(jnp.std(got)) > 0
    # fused: the last bits may differ, by float32 rounding of sums of terms of order 1
    jitted = jax.jit(policy.q_values, static_argnums=0)
    np.testing.assert_allclose(jitted(sel.q_hidden, sel.params, sel.normalizer, jnp.asarray(obs)),
                               want, rtol=1e-5, atol=1e-5)


def test_wrong_or_corrupt_selector_files_are_refused(ddqn_run, expert_dir, tmp_path):
    good = (ddqn_run.out / "selector.msgpack").read_bytes()
    cases = {
        "truncated.msgpack": (good[:-100], "is truncated or corrupt"),
        "flipped.msgpack": (good[:-1] + bytes([good[-1] ^ 1]), "is truncated or corrupt"),
        "junk.msgpack": (b"not a selector at all", "is not a file of this project"),
    }
    for name, (data, message) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CheckpointError, match=message):
            load_selector(tmp_path / name)
    with pytest.raises(CheckpointError, match="is a training checkpoint .*selector.msgpack"):
        load_selector(ddqn_run.out / "checkpoint.msgpack")
    with pytest.raises(CheckpointError, match="is not a selector file: it is of format "
                                              "'dual-layer-go1/ppo-expert-policy"):
        load_selector(expert_path(expert_dir, 0.5))
    with pytest.raises(CheckpointError, match="no file at"):
        load_selector(tmp_path / "missing.msgpack")


def test_resume_continues_exactly(ddqn_run, tmp_path, run_train):
    """Resumed from its iteration-1 checkpoint, the run reaches the uninterrupted run's
    iteration-2 state bit for bit (replay, robots, keys and normaliser are all restored), and its
    log keeps the rows before the checkpoint only."""
    first, second = ddqn_run.states
    out = tmp_path / "resumed"
    sel = load_selector(ddqn_run.out / "selector.msgpack")
    meta = {**sel.meta, "iteration": 1, "env_steps": 4000}
    ddqn_speed.save_checkpoint(out / "checkpoint.msgpack", ddqn_run.args, first, sel.trained_over,
                               meta)
    rows = list(csv.DictReader(open(ddqn_run.out / "log.csv")))
    write_csv(out / "log.csv", rows)  # row 1 came after the checkpoint: dropped
    args = dataclasses.replace(ddqn_run.args, resume=str(out / "checkpoint.msgpack"), out_dir=None,
                               overwrite=False, report_episodes=0)
    record = []
    stdout = run_train(ddqn_speed, args, record)
    assert "initial state ready: iteration 1" in stdout
    assert [int(s.iteration) for s in record] == [2]
    for field in ("q_params", "target_params", "opt_state", "normalizer", "replay", "key",
                  "ep_return", "updates"):
        got = jax.tree.leaves(getattr(record[0], field))
        want = jax.tree.leaves(getattr(second, field))
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b, err_msg=field)
    np.testing.assert_array_equal(record[0].env_state.obs, second.env_state.obs)
    resumed = list(csv.DictReader(open(out / "log.csv")))
    assert [r["iteration"] for r in resumed] == ["0", "1"] and resumed[0] == rows[0]
    assert resumed[1]["charts/episodic_return"] == rows[1]["charts/episodic_return"]
    meta = load_selector(out / "selector.msgpack").meta
    first, second = meta["runs"]
    assert "--resume" in second["command"] and "--resume" not in first["command"]
    assert meta["wall_time_s"] == pytest.approx(first["wall_time_s"] + second["wall_time_s"], abs=0.11)


def test_resume_without_the_robots_starts_fresh_episodes(ddqn_run, tmp_path, run_train):
    """A checkpoint moved without its envstate.msgpack resumes with fresh robots: the networks,
    optimiser and replay go on from the checkpoint."""
    first, _ = ddqn_run.states
    out = tmp_path / "moved"
    sel = load_selector(ddqn_run.out / "selector.msgpack")
    ddqn_speed.save_checkpoint(out / "checkpoint.msgpack", ddqn_run.args, first, sel.trained_over,
                               {**sel.meta, "iteration": 1, "env_steps": 4000})
    (out / "envstate.msgpack").unlink()
    args = dataclasses.replace(ddqn_run.args, resume=str(out / "checkpoint.msgpack"), out_dir=None,
                               overwrite=False, report_episodes=0)
    record = []
    stdout = run_train(ddqn_speed, args, record)
    assert "note: no envstate.msgpack of this iteration" in stdout
    assert [int(s.iteration) for s in record] == [2] and (out / "envstate.msgpack").is_file()
    assert int(record[0].replay.size) == int(first.replay.size) + 8 * 50


def test_resume_refuses_other_settings_or_experts(ddqn_run, expert_dir, tmp_path):
    ckpt = ddqn_run.out / "checkpoint.msgpack"
    _, files = load_experts(expert_dir, TIERS)
    other = dataclasses.replace(ddqn_run.args, num_envs=16, seed=3)
    with pytest.raises(CheckpointError,
                       match=r"--num-envs 8 \(this run: 16\), --seed 1 \(this run: 3\)"):
        ddqn_speed.read_checkpoint(ckpt, other, files)
    longer = dataclasses.replace(ddqn_run.args, iterations=5, out_dir=str(tmp_path))
    ddqn_speed.read_checkpoint(ckpt, longer, files)  # host settings may change
    retrained = [dict(f, sha256="0" * 64) if f["speed"] == 1.5 else f for f in files]
    with pytest.raises(CheckpointError, match="not the files it was trained over"):
        ddqn_speed.read_checkpoint(ckpt, ddqn_run.args, retrained)
    with pytest.raises(CheckpointError, match="it is a selector file"):
        ddqn_speed.read_checkpoint(ddqn_run.out / "selector.msgpack", ddqn_run.args, files)


# -- run safety ---------------------------------------------------------------------------------

@pytest.mark.parametrize("held", ["log.csv", "checkpoint.msgpack", "selector.msgpack",
                                  "policy.msgpack"])
def test_fresh_run_into_a_run_folder_is_refused(held, expert_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / held).write_bytes(b"another run's bytes")
    code, err = in_process(tiny_flags() + ["--expert-dir", str(expert_dir), "--out-dir", str(out)],
                           capsys)
    assert code == 2 and len(err) == 1, err
    how = (f"continue it with --resume {out / 'checkpoint.msgpack'}" if held == "checkpoint.msgpack"
           else "it has no checkpoint.msgpack to resume, so choose another --out-dir")
    assert err[0] == f"error: {out} already holds a run ({held}): {how}, or replace it with --overwrite"
    assert [p.name for p in out.iterdir()] == [held]
    assert (out / held).read_bytes() == b"another run's bytes"


def test_overwrite_of_the_resumed_folder_is_refused(ddqn_run, capsys):
    ckpt = ddqn_run.out / "checkpoint.msgpack"
    before = ckpt.read_bytes()
    code, err = in_process(tiny_flags() + ["--resume", str(ckpt), "--overwrite"], capsys)
    assert code == 2 and len(err) == 1 and "--overwrite would delete" in err[0], err
    assert ckpt.read_bytes() == before


def test_cpu_run_is_refused_without_allow_cpu(expert_dir, tmp_path, capsys):
    out = tmp_path / "never"
    flags = [f for f in tiny_flags() if f != "--allow-cpu"]
    code, err = in_process(flags + ["--expert-dir", str(expert_dir), "--out-dir", str(out)], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("error: no GPU or TPU found")
    assert "--allow-cpu" in err[0] and "--num-envs" in err[0]
    assert not out.exists()


def start_script(out: Path, flags: list[str], env: dict):
    """The script in a subprocess; its output lines are collected as they come."""
    proc = subprocess.Popen([sys.executable, "-u", str(REPO / "ddqn_speed.py"), *flags,
                             "--out-dir", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    return proc, lines


def wait_for_line(proc, lines, text: str, timeout: float = 600.0) -> None:
    start = time.monotonic()
    while not any(text in line for line in lines):
        assert proc.poll() is None, "".join(lines)
        assert time.monotonic() - start < timeout, "".join(lines)
        time.sleep(0.05)


def stopped_within(proc, seconds: float) -> float:
    start = time.monotonic()
    proc.wait(timeout=seconds)
    return time.monotonic() - start


def test_sigterm_inside_a_long_call_writes_the_initial_state(expert_dir, tmp_path, cache_env,
                                                             ddqn_run):
    """The signal comes while the first iteration compiles (minutes on CPU): within STOP_GRACE_S
    the run writes its initial state, says how to resume, and exits."""
    out = tmp_path / "run"
    proc, lines = start_script(out, tiny_flags(batch_size=8) + ["--expert-dir", str(expert_dir)],
                               cache_env())
    wait_for_line(proc, lines, "initial state ready: iteration 0")
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    took = stopped_within(proc, 10)
    text = "".join(lines)
    assert proc.returncode == 0 and took < 10, text
    assert "stopped by signal 15 at iteration 0/2: 0 env steps" in text, text
    assert f"wrote checkpoint.msgpack, envstate.msgpack, selector.msgpack in {out}" in text, text
    assert f"--resume {out / 'checkpoint.msgpack'}" in text
    assert read_blob(out / "checkpoint.msgpack")["iteration"] == 0
    assert load_selector(out / "selector.msgpack").meta["iteration"] == 0
    assert not list(out.glob("*.tmp"))


def test_sigterm_between_iterations_checkpoints_and_stops(expert_dir, tmp_path, cache_env,
                                                          ddqn_run):
    """With the iteration compiled (the shared run's cache), the signal after the first
    iteration stops the run at the next checkpoint, without the greedy report."""
    out = tmp_path / "run"
    proc, lines = start_script(out, tiny_flags() + ["--expert-dir", str(expert_dir)], cache_env())
    wait_for_line(proc, lines, "it     1/2")
    proc.send_signal(signal.SIGTERM)
    took = stopped_within(proc, 10)
    text = "".join(lines)
    assert proc.returncode == 0 and took < 10, text
    assert "stopped by signal 15" in text
    iteration = read_blob(out / "checkpoint.msgpack")["iteration"]
    assert iteration in (1, 2) and f"at iteration {iteration}/2" in text, text
    assert load_selector(out / "selector.msgpack").meta["iteration"] == iteration
    assert not (out / "choices.md").exists()


def test_second_signal_exits_at_once(expert_dir, tmp_path, cache_env):
    out = tmp_path / "run"
    proc, lines = start_script(out, tiny_flags() + ["--expert-dir", str(expert_dir)], cache_env())
    wait_for_line(proc, lines, "DDQN selector over")
    proc.send_signal(signal.SIGTERM)
    wait_for_line(proc, lines, "signal 15: checkpointing", timeout=5)
    proc.send_signal(signal.SIGTERM)
    took = stopped_within(proc, 3)
    text = "".join(lines)
    assert proc.returncode == 128 + signal.SIGTERM and took < 3, text
    assert "signal 15 again: exiting now" in text
    assert not out.exists()  # nothing was written yet, and no empty folder stays


# -- flags and bad input --------------------------------------------------------------------------

@pytest.mark.parametrize("root", ["assets", "assets/hard_ground"])
def test_shipped_selectors_are_the_recipes_over_the_shipped_experts(root):
    """<root>/selectors: each selector.msgpack loads alone, was trained over the very expert files
    shipped in <root>/experts, and its saved Args are its kind's recipe (`python ddqn_speed.py`,
    `python ddqn_speed.py --experts single`; a variant folder's: `python ddqn_speed.py` with its
    SELECTOR_VARIANTS flags), host settings aside, run to its end. assets/ holds the paper's
    recipe, assets/hard_ground/ the hard-ground one (its 3.5 m/s expert on the 2.5 m/s row)."""
    _, files = load_experts(REPO / root / "experts", TIERS)
    # the recipe's settings, host settings aside (a file may hold settings since removed)
    plain = lambda d, keys: {k: d.get(k) for k in keys if k not in ddqn_speed.HOST_FIELDS}  # noqa: E731
    folders = sorted(p.name for p in (REPO / root / "selectors").iterdir() if p.is_dir())
    assert set(folders) <= {"four", "single", *policy.SELECTOR_VARIANTS}, folders
    assert {"four", "single"} <= set(folders)
    for name in folders:
        if name in policy.SELECTOR_VARIANTS:
            recipe = dataclasses.replace(
                ddqn_speed.parse_args([*policy.SELECTOR_VARIANTS[name], "--allow-cpu"]),
                out_dir=None)
        else:
            recipe = ddqn_speed.recipe(name)
        path = REPO / root / "selectors" / name / "selector.msgpack"
        sel = load_selector(path)
        assert sel.speeds == recipe.speeds and policy.same_experts(sel.trained_over, files)
        saved = json.loads(read_blob(path)["args"])
        saved["env"] = with_predated_fields(saved["env"], recipe.env)
        want = json.loads(json.dumps(dataclasses.asdict(recipe)))
        assert plain(saved, want) == plain(want, want), name
        assert sel.meta["iteration"] == recipe.iterations == 40, name
        if name in ("four", "single"):
            assert sel.meta["env_steps"] == 81_920_000
        assert all(r["device"] and r["commit"] for r in sel.meta["runs"])
    assert ddqn_speed.Args().run_dir == Path("runs/ddqn_four")  # never under assets/


def test_command_line_round_trip():
    args = ddqn_speed.parse_args(["--experts", "single", "--q-hidden", "64", "64", "--allow-cpu",
                                  "--env.noise-level-min", "None", "--env.no-random-heading",
                                  "--out-dir", "a folder/x", "--gamma", "0.9"])
    flags = shlex.split(ddqn_speed.command_line(args))
    assert flags[:2] == ["python", "ddqn_speed.py"]
    assert ddqn_speed.parse_args(flags[2:]) == args
    assert ddqn_speed.command_line(ddqn_speed.Args()) == "python ddqn_speed.py"


def test_each_selector_kind_defaults_to_its_recipe(tmp_path):
    """`--experts single` alone is method 5's selector: the 2.5 m/s expert, every episode at the
    experts' training noise; the four-expert one draws each episode's level. A flag still wins."""
    out = ["--out-dir", str(tmp_path / "run")]
    parse = lambda *flags: dataclasses.replace(ddqn_speed.parse_args([*flags, *out]), out_dir=None)  # noqa: E731
    four, single = parse(), parse("--experts", "single")
    assert four == ddqn_speed.Args() == ddqn_speed.recipe("four")
    assert single == ddqn_speed.recipe("single") and single.speeds == (2.5,)
    assert (four.env.noise_level_min, single.env.noise_level_min) == (0.0, None)
    assert dataclasses.replace(single.env, noise_level_min=0.0) == four.env  # nothing else differs
    assert ddqn_speed.command_line(single) == "python ddqn_speed.py --experts single"
    assert parse("--experts=single") == single
    drawn = parse("--env.noise-level-min", "0", "--experts", "single")
    assert drawn.experts == "single" and drawn.env.noise_level_min == 0.0
    assert ddqn_speed.command_line(drawn) == "python ddqn_speed.py --experts single --env.noise-level-min 0.0"
    assert parse(*shlex.split(ddqn_speed.command_line(drawn))[2:]) == drawn


@pytest.mark.parametrize("argv, message", [
    (["--num-envs", "0"], "error: --num-envs 0 must lie in [1, 1048576]"),
    (["--iterations", "-5"], "error: --iterations -5 must lie in [1, 100000]"),
    (["--num-envs", "6"], "error: --num-envs 6 must divide by --num-maps 4"),
    (["--buffer-size", "100"], "error: --buffer-size 100 must hold one decision of every robot"),
    (["--env.terrain.seed", "997"], "error: --env.terrain.seed 997: the training maps' seeds"),
    (["--env.auto-reset"], "error: --env.auto-reset must stay off"),
    (["--decision-steps", "15"], "error: --decision-steps 15 must be even"),
    (["--decision-steps", "600"], "error: --decision-steps 600 must lie in [2, 500]"),
    (["--decision-steps", "6"], "error: --decision-steps 6 must be even (Eq. 4 takes the "
                                "window's halves) and divide the episode's 500"),
    (["--look-ahead-m", "0.05"], "error: --look-ahead-m 0.05 is shorter than the scan's spacing"),
    (["--look-ahead-lines", "0.0"], "error: Unrecognized options: --look-ahead-lines, 0.0"),
    (["--fall-penalty", "-1"], "error: --fall-penalty -1.0 must lie in [0, 1000]"),
])
def test_bad_flags_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        ddqn_speed.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(message), err


def test_missing_expert_names_the_file_and_the_command(tmp_path, capsys):
    experts = tmp_path / "experts"
    code, err = in_process(tiny_flags() + ["--expert-dir", str(experts), "--out-dir",
                                           str(tmp_path / "out")], capsys)
    assert code == 2 and err == [
        f"error: missing expert {experts}/0.5/policy.msgpack: train it with "
        f"`python ppo_expert.py --speed 0.5 --out-dir {experts}/0.5`"]
    assert not (tmp_path / "out").exists()


def test_expert_of_another_tier_is_refused(expert_dir, tmp_path, capsys):
    bad = tmp_path / "experts"
    shutil.copytree(expert_dir, bad)
    shutil.copy(expert_path(bad, 1.5), expert_path(bad, 0.5))
    code, err = in_process(tiny_flags() + ["--expert-dir", str(bad), "--out-dir",
                                           str(tmp_path / "out")], capsys)
    assert code == 2
    assert err == [f"error: {bad}/0.5/policy.msgpack is the 1.5 m/s expert, expected the 0.5 "
                   "m/s one"]
    load_experts(bad, (1.5, 2.5, 3.5))  # the others still load


def test_cli_unknown_expert_speed_fails_cleanly(tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        ddqn_speed.parse_args(["--experts", "single", "--expert-speed", "2.0", "--out-dir",
                               str(out)])
    captured = capsys.readouterr()
    check_tier_error(SimpleNamespace(returncode=e.value.code, stdout=captured.out,
                                     stderr=captured.err), out)
