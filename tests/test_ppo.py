"""ppo_expert.py: the PPO maths against hand-computed values, the checkpoint and policy files
(save -> load, resume, refused files), the NaN guard, two devices, run safety (stop signals, run
folders, the CPU refusal) and a tiny end-to-end run of the script.

Compiling a training iteration takes ~30 s on CPU. Every training run here has the same shapes
(TINY), so the test run's persistent compilation cache (conftest `compile_cache`) compiles it once
and every later run, in this process or in a subprocess, loads it. The stop-signal tests run the
script at its default settings and signal it before its first iteration is compiled.
"""

import csv
import dataclasses
import json
import math
import re
import select
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro
from flax import traverse_util
from scipy import integrate, stats

from conftest import check_tier_error, with_predated_fields
import go1_env
import ppo_expert
from dual_layer import run as run_lib
from dual_layer.policy import load_policy, policy_action
from dual_layer.run import CheckpointError, read_blob, write_blob
from ppo_expert import Args

REPO = Path(__file__).resolve().parents[1]
TINY = dict(speed=0.5, num_envs=4, num_steps=4, num_minibatches=1,
            actor_hidden=(32, 32), critic_hidden=(32, 32))
TINY_FLAGS = ["--speed", "0.5", "--num-envs", "4", "--num-steps", "4", "--num-minibatches", "1",
              "--actor-hidden", "32", "32", "--critic-hidden", "32", "32",
              "--allow-cpu"]
STEPS = 16  # env steps per iteration: 4 robots x 4 steps


def flat_payload(path) -> dict:
    """Every array a checkpoint restores from (params, optimizer, normaliser, lr, key, ...), flat."""
    p = read_blob(path)
    tree = {k: p[k] for k in ("params", "opt_state", "normalizer", "lr", "command_range", "key",
                              "iteration")}
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(tree).items()}


def read_log(path) -> list[dict]:
    return list(csv.DictReader(open(path)))


def run_script(*args, env, timeout=300):
    return subprocess.run([sys.executable, str(REPO / "ppo_expert.py"), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, env=env)


def files(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


# -- PPO maths --------------------------------------------------------------------------------

def test_compute_gae_matches_a_python_loop():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 7, 3, 0.9, 0.8
    reward, value = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    last_value = rng.normal(size=N)
    done = np.zeros((T, N), bool)
    done[2, 0] = done[4, 1] = done[5, 1] = done[T - 1, 2] = True  # mid-rollout, twice in a row, at the end
    adv_want = np.zeros((T, N))
    for n in range(N):
        next_adv, next_value = 0.0, last_value[n]
        for t in reversed(range(T)):
            nonterminal = 0.0 if done[t, n] else 1.0
            delta = reward[t, n] + gamma * next_value * nonterminal - value[t, n]
            next_adv = delta + gamma * lam * nonterminal * next_adv
            adv_want[t, n], next_value = next_adv, value[t, n]
    adv, ret = ppo_expert.compute_gae(jnp.asarray(reward), jnp.asarray(value), jnp.asarray(done),
                                      jnp.asarray(last_value), gamma, lam)
    np.testing.assert_allclose(adv, adv_want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, adv_want + value, rtol=1e-5, atol=1e-6)


def test_compute_gae_by_hand():
    # two steps, the episode ends after the first: no bootstrap across it
    r, v, last, g, lam = np.array([[1.0], [2.0]]), np.array([[0.5], [0.25]]), np.array([4.0]), 0.5, 0.5
    adv, _ = ppo_expert.compute_gae(jnp.asarray(r), jnp.asarray(v), jnp.array([[True], [False]]),
                                    jnp.asarray(last), g, lam)
    a1 = 2.0 + 0.5 * 4.0 - 0.25  # 3.75
    a0 = 1.0 - 0.5  # done: neither V(s1) nor a1 flows back
    np.testing.assert_allclose(adv[:, 0], [a0, a1], rtol=1e-6)
    adv, _ = ppo_expert.compute_gae(jnp.asarray(r), jnp.asarray(v), jnp.array([[False], [False]]),
                                    jnp.asarray(last), g, lam)
    np.testing.assert_allclose(adv[:, 0], [1.0 + 0.5 * 0.25 - 0.5 + 0.25 * a1, a1], rtol=1e-6)


def test_policy_loss_by_hand():
    ratio = np.array([0.5, 1.0, 1.5, 0.5])
    adv = np.array([1.0, -1.0, 2.0, -2.0])
    # per sample max(-A r, -A clip(r, 0.8, 1.2)):
    # [max(-0.5, -0.8), max(1, 1), max(-3, -2.4), max(1, 1.6)] = [-0.5, 1, -2.4, 1.6]
    loss = ppo_expert.policy_loss_fn(jnp.log(jnp.asarray(ratio)), jnp.zeros(4), jnp.asarray(adv), 0.2)
    assert float(loss) == pytest.approx((-0.5 + 1.0 - 2.4 + 1.6) / 4, abs=1e-6)


def test_value_loss_by_hand():
    value, old, ret = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.9, 2.5, 2.5]), jnp.array([2.0, 1.0, 2.6])
    unclipped = ppo_expert.value_loss_fn(value, old, ret, 0.2, clip_value=False)
    assert float(unclipped) == pytest.approx((1.0 + 1.0 + 0.16) / 3, abs=1e-6)
    # clipped values: 0.9 + 0.1 = 1.0 (inside the clip), 2.5 - 0.2 = 2.3, 2.5 + 0.2 = 2.7;
    # squared errors 1.0 / 1.69 / 0.01 against unclipped 1.0 / 1.0 / 0.16, the larger of each kept
    clipped = ppo_expert.value_loss_fn(value, old, ret, 0.2, clip_value=True)
    assert float(clipped) == pytest.approx((1.0 + 1.69 + 0.16) / 3, abs=1e-6)


