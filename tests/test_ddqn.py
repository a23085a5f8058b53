"""ddqn_speed.py: the DQN maths against hand arithmetic, the replay ring, the stacked experts, the
0.4 s decision window, save -> load, a tiny end-to-end run and bad input.

The experts are small random PPO checkpoints (actor 32x32) made once per session; a DDQN chunk
takes ~60 s to compile on CPU, so the end-to-end run is made once and shared."""

import csv
import hashlib
import math
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ddqn_speed
import go1_env
from conftest import check_tier_error
import ppo_expert
from ddqn_speed import DECISION_STEPS, CheckpointError, expert_path
from go1_env import OBS_SIZE
from ppo_expert import MLP
from terrain import TERRAIN_TYPES, TIERS

REPO = Path(__file__).resolve().parents[1]
EXPERT_ARGS = dict(num_envs=4, num_steps=4, num_minibatches=1, iterations_per_chunk=1,
                   actor_hidden=(32, 32), critic_hidden=(32, 32))  # the init program of test_ppo's runs
TINY = dict(num_envs=8, num_maps=2, iterations=2, iterations_per_chunk=2, updates_per_iteration=2,
            batch_size=16, buffer_size=1000, q_hidden=(32, 32), report_episodes=8, learning_starts=1)


@pytest.fixture(scope="session")
def expert_dir(tmp_path_factory, compile_cache) -> Path:
    """<dir>/<speed>/checkpoint.msgpack: four random experts, each with its own weights and its own
    (non-trivial) observation normaliser, written by ppo_expert.save_checkpoint."""
    d = tmp_path_factory.mktemp("experts")
    args = ppo_expert.Args(speed=0.5, **EXPERT_ARGS)
    env, params = go1_env.make_env(args.env)
    init, *_ = ppo_expert.make_train(args, env, ppo_expert.make_mesh())
    rng = np.random.default_rng(0)
    for k, speed in enumerate(TIERS):
        ts = init(jax.random.PRNGKey(100 + k), params)
        obs = rng.normal(k - 1.0, 1.0 + k, size=(64, OBS_SIZE)).astype(np.float32)
        ts = ts.replace(normalizer=ppo_expert.normalizer_update(ts.normalizer, jnp.asarray(obs)))
        ppo_expert.save_checkpoint(expert_path(d, speed), ppo_expert.Args(speed=speed, **EXPERT_ARGS), ts, 0, 0.0)
    return d