def test_gaussian_logp_is_the_normal_density():
    rng = np.random.default_rng(1)
    mean, log_std, action = rng.normal(size=(5, 12)), rng.normal(scale=0.5, size=12), rng.normal(size=(5, 12))
    want = stats.norm.logpdf(action, mean, np.exp(log_std)).sum(-1)
    got = ppo_expert.gaussian_logp(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_gaussian_kl_closed_forms_and_quadrature():
    kl = lambda m0, s0, m1, s1: float(ppo_expert.gaussian_kl(  # noqa: E731
        jnp.atleast_1d(m0), jnp.log(jnp.atleast_1d(s0)), jnp.atleast_1d(m1), jnp.log(jnp.atleast_1d(s1))))
    assert kl(0.0, 1.0, 1.0, 1.0) == pytest.approx(0.5, abs=1e-6)  # unit variances: (dmu)^2 / 2
    assert kl(0.0, 1.0, 0.0, 2.0) == pytest.approx(math.log(2) + 1 / 8 - 0.5, abs=1e-6)
    assert kl(0.3, 0.7, 0.3, 0.7) == pytest.approx(0.0, abs=1e-6)
    # KL(old || new), not the reverse: integrate p_old log(p_old / p_new) in one dimension
    m0, s0, m1, s1 = 0.2, 0.5, -0.4, 1.3
    p, q = stats.norm(m0, s0), stats.norm(m1, s1)
    want, _ = integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -10, 10)
    assert kl(m0, s0, m1, s1) == pytest.approx(want, rel=1e-5)
    assert kl(m1, s1, m0, s0) != pytest.approx(want, rel=1e-2)
    # summed over action dimensions
    two = ppo_expert.gaussian_kl(jnp.array([m0, 0.0]), jnp.log(jnp.array([s0, 1.0])),
                                 jnp.array([m1, 1.0]), jnp.log(jnp.array([s1, 1.0])))
    assert float(two) == pytest.approx(want + 0.5, rel=1e-5)


@pytest.mark.parametrize("lr, kl, expected", [
    (1e-3, 0.05, 1e-3 / 1.5),  # KL > 2 desired: shrink
    (1e-3, 0.001, 1.5e-3),  # KL < desired / 2: grow
    (1e-3, 0.01, 1e-3),  # in between: keep
    (1e-3, 0.02, 1e-3),  # the bounds themselves keep
    (1e-3, 0.005, 1e-3),
    (1e-3, 0.0, 1e-3),  # KL exactly 0 (nothing measured) keeps
    (1.2e-5, 1.0, 1e-5),  # floor
    (9e-3, 1e-4, 1e-2),  # ceiling
])
def test_adapt_lr(lr, kl, expected):
    assert float(ppo_expert.adapt_lr(jnp.float32(lr), jnp.float32(kl), 0.01)) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("hi, tracking, expected_hi", [
    (1.0, 0.9, 1.5),  # tracks well: widen by 0.5
    (1.0, 0.8, 1.0),  # at the threshold: not above it
    (1.0, 0.5, 1.0),
    (1.2, 0.9, 1.5),  # capped at the tier's top
    (1.5, 0.95, 1.5),
])
def test_command_curriculum(hi, tracking, expected_hi):
    out = ppo_expert.command_curriculum(jnp.array([-1.0, hi]), jnp.float32(tracking), 1.5)
    np.testing.assert_allclose(out, [-1.0, expected_hi], rtol=1e-6)


def test_the_command_curriculum_judges_the_robots_off_the_edges():
    """Steps on the 'edges' robot leave the curriculum's tracking mean; without any it is the
    plain mean."""
    weight = 0.02
    reward = weight * jnp.array([[0.9, 0.2, 0.9], [0.7, 0.1, 0.9]])  # [T, N]
    edges = jnp.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    assert float(ppo_expert.curriculum_tracking(reward, edges, weight)) == pytest.approx(0.85)
    assert float(ppo_expert.curriculum_tracking(reward, 0 * edges, weight)) == pytest.approx(3.7 / 6)
    out = ppo_expert.command_curriculum(jnp.array([-1.0, 3.0]),
                                        ppo_expert.curriculum_tracking(reward, edges, weight), 3.5)
    assert float(out[1]) == 3.5  # held back at 3.0 by the mean over all robots (0.62)


def test_normalizer_folds_batches_like_their_concatenation():
    rng = np.random.default_rng(2)
    a = rng.normal(3.0, 2.0, size=(3, 40, 235)).astype(np.float32)  # [T, N, 235]: leading axes fold too
    b = rng.normal(-1.0, 0.5, size=(70, 235)).astype(np.float32)
    both = np.concatenate([a.reshape(-1, 235), b])
    init = ppo_expert.normalizer_init()
    folded = ppo_expert.normalizer_update(ppo_expert.normalizer_update(init, jnp.asarray(a)), jnp.asarray(b))
    at_once = ppo_expert.normalizer_update(init, jnp.asarray(both))
    for f in ("mean", "var", "count"):
        np.testing.assert_allclose(getattr(folded, f), getattr(at_once, f), rtol=1e-5, atol=1e-5)
    # the prior (count 1e-4) is negligible: the statistics of the 190 samples
    np.testing.assert_allclose(folded.mean, both.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(folded.var, both.var(0), rtol=1e-5, atol=1e-5)
    assert float(folded.count) == pytest.approx(len(both), abs=1e-3)
    x = rng.normal(size=(5, 235)).astype(np.float32)
    x[0, 0] = 1e3  # an outlier is clipped at 10 standard deviations
    want = np.clip((x - both.mean(0)) / np.sqrt(both.var(0) + 1e-8), -10, 10)
    got = ppo_expert.normalize(folded, jnp.asarray(x))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert float(got[0, 0]) == 10.0


# -- training runs (one compiled program for all of them) --------------------------------------

@pytest.fixture(scope="package")
def ppo_runs(tmp_path_factory, compile_cache, run_train):
    """Four iterations at once ("four"); two ("two", kept), then resumed to four ("resumed")."""
    d = tmp_path_factory.mktemp("ppo")
    record = []
    out = {"four": run_train(ppo_expert, Args(**TINY, total_timesteps=4 * STEPS, out_dir=str(d / "four")), record)}
    out["two"] = run_train(ppo_expert, Args(**TINY, total_timesteps=2 * STEPS, out_dir=str(d / "resumed")))
    shutil.copytree(d / "resumed", d / "two")
    out["resumed"] = run_train(ppo_expert, Args(**TINY, total_timesteps=4 * STEPS,
                                                resume=str(d / "resumed" / "checkpoint.msgpack")))
    return SimpleNamespace(four=d / "four", two=d / "two", resumed=d / "resumed", out=out, four_ts=record[-1])


def test_resume_continues_exactly(ppo_runs):
    out = ppo_runs.out["resumed"]
    assert "initial state ready: iteration 2, 32 env steps" in out
    assert "start fresh episodes" not in out  # the robots went on with their episodes
    its = [line.split("|")[0].split()[1] for line in out.splitlines() if line.startswith("it ")]
    assert its == ["3/4", "4/4"]  # it ran the last two iterations only
    four, resumed = flat_payload(ppo_runs.four / "checkpoint.msgpack"), flat_payload(ppo_runs.resumed / "checkpoint.msgpack")
    assert four.keys() == resumed.keys() and len(four) > 20
    for k in four:
        np.testing.assert_array_equal(resumed[k], four[k], err_msg=k)
    assert int(four["iteration"]) == 4
    # iterations 3-4 did move the parameters (the equality above is not that of two idle runs)
    two = flat_payload(ppo_runs.two / "checkpoint.msgpack")
    assert np.abs(two["params/actor/Dense_0/kernel"] - four["params/actor/Dense_0/kernel"]).max() > 1e-5
    # the curve continues: rows 0-1 of the first half, 2-3 of the resumed run, as in one run
    log4, logr = read_log(ppo_runs.four / "log.csv"), read_log(ppo_runs.resumed / "log.csv")
    assert [r["iteration"] for r in logr] == ["0", "1", "2", "3"]
    for r4, rr in zip(log4, logr):
        for k in r4:
            if k != "charts/SPS":
                assert float(rr[k]) == pytest.approx(float(r4[k]), rel=1e-6, abs=1e-9, nan_ok=True), k
    # provenance: both runs, in order, each with its command, commit, card and wall time, and the
    # totals of the whole run
    meta = json.loads(read_blob(ppo_runs.resumed / "checkpoint.msgpack")["meta"])
    first, second = meta["runs"]
    assert "--resume" not in first["command"] and "--resume" in second["command"]
    assert first["device"] == second["device"] == run_lib.machine()
    assert all(re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?|unknown", r["commit"]) for r in (first, second))
    assert first["wall_time_s"] > 0 and second["wall_time_s"] > 0
    assert meta["wall_time_s"] == pytest.approx(first["wall_time_s"] + second["wall_time_s"], abs=0.11)
    assert meta["env_steps"] == 4 * STEPS and meta["iteration"] == 4
    assert load_policy(ppo_runs.resumed / "policy.msgpack").meta == meta


def test_resume_without_envstate_starts_fresh_episodes(ppo_runs, run_train, tmp_path, monkeypatch):
    """...and a resume on another card (another machine, the files carried over) records that card."""
    d = tmp_path / "no_envstate"
    shutil.copytree(ppo_runs.two, d)
    (d / "envstate.msgpack").unlink()
    here = run_lib.machine()
    monkeypatch.setattr(run_lib, "machine", lambda: "NVIDIA H200")
    record = []
    out = run_train(ppo_expert, Args(**TINY, total_timesteps=3 * STEPS, resume=str(d / "checkpoint.msgpack")),
                    record)
    assert "the robots start fresh episodes" in out
    assert int(record[-1].iteration) == 3
    meta = load_policy(d / "policy.msgpack").meta
    assert [r["device"] for r in meta["runs"]] == [here, "NVIDIA H200"]
    before = load_policy(ppo_runs.two / "policy.msgpack").meta
    assert meta["runs"][0] == before["runs"][0]  # the earlier run's entry is kept as it was
    assert meta["wall_time_s"] > before["wall_time_s"]
    saved = read_blob(ppo_runs.two / "envstate.msgpack")["state"]
    assert saved["obs"].shape == (4, 235)  # the file it lacked held the robots of iteration 2


def test_a_resume_runs_the_program_of_a_fresh_run(ppo_runs):
    """Every leaf of a restored TrainState has a fresh run's type (dtype, shape, weak type), so a
    resume compiles the fresh run's iteration: one compilation-cache entry serves both."""
    args = Args(**TINY, total_timesteps=4 * STEPS)
    env, env_params = go1_env.make_env(args.env)
    init, _ = ppo_expert.make_train(args, env, ppo_expert.make_mesh())
    fresh = init(jax.random.PRNGKey(args.seed), env_params)
    ckpt = ppo_runs.two / "checkpoint.msgpack"
    restored, robots = run_lib.restore(fresh, read_blob(ckpt), ppo_expert.SAVED,
                                       ckpt.with_name("envstate.msgpack"),
                                       lambda s: go1_env.expand_state(env_params, s))
    kinds = lambda ts: [(x.dtype, x.shape, x.weak_type) for x in jax.tree.leaves(ts)]  # noqa: E731
    assert robots is not None and kinds(restored) == kinds(fresh)


def test_resume_names_the_env_settings_that_differ(ppo_runs):
    """A resume runs with the command line's env settings; the ones that differ from the file's are
    named (a handover setting not passed again would silently fall back to its default)."""
    payload = read_blob(ppo_runs.two / "checkpoint.msgpack")
    args = Args(**TINY)
    assert ppo_expert.env_changes(payload, args) == []
    env = dataclasses.replace(args.env, start_speed_max=3.5,
                              terrain=dataclasses.replace(args.env.terrain, seed=args.env.terrain.seed + 1))
    changed = ppo_expert.env_changes(payload, dataclasses.replace(args, env=env))
    assert sorted(changed) == sorted(["start_speed_max: None -> 3.5",
                                      f"terrain.seed: {args.env.terrain.seed} -> {args.env.terrain.seed + 1}"])


def test_save_load_gives_the_identical_action(ppo_runs, tmp_path):
    ts = ppo_runs.four_ts  # the TrainState the last checkpoint was written from
    alone = tmp_path / "alone" / "policy.msgpack"  # the light file needs nothing beside it
    alone.parent.mkdir()
    shutil.copy(ppo_runs.four / "policy.msgpack", alone)
    policy = load_policy(alone, expect_tier=0.5)
    assert policy.tier == 0.5 and policy.actor_hidden == (32, 32) and policy.env_config["tier"] == 0.5
    assert float(ts.normalizer.count) > 4 * STEPS - 1  # the normaliser has seen the rollouts: it matters here
    rng = np.random.default_rng(3)
    obs = np.concatenate([np.asarray(ts.env_state.obs), rng.normal(size=(4, 235))]).astype(np.float32)
    actor, _ = ppo_expert.make_networks(TINY["actor_hidden"], TINY["critic_hidden"])
    want = actor.apply({"params": ts.params["actor"]}, ppo_expert.normalize(ts.normalizer, jnp.asarray(obs)))
    got = policy_action(policy.actor_hidden, policy.params, policy.normalizer, jnp.asarray(obs))
    assert got.shape == (8, 12)
    np.testing.assert_array_equal(got, want)
    assert float(jnp.abs(got).max()) > 0
    assert policy.meta["iteration"] == 4 and policy.meta["env_steps"] == 4 * STEPS
    assert set(policy.meta) == {"runs", "wall_time_s", "env_steps", "iteration", "date"}
    (run,) = policy.meta["runs"]
    assert set(run) == {"command", "commit", "device", "date", "wall_time_s"}


@pytest.fixture(scope="package")
def cli_run(tmp_path_factory, cache_env):
    out = tmp_path_factory.mktemp("ppo_cli") / "run"
    r = run_script(*TINY_FLAGS, "--total-timesteps", str(2 * STEPS), "--out-dir", str(out), env=cache_env())
    return r, out


def test_script_end_to_end(cli_run, ppo_runs):
    r, out = cli_run
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 device(s)" in r.stdout and "done at iteration 2/2: 32 env steps" in r.stdout
    assert f"evaluate: python evaluate.py --expert {out / 'policy.msgpack'}" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(ppo_expert.RUN_FILES)
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = read_log(out / "log.csv")
    assert [(r_["iteration"], r_["env_steps"]) for r_ in rows] == [("0", "16"), ("1", "32")]
    for k in ("charts/episodic_return", "charts/SPS", "losses/value_loss", "losses/policy_loss",
              "losses/approx_kl", "reward/tracking_lin_vel", "curriculum/command_max"):
        assert np.isfinite([float(r_[k]) for r_ in rows]).all(), k
    policy = load_policy(out / "policy.msgpack", expect_tier=0.5)
    assert policy.tier == 0.5 and policy.actor_hidden == (32, 32)
    with pytest.raises(CheckpointError, match="is the 0.5 m/s expert, expected the 1.5 m/s one"):
        load_policy(out / "policy.msgpack", expect_tier=1.5)
    # the recorded command line is the one that ran, and parses back into the same Args
    want = Args(**TINY, total_timesteps=2 * STEPS, out_dir=str(out), allow_cpu=True)
    (run,) = policy.meta["runs"]
    command = run["command"]
    assert command == ppo_expert.command_line(want) and run["device"] == run_lib.machine()
    assert run["wall_time_s"] == policy.meta["wall_time_s"] > 0
    assert tyro.cli(Args, args=shlex.split(command)[2:]) == want
    # the flags parse into the same Args as the in-process run of two iterations: same result
    cli, two = flat_payload(out / "checkpoint.msgpack"), flat_payload(ppo_runs.two / "checkpoint.msgpack")
    for k in cli:
        np.testing.assert_array_equal(cli[k], two[k], err_msg=k)


def test_command_line_round_trips_through_tyro():
    env = dataclasses.replace(Args().env, curriculum=False, start_speed_max=3.5, terrain_tier=2.5,
                              command_range=(-0.5, 1.0),
                              terrain=dataclasses.replace(Args().env.terrain, seed=3))
    args = Args(speed=3.5, num_envs=64, adaptive_lr=False, allow_cpu=True, actor_hidden=(64, 32),
                resume="runs/a b/checkpoint.msgpack", learning_rate=3e-4, env=env)
    command = ppo_expert.command_line(args)
    assert command.startswith("python ppo_expert.py --speed 3.5 --num-envs 64 ")
    for flag in ("--no-adaptive-lr", "--env.no-curriculum", "--env.terrain.seed 3", "--actor-hidden 64 32",
                 "'runs/a b/checkpoint.msgpack'"):
        assert flag in command, flag
    assert tyro.cli(Args, args=shlex.split(command)[2:]) == args
    assert ppo_expert.command_line(Args(speed=0.5)) == "python ppo_expert.py --speed 0.5"


def test_two_devices_train_like_one(cli_run, tmp_path, cache_env):
    _, one = cli_run
    out = tmp_path / "two_devices"
    r = run_script(*TINY_FLAGS, "--total-timesteps", str(2 * STEPS), "--out-dir", str(out),
                   env=cache_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 device(s)" in r.stdout  # the robots really were split over two devices
    a, b = flat_payload(one / "checkpoint.msgpack"), flat_payload(out / "checkpoint.msgpack")
    assert a.keys() == b.keys()
    moved = 0
    for k in a:
        if k.startswith(("params/", "normalizer/", "lr", "opt_state/")):
            np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=k)
            moved += 1
    assert moved > 20


# -- the shipped experts ----------------------------------------------------------------------

@pytest.mark.parametrize("speed", [0.5, 1.5, 2.5, 3.5])
def test_shipped_expert_is_a_light_policy_file(speed):
    path = REPO / "assets" / "experts" / str(speed) / "policy.msgpack"
    assert path.stat().st_size <= 1_500_000
    assert not (path.parent / "checkpoint.msgpack").exists()  # critic and optimiser stay out of git
    policy = load_policy(path, expect_tier=speed)
    assert policy.actor_hidden == (512, 256, 128) and policy.env_config["tier"] == speed
    # made by the tier's recipe (`python ppo_expert.py --speed S`, resumed in chunks), run to its end
    recipe = Args(speed=speed)
    meta = policy.meta
    assert len(meta["runs"]) >= 1 and all(r["device"] and r["commit"] for r in meta["runs"])
    # `--env.terrain-tier S` (the tier's own row) names what the default does: it counts as unset
    own_row = lambda env: dataclasses.replace(env, terrain_tier=None) if env.terrain_tier == speed else env  # noqa: E731
    for run in meta["runs"]:
        args = tyro.cli(Args, args=shlex.split(run["command"])[2:])
        host = dict(out_dir=None, resume=None, overwrite=False,
                    checkpoint_every_s=recipe.checkpoint_every_s, env=own_row(args.env))
        assert dataclasses.replace(args, **host) == recipe, run["command"]
    saved_env = with_predated_fields(policy.env_config, recipe.env)
    if saved_env.get("terrain_tier") == speed:
        saved_env["terrain_tier"] = None
    assert saved_env == json.loads(json.dumps(dataclasses.asdict(recipe.env)))
    assert meta["iteration"] == recipe.num_iterations and meta["env_steps"] >= ppo_expert.TIER_STEPS[speed]
    assert meta["wall_time_s"] == pytest.approx(sum(r["wall_time_s"] for r in meta["runs"]), abs=0.1 * len(meta["runs"]))
    rows = read_log(path.parent / "log.csv")  # the shipped log ends where the policy does
    assert int(rows[-1]["iteration"]) == meta["iteration"] - 1 and int(rows[-1]["env_steps"]) == meta["env_steps"]
    obs = np.random.default_rng(0).normal(size=(3, 235)).astype(np.float32)
    action = policy_action(policy.actor_hidden, policy.params, policy.normalizer, jnp.asarray(obs))
    assert action.shape == (3, 12) and np.isfinite(np.asarray(action)).all()


# -- bad input --------------------------------------------------------------------------------

def test_cli_unknown_speed_fails_cleanly(tmp_path, cache_env):
    out = tmp_path / "never"
    r = run_script("--speed", "2.0", "--out-dir", str(out), env=cache_env(), timeout=120)
    check_tier_error(r, out)
    assert r.returncode == 2


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def test_fresh_run_into_a_run_folder_is_refused(ppo_runs, tmp_path, capsys):
    d = tmp_path / "run"
    shutil.copytree(ppo_runs.two, d)
    before = files(d)
    with pytest.raises(SystemExit) as e:
        ppo_expert.parse_args(["--out-dir", str(d), "--allow-cpu"])
    assert e.value.code == 2
    line = one_error_line(capsys)
    assert str(d) in line and f"--resume {d / 'checkpoint.msgpack'}" in line and "--overwrite" in line
    assert files(d) == before
    # resuming it there is fine; --overwrite with that resume would delete what it continues
    assert ppo_expert.parse_args([*TINY_FLAGS, "--resume", str(d / "checkpoint.msgpack")]).run_dir == d
    with pytest.raises(SystemExit):
        ppo_expert.parse_args([*TINY_FLAGS, "--resume", str(d / "checkpoint.msgpack"), "--overwrite"])
    assert "--overwrite would delete" in one_error_line(capsys)
    assert files(d) == before


def test_overwrite_replaces_the_run(ppo_runs, tmp_path, run_train):
    d = tmp_path / "run"
    shutil.copytree(ppo_runs.two, d)
    before = files(d)
    args = ppo_expert.parse_args([*TINY_FLAGS, "--total-timesteps", str(STEPS), "--out-dir", str(d),
                                  "--overwrite"])
    run_train(ppo_expert, args)
    after = files(d)
    assert sorted(after) == sorted(ppo_expert.RUN_FILES)
    assert all(after[name] != before[name] for name in before)
    assert [r["iteration"] for r in read_log(d / "log.csv")] == ["0"]  # none of the old rows
    meta = load_policy(d / "policy.msgpack").meta
    assert meta["iteration"] == 1 and len(meta["runs"]) == 1 and "--overwrite" in meta["runs"][0]["command"]
    assert read_blob(d / "envstate.msgpack")["iteration"] == 1


def test_cpu_training_is_refused_without_allow_cpu(tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as e:
        ppo_expert.main(ppo_expert.parse_args(["--out-dir", str(out)]))
    assert e.value.code == 2
    line = one_error_line(capsys)
    assert "--allow-cpu" in line and "--num-envs" in line
    assert not out.exists()


def test_relational_flag_checks(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        ppo_expert.parse_args(["--num-envs", "6", "--num-minibatches", "4", "--out-dir", str(tmp_path / "x")])
    assert e.value.code == 2
    assert one_error_line(capsys) == "error: --num-envs 6 must divide by --num-minibatches 4"
    with pytest.raises(SystemExit):
        ppo_expert.parse_args(["--resume", str(tmp_path / "absent.msgpack")])
    assert f"no file at {tmp_path / 'absent.msgpack'}" in one_error_line(capsys)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("change, differs", [
    ({"speed": 1.5}, "tier: 0.5 vs 1.5"),
    ({"actor_hidden": (64, 64)}, "actor_hidden: [32, 32] vs [64, 64]"),
    ({"critic_hidden": (32,)}, "critic_hidden: [32, 32] vs [32]"),
])
def test_resume_refuses_another_tier_or_network(ppo_runs, change, differs):
    ckpt = ppo_runs.two / "checkpoint.msgpack"
    with pytest.raises(CheckpointError) as e:
        ppo_expert.read_checkpoint(ckpt, Args(**{**TINY, **change}, resume=str(ckpt)))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"cannot resume {ckpt}") and differs in msg
    others = [d for c, d in [("speed", "tier:"), ("actor_hidden", "actor_hidden:"), ("critic_hidden", "critic_hidden:")]
              if c not in change]
    assert not any(o in msg for o in others)  # only what differs is named


@pytest.mark.parametrize("name", ["checkpoint.msgpack", "policy.msgpack"])
def test_truncated_or_corrupt_file_is_refused(ppo_runs, tmp_path, name):
    raw = (ppo_runs.two / name).read_bytes()
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0x01
    cases = {"good": raw, "truncated": raw[:len(raw) // 2], "flipped": bytes(flipped), "header": b"PK\x03\x04" + raw[4:]}
    paths = {}
    for case, data in cases.items():
        paths[case] = tmp_path / case / name
        paths[case].parent.mkdir()
        paths[case].write_bytes(data)
    load = {"policy.msgpack": lambda p: load_policy(p, expect_tier=0.5),
            "checkpoint.msgpack": lambda p: ppo_expert.read_checkpoint(p, Args(**TINY))}[name]
    load(paths["good"])
    for case, expected in (("truncated", "truncated or corrupt"), ("flipped", "truncated or corrupt"),
                           ("header", "bad header")):
        with pytest.raises(CheckpointError) as e:
            load(paths[case])
        msg = str(e.value)
        assert "\n" not in msg and str(paths[case]) in msg and expected in msg, msg
    with pytest.raises(CheckpointError, match="no file at"):
        load(tmp_path / "absent.msgpack")


def test_each_file_kind_refuses_the_other(ppo_runs):
    ckpt, policy = ppo_runs.two / "checkpoint.msgpack", ppo_runs.two / "policy.msgpack"
    with pytest.raises(CheckpointError) as e:
        load_policy(ckpt)
    assert str(e.value) == (f"{ckpt} is not an expert policy file: it is a training checkpoint (for "
                            "--resume); load the policy.msgpack written beside it")
    with pytest.raises(CheckpointError, match=f"cannot resume {policy}: it is an expert policy file"):
        ppo_expert.read_checkpoint(policy, Args(**TINY))
    with pytest.raises(CheckpointError, match="is not an expert policy file: it is of format"):
        load_policy(ppo_runs.two / "envstate.msgpack")
    assert policy.stat().st_size < ckpt.stat().st_size / 2  # no critic, no optimiser


def test_nan_stops_a_resumed_run_and_keeps_its_checkpoint(ppo_runs, tmp_path, run_train):
    d = tmp_path / "run"
    shutil.copytree(ppo_runs.two, d)
    ckpt = d / "checkpoint.msgpack"
    payload = read_blob(ckpt)
    payload["lr"] = float("nan")  # the next update turns every parameter into NaN
    write_blob(ckpt, payload)
    before = files(d)
    with pytest.raises(SystemExit) as e:
        run_train(ppo_expert, Args(**TINY, total_timesteps=4 * STEPS, resume=str(ckpt)))
    msg = str(e.value.code)
    assert "\n" not in msg and msg.startswith("error: NaN in ") and "during iteration 2;" in msg, msg
    assert msg.endswith(f"last good checkpoint: {ckpt} (iteration 2)")
    assert files(d) == before  # checkpoint, envstate, policy and log untouched


def test_nan_in_a_fresh_run_writes_nothing(tmp_path, run_train):
    d = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        run_train(ppo_expert, Args(**TINY, total_timesteps=2 * STEPS, out_dir=str(d), learning_rate=float("nan")))
    msg = str(e.value.code)
    assert "\n" not in msg and msg.startswith("error: NaN in ") and "during iteration 0;" in msg, msg
    assert msg.endswith("last good checkpoint: none written yet")
    assert not d.exists()  # no empty folder either


# -- stop signals (the script at its default settings) -----------------------------------------

READY = "initial state ready"


def start_until_ready(cache_env, *flags, timeout=300) -> tuple[subprocess.Popen, list[str]]:
    """The script started with `flags`, once it has printed READY (its state exists)."""
    p = subprocess.Popen([sys.executable, str(REPO / "ppo_expert.py"), *flags], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, cwd=REPO, env=cache_env(), bufsize=1)
    lines, deadline = [], time.monotonic() + timeout
    while not any(line.startswith(READY) for line in lines):
        ready, _, _ = select.select([p.stdout], [], [], max(0.0, deadline - time.monotonic()))
        line = p.stdout.readline() if ready else ""
        if not line:
            p.kill()
            pytest.fail("no '" + READY + "' line; output:\n" + "".join(lines) + p.stdout.read())
        lines.append(line)
    return p, lines


def signal_and_wait(p: subprocess.Popen, delays: list[float], limit: float = 10.0) -> tuple[str, float]:
    """SIGTERM at each delay (s, after the first); the rest of the output and the seconds from the
    first signal to the exit."""
    t = time.monotonic()
    for delay in delays:
        time.sleep(max(0.0, t + delay - time.monotonic()))
        p.send_signal(signal.SIGTERM)
    try:
        rest, _ = p.communicate(timeout=limit + 20)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail(f"still running {limit + 20} s after SIGTERM")
    return rest, time.monotonic() - t


@pytest.fixture(scope="package")
def stopped_run(tmp_path_factory, cache_env):
    """A default run, SIGTERM'd once its initial state exists (its first iteration still compiling)."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    p, lines = start_until_ready(cache_env, "--allow-cpu", "--out-dir", str(out))
    rest, seconds = signal_and_wait(p, [0.0])
    return SimpleNamespace(out=out, code=p.returncode, seconds=seconds, text="".join(lines) + rest)


def test_sigterm_checkpoints_the_initial_state(stopped_run, tmp_path):
    out = stopped_run.out
    assert stopped_run.code == 0 and stopped_run.seconds < 10, stopped_run.text
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.msgpack", "envstate.msgpack", "policy.msgpack"]
    assert "stopped by signal 15 at iteration 0/" in stopped_run.text
    assert f"resume: python ppo_expert.py --speed 2.5 --resume {out / 'checkpoint.msgpack'} --allow-cpu" \
        in stopped_run.text
    payload = ppo_expert.read_checkpoint(out / "checkpoint.msgpack", Args())
    assert payload["iteration"] == 0
    assert read_blob(out / "envstate.msgpack")["state"]["obs"].shape == (Args().num_envs, 235)
    # at the default widths the light file stays small and loads on its own
    assert (out / "policy.msgpack").stat().st_size <= 1_500_000
    alone = tmp_path / "policy.msgpack"
    shutil.copy(out / "policy.msgpack", alone)
    policy = load_policy(alone, expect_tier=2.5)
    assert policy.actor_hidden == Args().actor_hidden
    assert [r["command"] for r in policy.meta["runs"]] == [f"python ppo_expert.py --speed 2.5 --out-dir {out} --allow-cpu"]
    kernel = payload["params"]["actor"]["Dense_0"]["kernel"]
    np.testing.assert_array_equal(policy.params["Dense_0"]["kernel"], kernel)


def test_second_sigterm_exits_at_once(stopped_run, tmp_path, cache_env):
    # resumed in its own folder: a second signal during the stop leaves the good checkpoint as it was
    d = tmp_path / "run"
    shutil.copytree(stopped_run.out, d)
    before = files(d)
    p, _ = start_until_ready(cache_env, "--allow-cpu", "--resume", str(d / "checkpoint.msgpack"))
    rest, seconds = signal_and_wait(p, [0.0, 0.2])
    assert p.returncode == 128 + signal.SIGTERM and seconds < 10, rest
    assert "exiting now" in rest
    assert files(d) == before
    ppo_expert.read_checkpoint(d / "checkpoint.msgpack", Args())
    # a fresh run, the second signal while it writes its first checkpoint: no temp file remains,
    # and what is there is complete
    fresh = tmp_path / "fresh"
    p, _ = start_until_ready(cache_env, "--allow-cpu", "--out-dir", str(fresh))
    rest, seconds = signal_and_wait(p, [0.0, run_lib.STOP_GRACE_S + 0.3])
    assert p.returncode in (0, 128 + signal.SIGTERM) and seconds < 10, rest
    names = sorted(p.name for p in fresh.iterdir()) if fresh.exists() else []
    assert not [n for n in names if n.endswith(".tmp")], names
    for name in names:
        read_blob(fresh / name)