def run_script(*args, env, timeout=120):
    return subprocess.run([sys.executable, str(REPO / "ddqn_speed.py"), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, env=env)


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
    return (jnp.asarray(np.repeat(ids[:, None], OBS_SIZE, 1)), jnp.asarray(ids.astype(np.int32) % 4),
            jnp.asarray(ids * 10), jnp.asarray(np.repeat(-ids[:, None], OBS_SIZE, 1)), jnp.asarray(ids % 2))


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
    assert set(np.asarray(s["obs"][:, 0]).tolist()) == {1.0, 2.0, 3.0}  # never an empty (zero) slot
    np.testing.assert_array_equal(s["reward"], s["obs"][:, 0] * 10)  # fields of one transition stay together
    np.testing.assert_array_equal(s["next_obs"][:, 0], -s["obs"][:, 0])
    full = ddqn_speed.replay_add(buf, *_batch(range(4, 11)))
    s = ddqn_speed.replay_sample(full, jax.random.PRNGKey(1), 500)
    assert set(np.asarray(s["obs"][:, 0]).tolist()) == set(range(1, 11))


@pytest.mark.parametrize("iteration, expected", [
    (0, 1.0), (25, 0.525), (50, 0.05), (75, 0.05), (99, 0.05),
])
def test_epsilon_schedule(iteration, expected):
    # 100 iterations, decaying over the first half from 1.0 to 0.05
    assert float(ddqn_speed.epsilon_at(iteration, 100, 1.0, 0.05, 0.5)) == pytest.approx(expected, abs=1e-6)


def test_epsilon_schedule_of_a_tiny_run():
    # fraction * total below one iteration: the decay takes one iteration, not a division by ~0
    assert float(ddqn_speed.epsilon_at(0, 1, 1.0, 0.05, 0.5)) == pytest.approx(1.0)
    assert float(ddqn_speed.epsilon_at(1, 1, 1.0, 0.05, 0.5)) == pytest.approx(0.05)


def test_eq4_reward():
    r = lambda v1, v2: float(ddqn_speed.eq4_reward(jnp.float32(v1), jnp.float32(v2), 8.0))  # noqa: E731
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


# -- experts and the decision window -----------------------------------------------------------

def test_stacked_action_is_each_robots_own_expert(expert_dir):
    experts, hidden, files = ddqn_speed.load_experts(expert_dir, TIERS)
    assert hidden == (32, 32) and [f["speed"] for f in files] == list(TIERS)
    assert jax.tree.leaves(experts.params)[0].shape[0] == 4  # a leading tier axis
    rng = np.random.default_rng(4)
    obs = jnp.asarray(rng.normal(1.0, 2.0, size=(6, OBS_SIZE)).astype(np.float32))
    which = jnp.array([0, 1, 2, 3, 1, 3])
    got = ddqn_speed.stacked_action(hidden, experts, which, obs)
    assert got.shape == (6, 12)
    direct = {}
    for k, speed in enumerate(TIERS):
        p = ppo_expert.load_policy(expert_path(expert_dir, speed), expect_tier=speed)
        direct[k] = np.asarray(ppo_expert.policy_action(p.actor_hidden, p.params, p.normalizer, obs))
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
        jax.debug.callback(lambda n, vx: self.calls.append((int(n), float(vx))), state.step_count, state.command[0])
        return self._env.step(params, state, action)


def test_command_changes_only_at_decisions(expert_dir):
    args = ddqn_speed.Args(expert_dir=str(expert_dir))
    env, params = go1_env.make_env(args.env, seed=0)
    experts, hidden, _ = ddqn_speed.load_experts(expert_dir, TIERS)
    rec = RecordingEnv(env)
    choices = jnp.array([1, 3])  # 1.5 m/s, then 3.5 m/s

    @jax.jit
    def two_decisions(params, experts, key):
        state = env.reset(params, key)

        def decide(state, action):
            start = state.data.qpos[:2], go1_env.yaw_of(state.data.qpos[3:7])
            state, out = ddqn_speed.decision_window(rec, hidden, params, experts, state, action, None, args.sigma)
            return state, (out, start)

        return jax.lax.scan(decide, state, choices)

    state, ((reward, next_obs, terminal, ended, speed), (xy0, yaw0)) = two_decisions(params, experts, jax.random.PRNGKey(0))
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


# -- a tiny training run ------------------------------------------------------------------------

@pytest.fixture(scope="session")
def ddqn_run(expert_dir, tmp_path_factory, run_train):
    out = tmp_path_factory.mktemp("ddqn") / "run"
    args = ddqn_speed.Args(**TINY, expert_dir=str(expert_dir), out_dir=str(out))
    record = []
    stdout = run_train(ddqn_speed, args, record)
    return SimpleNamespace(args=args, out=out, stdout=stdout, ts=record[-1])


def test_end_to_end(ddqn_run, expert_dir):
    out = ddqn_run.out
    for name in ("checkpoint.msgpack", "trainstate.msgpack", "log.csv", "curve.png", "choices.md", "choices.png"):
        assert (out / name).is_file(), name
    for name in ("curve.png", "choices.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(open(out / "log.csv")))
    steps = TINY["num_envs"] * 500  # a 10 s episode of every robot per iteration
    assert [(r["iteration"], r["env_steps"]) for r in rows] == [("0", str(steps)), ("1", str(2 * steps))]
    # no update in iteration 0 (learning_starts 1); epsilon decays over the first half (one iteration)
    assert math.isnan(float(rows[0]["losses/td_loss"])) and np.isfinite(float(rows[1]["losses/td_loss"]))
    assert [float(r["charts/epsilon"]) for r in rows] == pytest.approx([1.0, 0.05])
    for r in rows:
        assert 0.0 < float(r["charts/decision_reward"]) <= 1.0
        shares = [sum(float(r[f"choice/{name}/{s}"]) for s in TIERS) for name in TERRAIN_TYPES]
        assert all(x == pytest.approx(1.0) or x == 0.0 for x in shares) and max(shares) == pytest.approx(1.0)
    # the report: every robot decides 25 times in its 10 s episode (every 20 steps of 0.02 s)
    table = [line.split("|")[1:-1] for line in (out / "choices.md").read_text().splitlines()
             if line.startswith("| ") and "terrain type" not in line]
    assert sum(int(row[1]) for row in table) == TINY["report_episodes"] * 25
    for row in table:
        assert sum(float(c.strip().rstrip("%")) for c in row[2:6]) == pytest.approx(100.0, abs=0.3)
    sel = ddqn_speed.load_selector(out / "checkpoint.msgpack")
    assert sel.experts == "four" and sel.q_hidden == (32, 32)
    assert [f["sha256"] for f in sel.expert_files] == [
        hashlib.sha256(expert_path(expert_dir, s).read_bytes()).hexdigest() for s in TIERS]
    assert sel.q_values(jnp.zeros((3, OBS_SIZE))).shape == (3, 4)
    assert "done: 8,000 env steps" in ddqn_run.stdout


def test_selector_episodes_draw_their_noise_level(ddqn_run):
    """By default each selector episode observes with its own noise scale in [0, 1] x the
    experts' training noise (README item 21)."""
    assert ddqn_run.args.env.noise_level_min == 0.0 and ddqn_run.args.env.noise_level == 1.0
    level = np.asarray(ddqn_run.ts.env_state.noise_level).ravel()
    assert level.size == TINY["num_envs"]
    assert level.min() >= 0.0 and level.max() <= 1.0 and np.unique(level).size == level.size


def test_save_load_gives_identical_q_values(ddqn_run):
    ts = ddqn_run.ts
    assert float(ts.normalizer.count) > 100  # fitted to the rollouts: part of what is compared
    sel = ddqn_speed.load_selector(ddqn_run.out / "checkpoint.msgpack")
    rng = np.random.default_rng(5)
    obs = np.concatenate([np.asarray(ts.env_state.obs).reshape(-1, OBS_SIZE),
                          rng.normal(size=(4, OBS_SIZE))]).astype(np.float32)
    want = MLP(TINY["q_hidden"], len(TIERS)).apply({"params": ts.q_params}, ppo_expert.normalize(ts.normalizer, obs))
    got = sel.q_values(jnp.asarray(obs))
    assert got.shape == (12, 4)
    np.testing.assert_array_equal(got, want)
    assert float(jnp.std(got)) > 0


# -- bad input --------------------------------------------------------------------------------

def test_missing_expert_names_the_file_and_the_command(tmp_path, cache_env):
    experts = tmp_path / "experts"
    r = run_script("--expert-dir", str(experts), "--out-dir", str(tmp_path / "out"), env=cache_env())
    assert r.returncode != 0
    lines = (r.stdout + r.stderr).strip().splitlines()
    assert len(lines) == 1, lines
    want = (f"error: missing expert {experts}/0.5/checkpoint.msgpack: train it with "
            f"`python ppo_expert.py --speed 0.5 --out-dir {experts}/0.5`")
    assert lines[0] == want


def test_expert_of_another_tier_is_refused(expert_dir, tmp_path, cache_env):
    bad = tmp_path / "experts"
    shutil.copytree(expert_dir, bad)
    shutil.copy(expert_path(bad, 1.5), expert_path(bad, 0.5))
    r = run_script("--expert-dir", str(bad), "--out-dir", str(tmp_path / "out"), env=cache_env())
    assert r.returncode != 0
    lines = (r.stdout + r.stderr).strip().splitlines()
    assert lines == [f"error: {bad}/0.5/checkpoint.msgpack is the 1.5 m/s expert, expected the 0.5 m/s one"]
    with pytest.raises(CheckpointError, match="is the 1.5 m/s expert, expected the 0.5 m/s one"):
        ddqn_speed.load_experts(bad, TIERS)
    ddqn_speed.load_experts(bad, (1.5, 2.5, 3.5))  # the others still load


def test_cli_unknown_expert_speed_fails_cleanly(tmp_path, cache_env):
    out = tmp_path / "never"
    r = run_script("--experts", "single", "--expert-speed", "2.0", "--out-dir", str(out), env=cache_env())
    check_tier_error(r, out)
