"""evaluate.py and dual_layer/routes.py: the distance measure, the shared routes, Figure 5's
route, the flags, a tiny end-to-end run in each engine, the expert report, scripts/ablation.py
and scripts/rule_commands.py; and that no script imports another."""

import ast
import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import evaluate
import go1_env
import terrain as T
from dual_layer import policy, routes
from dual_layer import run as run_lib
from dual_layer.policy import (MLP, load_experts, normalizer_init, save_policy, save_selector,
                               selector_description)
from dual_layer.run import CheckpointError
from terrain import TIERS

ROOT = Path(__file__).resolve().parents[1]


# -- the distance measure ---------------------------------------------------------------------

def test_distance_straight_walk():
    t = np.arange(1, 501)
    x = (4.0 + 0.02 * t)[:, None]  # 1 m/s along +x
    alive = np.ones((500, 1), bool)
    np.testing.assert_allclose(routes.route_distance(np.array([4.0]), x, alive), [10.0],
                               atol=1e-9)


def test_distance_is_along_the_initial_heading_when_turning():
    # a robot that turns 90 degrees left after 2 m and walks 3 m along +y has walked 2 m forward
    x = np.concatenate([4.0 + np.linspace(0.02, 2.0, 100), np.full(400, 6.0)])[:, None]
    alive = np.ones((500, 1), bool)
    np.testing.assert_allclose(routes.route_distance(np.array([4.0]), x, alive), [2.0], atol=1e-9)


def test_distance_stops_where_the_robot_fell():
    t = np.arange(1, 501)
    x = (4.0 + 0.05 * t)[:, None]  # 2.5 m/s, but it falls at step 200 and slides on
    alive = np.ones((500, 1), bool)
    alive[199:] = False  # alive[t] is False from the step of the fall on
    np.testing.assert_allclose(routes.route_distance(np.array([4.0]), x, alive), [0.05 * 200],
                               atol=1e-9)


def test_falls_are_placed_on_the_tile_they_happened_on():
    t = T.make_terrain(T.TerrainConfig(layout="eval", seed=1000))
    size = t.tile_size
    # three robots, three steps: one falls on tile (2, 4) at its second step and slides on to tile
    # (3, 4), one walks on without falling, one falls beyond the grid's last column (the border)
    xy = np.array([[[2.5 * size, 4.5 * size], [1.0, 1.0], [7.2 * size, 0.5 * size]],
                   [[2.6 * size, 4.5 * size], [1.5, 1.0], [7.4 * size, 0.5 * size]],
                   [[3.5 * size, 4.5 * size], [2.0, 1.0], [7.6 * size, 0.5 * size]]])[:, None]
    alive = np.array([[True, True, True], [False, True, False], [False, True, False]])[:, None]
    fell = np.array([[True, False, True]])
    falls = routes.fall_tiles([t], xy, alive, fell, dt=0.02)
    kind, row = falls["kind"], falls["row"]
    assert kind.tolist() == [[int(t.tile_types[2, 4]), -1, -1]]
    assert row.tolist() == [[int(t.tile_tiers[2, 4]), -1, -1]]
    assert falls["difficulty"][0, 0] == pytest.approx(t.tile_difficulty[2, 4])
    assert np.isnan(falls["difficulty"][0, 1:]).all()
    assert falls["x_in_tile"][0, 0] == pytest.approx(0.6 * size)
    assert np.isnan(falls["x_in_tile"][0, 1:]).all()
    assert falls["time_s"][0, 0] == pytest.approx(0.04) and np.isnan(falls["time_s"][0, 1])
    assert falls["time_s"][0, 2] == pytest.approx(0.04)  # a fall on the border has a time, no tile
    # the first robot stood on tile (2, 4) up to its fall (not on (3, 4), where it slid after), the
    # second on tile (0, 0), the third on no tile
    entered = routes.tiles_entered([t], xy, alive)
    assert entered.shape == (1, 3, len(T.TERRAIN_TYPES), len(TIERS)) and entered.sum() == 2
    assert entered[0, 0, t.tile_types[2, 4], t.tile_tiers[2, 4]] == 1
    assert entered[0, 1, t.tile_types[0, 0], t.tile_tiers[0, 0]] == 1 and entered[0, 2].sum() == 0
    name = lambda i, j: routes.tile_class(t.tile_types[i, j], t.tile_tiers[i, j])  # noqa: E731
    assert name(2, 4) == (f"{T.TERRAIN_TYPES[t.tile_types[2, 4]]}, "
                          f"{TIERS[t.tile_tiers[2, 4]]} m/s row")
    # the two tiles may be of one class: count into the expected dict
    expected = {name(0, 0): {"falls": 0, "entered": 0}, name(2, 4): {"falls": 0, "entered": 0}}
    expected[name(0, 0)]["entered"] += 1
    expected[name(2, 4)]["entered"] += 1
    expected[name(2, 4)]["falls"] += 1
    assert routes.falls_by_tile(kind, row, entered) == expected
    assert routes.fall_list(falls, seeds=(1000,), routes=np.array([4, 0, 0])) == [
        {"map_seed": 1000, "route": 4, "tile": name(2, 4),
         "difficulty": round(float(t.tile_difficulty[2, 4]), 3),
         "x_in_tile_m": round(0.6 * size, 2), "time_s": 0.04}]


def test_plan_gives_every_method_the_same_routes():
    plan = routes.make_plan((1, 4, 5, 6), 3)
    for m in (1, 4, 5, 6):
        assert plan.route[plan.method == m].tolist() == [0, 1, 2]
    assert plan.fixed[plan.method == 4].tolist() == [3, 3, 3]
    assert (plan.fixed[plan.method >= 5] == -1).all()
    assert (plan.expert[plan.method == 5] == TIERS.index(2.5)).all()
    assert (plan.expert[plan.method == 6] == -1).all()
    assert plan.selectors == ("single", "four")
    assert plan.selector[plan.method == 5].tolist() == [0, 0, 0]
    assert plan.selector[plan.method == 6].tolist() == [1, 1, 1]
    assert (plan.selector[plan.method <= 4] == -1).all()
    assert plan.tick == routes.DECISION_STEPS and (plan.every == 1).all()


def test_plan_ticks_at_the_fastest_selector():
    """A 5 Hz variant (10 steps) beside the 2.5 Hz selectors: ticks of 10 steps, the 20-step
    robots deciding at every second tick."""
    plan = routes.make_plan((4, 6, 7, 8), 2, variants=("fast", "look"),
                              decision_steps={"four": 20, "fast": 10, "look": 20})
    assert plan.selectors == ("four", "fast", "look")
    assert plan.tick == 10
    assert plan.every[plan.method == 7].tolist() == [1, 1]
    assert (plan.every[plan.method != 7] == 2).all()
    assert plan.selector[plan.method == 8].tolist() == [2, 2]
    assert (plan.expert[plan.method >= 6] == -1).all()


def test_command_use_counts_only_the_steps_walked():
    # two robots, four steps: the first walks all four, the second falls on its second step
    command = np.array([[0.5, 3.5], [0.5, 2.5], [3.5, 0.5], [3.5, 0.5]])
    alive = np.array([[True, True], [True, False], [True, False], [True, False]])
    mean, share = routes.command_use(command, alive)
    np.testing.assert_allclose(mean, [2.0, 3.0])  # (0.5+0.5+3.5+3.5)/4; (3.5+2.5)/2
    np.testing.assert_allclose(share, [[0.5, 0.0, 0.0, 0.5], [0.0, 0.0, 0.5, 0.5]])


def test_every_method_meets_the_same_observation_noise():
    """Robot (map, route) draws the same noise under every method; maps and routes their own."""
    plan = routes.make_plan((1, 6), 2)
    first_obs = {}
    for level in (1.0, 0.0):
        env, one_map = go1_env.make_env(routes.eval_env_config(level), seed=1000)
        start, _ = routes.make_rollout(env, plan, 1)
        params = routes.stack_params([one_map, one_map])
        first_obs[level] = np.asarray(start(params, 3).state.obs)  # [2, R, 235]
        if level == 1.0:  # the noise seed is an argument of the compiled start, not a constant
            np.testing.assert_array_equal(np.asarray(start(params, 3).state.obs),
                                          first_obs[level])
            assert not np.allclose(np.asarray(start(params, 4).state.obs), first_obs[level])
    noisy, exact = first_obs[1.0], first_obs[0.0]
    np.testing.assert_array_equal(noisy[:, plan.method == 1], noisy[:, plan.method == 6])
    assert not np.allclose(noisy[0], noisy[1])  # the same terrain twice, two noise draws
    assert not np.allclose(noisy[0, 0], noisy[0, 1])  # two routes of one map
    np.testing.assert_array_equal(exact[0], exact[1])
    assert 0.0 < np.abs(noisy - exact).max() < 1.0


def test_decisions_come_from_the_selector_period():
    cfg = routes.eval_env_config()
    assert routes.decisions_per_episode(cfg) * routes.DECISION_STEPS == cfg.max_steps == 500


# -- Figure 5's route and Figure 4's curves -----------------------------------------------------

def route_traces(paths: dict, commands: dict, falls: dict, steps: int = 100):
    """x, command, alive [T, maps=1, R] and fell [1, R] of make_plan((4, 6), 3), robot by robot:
    paths[(m, r)] the final distance, commands[(m, r)] (from step, speed), falls[(m, r)] the
    step of a fall."""
    plan = routes.make_plan((4, 6), 3)
    x = np.zeros((steps, 1, plan.route.size))
    command = np.full((steps, 1, plan.route.size), 3.5)
    alive = np.ones((steps, 1, plan.route.size), bool)
    for n, (m, r) in enumerate(zip(plan.method, plan.route)):
        end = falls.get((m, r), steps - 1)
        x[:, 0, n] = np.minimum(np.linspace(0, paths[(m, r)], steps), paths[(m, r)])
        if (m, r) in falls:
            x[end:, 0, n] = x[end, 0, n]
            alive[end:, 0, n] = False
        for start, speed in commands.get((m, r), ()):
            command[start:, 0, n] = speed
    return plan, x, command, alive, ~alive[-1]


def test_figure5_route_is_where_the_selector_slowed_before_the_fall():
    paths = {(4, 0): 30.0, (6, 0): 30.0, (4, 1): 10.0, (6, 1): 25.0, (4, 2): 5.0, (6, 2): 33.0}
    # route 1: method 4 falls at step 95 (9.6 m); method 6 walks on
    # route 2: method 4 falls at step 40 (2.0 m); method 6 walks further than on route 1
    falls = {(4, 1): 95, (4, 2): 40}
    x_of = lambda step: 25.0 * step / 99  # method 6's distance on route 1  # noqa: E731
    # the selector slows down at step 34 (8.6 m), just before route 1's fall: that route
    plan, x, command, alive, fell = route_traces(paths, {(6, 1): [(34, 1.5)]}, falls)
    assert 6.6 < x_of(34) < 9.6
    assert evaluate.contrast_route(plan, x, command, alive, fell) == (0, 1)
    # no slowing down, or too early (step 20, 5.1 m) or after the fall: the largest gain of the
    # routes where only method 4 fell
    for commands in ({}, {(6, 1): [(20, 1.5)]}, {(6, 1): [(40, 1.5)]}):
        plan, x, command, alive, fell = route_traces(paths, commands, falls)
        assert evaluate.contrast_route(plan, x, command, alive, fell) == (0, 2), commands
    # with no route where only method 4 fell, the largest difference
    plan, x, command, alive, fell = route_traces(paths, {}, {})
    assert evaluate.contrast_route(plan, x, command, alive, fell) == (0, 2)
    assert evaluate.contrast_route(routes.make_plan((4, 5), 3), x, command, alive, fell) is None


def test_running_mean_of_a_curve(tmp_path):
    log = tmp_path / "log.csv"
    with open(log, "w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", "charts/episodic_return"])
        w.writeheader()
        for i, v in enumerate(["1", "", "3", "5", "nan", "7"]):
            w.writerow({"iteration": i, "charts/episodic_return": v})
    x, y = run_lib.read_column(log)  # Figure 4's curves
    assert x.tolist() == [0, 2, 3, 5] and y.tolist() == [1, 3, 5, 7]
    mx, my = run_lib.running_mean(x, y, 2)
    assert mx.tolist() == [2, 3, 5] and my.tolist() == [2, 4, 6]
    assert run_lib.running_mean(x, y, 1)[1].tolist() == y.tolist()


# -- flags -----------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,names", [
    (["--methods", "7"], "--methods"),
    (["--seeds", "3", "1000"], "--seeds"),
    (["--noise-level", "-0.5"], "--noise-level"),
    (["--difficulty", "1", "0.5"], "--difficulty"),
    (["--chunks", "4"], "--chunks 4 must divide the 25 decisions"),
    (["--episodes", "8"], "--episodes"),
    (["--noise-seeds", "-1"], "--noise-seeds"),
    (["--noise-seeds", "2", "2"], "--noise-seeds 2 2: a seed repeats"),
    (["--ablation"], "ablation"),  # scripts/ablation.py's now
])
def test_bad_flags_are_refused_in_one_line(argv, names, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and names in err[0]


def test_installed_variants_are_the_variant_folders_with_a_selector(tmp_path):
    for name in ("all", "look", "mine"):  # "mine" is not a SELECTOR_VARIANTS name
        (tmp_path / name).mkdir()
        (tmp_path / name / "selector.msgpack").write_bytes(b"x")
    (tmp_path / "fall").mkdir()  # a folder without its selector
    assert routes.installed_variants(tmp_path) == ("look", "all")  # SELECTOR_VARIANTS order
    assert routes.installed_variants(tmp_path / "none") == ()


def test_good_flags_parse():
    args = evaluate.parse_args(["--methods", "4", "6", "--chunks", "25", "--difficulty", "1", "1"])
    assert args.methods == (4, 6) and args.chunks == 25 and args.difficulty == (1.0, 1.0)


# -- a tiny end-to-end run on random checkpoints ----------------------------------------------

def write_selector(root, name, speeds, q_hidden, seed, command, look_ahead=np.zeros((0, 2)),
                   decision_steps=20):
    """An untrained selector over the experts of root/experts, as ddqn_speed.py writes one."""
    _, files = load_experts(root / "experts", speeds)
    obs_size = go1_env.OBS_SIZE + len(look_ahead)
    q = MLP(q_hidden, len(TIERS)).init(jax.random.PRNGKey(seed), jnp.zeros(obs_size))["params"]
    env = dataclasses.asdict(go1_env.EnvConfig(tier=3.5, terrain=T.TerrainConfig(layout="eval")))
    save_selector(root / "selectors" / name / "selector.msgpack",
                  selector_description(obs_size, look_ahead, decision_steps, q_hidden), speeds, q,
                  normalizer_init(obs_size), files, json.dumps({"env": env}),
                  {"runs": [{"command": command}]})


@pytest.fixture(scope="module")
def random_checkpoints(tmp_path_factory):
    """Untrained experts (small networks, all with the same parameters) and untrained selectors
    over them, in the files the trainers write (dual_layer.policy's save_policy and
    save_selector)."""
    root = tmp_path_factory.mktemp("ckpt")
    hidden = (16, 16)
    params = MLP(hidden, go1_env.NUM_ACTIONS, out_scale=0.01).init(
        jax.random.PRNGKey(0), jnp.zeros(go1_env.OBS_SIZE))["params"]
    for s in TIERS:
        env = dataclasses.asdict(go1_env.EnvConfig(tier=s))  # the expert's training env
        save_policy(root / "experts" / f"{s}" / "policy.msgpack", s, hidden, params,
                    normalizer_init(), json.dumps({"speed": s, "env": env}),
                    {"runs": [{"command": f"python ppo_expert.py --speed {s}"}]})
    write_selector(root, "four", TIERS, (16,), 1, "python ddqn_speed.py")
    write_selector(root, "single", (2.5,), (16,), 1, "python ddqn_speed.py --experts single")
    # a variant over the four experts: its own 0.3 m look-ahead scan (9 points), 5 Hz
    write_selector(root, "fastlook", TIERS, (16,), 2,
                   "python ddqn_speed.py --look-ahead-m 0.3 --decision-steps 10",
                   policy.look_ahead_points(0.3, 0.1, (-0.15, 0.0, 0.15)), 10)
    return root


def rollout_pieces(root, methods, variants=()):
    """The env of map 1000, its params on a map axis, a Plan of three routes per method, and the
    loaded policies of random_checkpoints."""
    pol = routes.load_policies(methods, str(root / "experts"),
                               str(root / "selectors/four/selector.msgpack"),
                               str(root / "selectors/single/selector.msgpack"),
                               str(root / "selectors"), variants)
    env, one_map = go1_env.make_env(routes.eval_env_config(), seed=1000)
    plan = routes.make_plan(methods, 3, variants,
                            {n: s.decision_steps for n, s in pol.sels.items()})
    return env, routes.stack_params([one_map]), plan, pol


def test_each_selector_decides_on_its_own_observation_and_period(random_checkpoints):
    """At the first tick every selector decides on its own observation (policy.selector_obs:
    method 7's with its 9 look-ahead points); then a rule that names a new tier every 10 steps is
    followed by the 5 Hz variant's robots at every tick and by method 6's at every second one."""
    env, params, plan, pol = rollout_pieces(random_checkpoints, (6, 7), ("fastlook",))
    assert plan.tick == 10 and pol.sels["fastlook"].points.shape == (9, 2)

    def rule(params, state):  # [maps, R]: none at first, then tier (steps // 10) mod 4
        return jnp.where(state.step_count < 10, -1, (state.step_count // 10) % len(TIERS))

    start, chunk = routes.make_rollout(env, plan, 6, command_rule=rule)
    walk = start(params, 0)
    after, trace = chunk(params, pol.experts, pol.sels, walk)
    chunk(params, pol.experts, pol.sels, after)
    assert chunk._cache_size() == 1  # start's Walk and chunk's own: one compiled chunk
    command = np.asarray(trace["command"])[:, 0]  # [60 steps, R]
    one_map = jax.tree.map(lambda x: x[0], params)
    for m, name in ((6, "four"), (7, "fastlook")):
        sel = pol.sels[name]
        obs = jax.vmap(lambda o, q: policy.selector_obs(env, sel.points, one_map, o, q))(
            walk.state.obs[0], walk.state.data.qpos[0])
        assert obs.shape == (6, go1_env.OBS_SIZE + len(sel.points))
        want = np.asarray(TIERS)[np.argmax(np.asarray(policy.q_values(
            sel.q_hidden, sel.params, sel.normalizer, obs)), axis=-1)][plan.method == m]
        np.testing.assert_array_equal(command[:10, plan.method == m], want[None].repeat(10, 0))
    t = np.arange(10, 60)
    np.testing.assert_array_equal(command[10:, plan.method == 7],
                                  np.asarray(TIERS)[(t // 10) % 4][:, None].repeat(3, 1))
    first = command[:10, plan.method == 6][:1]  # method 6 keeps its first choice until step 20
    np.testing.assert_array_equal(command[10:20, plan.method == 6], first.repeat(10, 0))
    np.testing.assert_array_equal(command[20:, plan.method == 6],
                                  np.asarray(TIERS)[(t[10:] // 20 * 2) % 4][:, None].repeat(3, 1))


def test_end_to_end_writes_table_and_figures(random_checkpoints, tmp_path):
    root = random_checkpoints
    out = tmp_path / "results"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--seeds", "1000", "1001",
           "--methods", "1", "4", "5", "6", "--episodes", "1", "--out", str(out),
           "--expert-dir", str(root / "experts"),
           "--selector-four", str(root / "selectors/four/selector.msgpack"),
           "--selector-single", str(root / "selectors/single/selector.msgpack"),
           "--selector-dir", str(root / "selectors"), "--variants", "fastlook",
           "--noise-seeds", "0", "1"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "simulated 10.0 s of 10 s" in run.stdout
    assert "figure 5: Map 100" in run.stdout, run.stdout[-2000:]
    table = (out / "table4.md").read_text()
    for m, paper in ((1, "4.8"), (4, "20.5"), (5, "24.2"), (6, "25.5")):
        assert any(line.startswith(f"| {m} |") and f"| {paper} |" in line
                   for line in table.splitlines())
    # the variant: its own row, no paper value, and the command that trained it
    assert any(line.startswith("| 7 | dual layer, selector 'fastlook' | - |")
               for line in table.splitlines())
    assert "7 'fastlook': `python ddqn_speed.py --look-ahead-m 0.3 --decision-steps 10`" in table
    data = json.loads((out / "table4.json").read_text())
    # the selectors' leads: over the furthest fixed command (1 or 4), 6 over 5, the variant over
    # 5 and 6, over the 2 maps x 2 noise seeds; each the paired mean of the two methods' distances
    furthest = max(("1", "4"), key=lambda m: data["methods"][m]["mean_m"])
    for m in ("5", "6", "7"):
        leads = data["methods"][m]["lead"]
        assert [d["over"] for d in leads] == [int(furthest)] + {"5": [], "6": [5], "7": [5, 6]}[m]
        for d in leads:
            assert d["pairs"] == 4 and d["verdict"] in ("ahead", "behind", "no order")
            assert d["mean_m"] == pytest.approx(
                data["methods"][m]["mean_m"] - data["methods"][str(d["over"])]["mean_m"],
                abs=1e-4)
            assert f"method {m} - method {d['over']}" in table
    assert "Paired over the 4 (map, noise seed) pairs" in table
    breakdown = (out / "breakdown.md").read_text()
    for name, text in (("table4.md", table), ("breakdown.md", breakdown)):
        tables = [block.splitlines() for block in text.split("\n\n") if block.startswith("|")]
        assert len(tables) == (1 if name == "table4.md" or "No method fell." in text else 2), name
        for rows in tables:  # each row has its table's header's cells
            assert len(rows) == 7, name
            assert {line.count("|") for line in rows} == {rows[0].count("|")}, name
    if "No method fell." not in breakdown:  # the falls-by-tile table's totals: the methods' falls
        totals = {line.split("|")[1].strip(): line.split("|")[-2].strip()
                  for line in breakdown.split("\n\n")[-1].splitlines()[2:]}
        assert totals == {m: str(data["methods"][m]["falls"]) for m in ("1", "4", "5", "6", "7")}
        for m in ("1", "4", "5", "6", "7"):
            by_tile = data["methods"][m]["falls_by_tile"].values()
            assert len(data["methods"][m]["fall_list"]) == sum(c["falls"] for c in by_tile)
            assert sum(c["falls"] for c in by_tile) <= data["methods"][m]["falls"]
            assert all(0 <= c["falls"] <= c["entered"] for c in by_tile)
    meta = data["meta"]
    assert meta["seeds"] == [1000, 1001] and meta["noise_seeds"] == [0, 1]
    assert meta["engine"]["engine"] == "mjx"
    assert (meta["engine"]["solver_iterations"], meta["engine"]["ls_iterations"]) == (1, 5)
    assert "Physics: MuJoCo MJX" in table.splitlines()[0] and "1 solver iteration," in table
    assert "Physics: MuJoCo MJX" in breakdown.splitlines()[0]
    assert meta["selector_trained_over_these_experts"] == {"single": True, "four": True,
                                                           "fastlook": True}
    assert meta["variants"] == ["fastlook"] and meta["methods"] == [1, 4, 5, 6, 7]
    assert meta["command"].startswith("python evaluate.py --seeds 1000 1001")
    assert meta["checkpoints"]["expert 0.5"] == run_lib.file_sha256(
        root / "experts" / "0.5" / "policy.msgpack")
    assert "trained over other expert files" not in run.stdout + table
    for m in ("1", "4", "5", "6", "7"):
        r = data["methods"][m]  # 2 maps x 1 route x 2 noise seeds
        assert r["routes"] == 4 and len(r["per_map_m"]) == 2 and len(r["per_seed_m"]) == 2
        assert r["mean_m"] == pytest.approx(np.mean(r["per_seed_m"]), abs=1e-5)
        assert np.isfinite(r["mean_m"]) and 0 <= r["falls"] <= 4
        # an untrained expert cannot walk 10 s at more than the fastest tier's speed
        assert -5.0 < r["mean_m"] < 35.0
        shares = r["command_share"]
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        assert 0.5 - 1e-6 <= r["mean_command_mps"] <= 3.5 + 1e-6
    assert data["methods"]["1"]["mean_command_mps"] == pytest.approx(0.5, abs=1e-6)
    assert data["methods"]["4"]["command_share"]["3.5"] == pytest.approx(1.0)
    assert "| Method |" in (out / "breakdown.md").read_text()
    assert sorted(p.name for p in out.glob("*.png")) == ["figure4.png", "figure5.png",
                                                         "table4.png"]
    for png in out.glob("*.png"):
        assert png.stat().st_size > 5000, png


def test_paired_lead_is_over_map_seed_pairs():
    base = np.zeros((2, 3, 4))  # [seeds, maps, routes]
    dist = base + np.arange(6, dtype=float).reshape(2, 3, 1)  # pair means 0..5
    dist[0, 0] = [4.0, -4.0, 0.0, 0.0]  # routes of a pair average out first
    mean, se, pairs = routes.paired_lead(dist, base)
    assert pairs == 6 and mean == pytest.approx(2.5)
    assert se == pytest.approx(np.std(np.arange(6), ddof=1) / np.sqrt(6))


def test_merge_seeds_averages_distances_and_counts_every_episode():
    def one(per_map, falls, tile, fall_list, share):
        return {6: {"method": 6, "mean_m": float(np.mean(per_map)), "per_map_m": per_map,
                    "std_over_maps_m": float(np.std(per_map)), "std_over_routes_m": 1.0,
                    "routes": 4, "falls": falls, "description": "d", "paper_m": 25.5,
                    "per_type": {"flat": {"distance_per_route": 2.0 * falls, "falls": falls}},
                    "falls_by_tile": tile, "fall_list": fall_list, "mean_command_mps": share,
                    "command_share": {"3.5": share / 3.5}}}
    a = one([10.0, 20.0], 1, {"x": {"falls": 1, "entered": 2}}, [{"route": 0}], 3.5)
    b = one([12.0, 24.0], 2, {"y": {"falls": 2, "entered": 3}}, [{"route": 1}] * 2, 1.75)
    r = routes.merge_seeds([a, b], noise_seeds=(3, 7))[6]
    assert r["per_map_m"] == [11.0, 22.0] and r["mean_m"] == 16.5 and r["std_over_maps_m"] == 5.5
    assert r["per_seed_m"] == [15.0, 18.0] and r["routes"] == 8 and r["falls"] == 3
    # two groups of equal size, spread 1 around their means 15 and 18: sqrt(1 + 1.5 ** 2)
    assert r["std_over_routes_m"] == pytest.approx(np.sqrt(1 + 2.25))
    assert r["falls_by_tile"] == {"x": {"falls": 1, "entered": 2}, "y": {"falls": 2, "entered": 3}}
    assert [f["noise_seed"] for f in r["fall_list"]] == [3, 7, 7]
    assert r["per_type"] == {"flat": {"distance_per_route": 3.0, "falls": 3}}
    assert r["mean_command_mps"] == 2.625 and r["command_share"] == {"3.5": 0.75}


def test_paired_verdict_needs_two_standard_errors():
    assert routes.paired_verdict(1.0, 0.4) == "ahead"
    assert routes.paired_verdict(-1.0, 0.4) == "behind"
    assert routes.paired_verdict(1.0, 0.6) == "no order"
    assert routes.paired_verdict(5.0, float("nan")) == "no order"


def test_command_by_type_counts_the_walking_steps_on_each_tile_type():
    t = T.make_terrain(routes.eval_env_config().terrain)
    size = t.tile_size
    centre = lambda i, j: [(i + 0.5) * size, (j + 0.5) * size]  # noqa: E731
    # one map, methods 6 (robot 0) and 7 (robot 1), three steps: robot 1 falls after its first
    xy = np.array([[centre(0, 0), centre(1, 0)], [centre(0, 1), centre(1, 0)],
                   [[-5.0, -5.0], centre(1, 0)]])[:, None]  # [T, 1, R, 2]
    command = np.array([[3.5, 0.5], [1.5, 2.5], [1.5, 2.5]])[:, None]
    alive = np.array([[True, False], [True, False], [True, False]])[:, None]
    plan = routes.make_plan((6, 7), 1, ("v",))
    counts = routes.command_by_type(plan, (6, 7), [t], xy, command, alive)
    want6 = np.zeros((len(T.TERRAIN_TYPES), len(TIERS)), int)
    want6[t.tile_types[0, 0], 3] += 1
    want6[t.tile_types[0, 1], 1] += 1
    want6[T.FLAT, 1] += 1  # off the grid
    want7 = np.zeros_like(want6)
    want7[t.tile_types[1, 0], 0] += 1  # only the step it walked
    np.testing.assert_array_equal(counts[6], want6)
    np.testing.assert_array_equal(counts[7], want7)


def test_ablation_writes_its_tables_and_plot(random_checkpoints, tmp_path, cache_env):
    root = random_checkpoints
    out = tmp_path / "results"
    cmd = [sys.executable, str(ROOT / "scripts" / "ablation.py"), "--seeds", "1000",
           "--episodes", "1", "--noise-seeds", "0", "1", "--chunks", "1", "--out", str(out),
           "--expert-dir", str(root / "experts"),
           "--selector-four", str(root / "selectors/four/selector.msgpack"),
           "--selector-dir", str(root / "selectors"), "--variants", "fastlook"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900,
                         env=cache_env())
    assert run.returncode == 0, run.stderr[-3000:]
    data = json.loads((out / "ablation.json").read_text())
    assert data["meta"]["noise_seeds"] == [0, 1] and data["meta"]["variants"] == ["fastlook"]
    assert set(data["settings"]) == {"default", "full"}
    assert data["settings"]["full"]["difficulty"] == [1.0, 1.0]
    for setting in data["settings"].values():
        rows = setting["methods"]
        assert list(rows) == ["2", "3", "4", "6", "7"]
        for m in ("6", "7"):
            r = rows[m]
            # one map, one route: the lead is the mean difference of the two seeds' distances
            assert r["pairs"] == 2
            assert r["lead_m"] == pytest.approx(r["mean_m"] - rows["4"]["mean_m"], abs=1e-4)
            assert isinstance(r["target_met"], bool)
            assert sum(map(sum, r["command_by_type"].values())) > 0
        for r in rows.values():
            assert len(r["falls"]) == 2 and all(0 <= f <= 1 for f in r["falls"])
    text = (out / "ablation.md").read_text()
    assert "**Default difficulty**" in text and "**Full difficulty**" in text
    assert "| 7 | 'fastlook' selector |" in text and "| 4 | fixed 3.5 m/s |" in text
    assert "'fastlook' selector:" in text  # its command-per-terrain table
    assert (out / "commands.png").stat().st_size > 5000
    assert data["meta"]["command"].startswith("python scripts/ablation.py --noise-seeds 0 1 ")
    assert sorted(p.name for p in out.iterdir()) == ["ablation.json", "ablation.md",
                                                     "commands.png"]


@pytest.mark.parametrize("argv,names", [
    (["--noise-seeds"], "--noise-seeds"),
    (["--chunks", "4"], "--chunks 4 must divide the 25 decisions"),
    (["--variants", "four"], "--variants 'four'"),
    (["--variants", "look", "look"], "each name once"),
    (["--ablation"], "ablation"),
])
def test_ablation_refuses_bad_flags_in_one_line(argv, names, capsys):
    sys.path.insert(0, str(ROOT / "scripts"))
    import ablation
    with pytest.raises(SystemExit) as e:
        ablation.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and names in err[0]


def test_end_to_end_in_plain_mujoco(random_checkpoints, tmp_path):
    """--engine mujoco: the same tables, in their own folder's place, naming the engine."""
    root = random_checkpoints
    out = tmp_path / "mujoco"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--engine", "mujoco", "--workers", "2",
           "--seeds", "1000", "--methods", "4", "6", "--episodes", "2", "--no-figures",
           "--noise-seeds", "0", "--out", str(out), "--expert-dir", str(root / "experts"),
           "--selector-four", str(root / "selectors/four/selector.msgpack")]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "simulated 10.0 s of 10 s" in run.stdout and "2 threads" in run.stdout
    table = (out / "table4.md").read_text()
    head = "Physics: plain MuJoCo %s (mj_step), 100 solver iterations, 50 line-search iterations."
    assert table.splitlines()[0].endswith(head % mujoco.__version__)
    assert (out / "breakdown.md").read_text().splitlines()[0].endswith(head % mujoco.__version__)
    data = json.loads((out / "table4.json").read_text())
    assert data["meta"]["engine"] == {"engine": "mujoco",
                                      "physics": f"plain MuJoCo {mujoco.__version__} (mj_step)",
                                      "solver_iterations": 100, "ls_iterations": 50}
    assert data["meta"]["command"].startswith("python evaluate.py --seeds 1000 --methods 4 6 ")
    assert data["meta"]["threads"] == 2
    assert "--engine mujoco --workers 2" in data["meta"]["command"]
    for m in ("4", "6"):
        r = data["methods"][m]
        assert r["routes"] == 2 and np.isfinite(r["mean_m"]) and -5.0 < r["mean_m"] < 35.0
    assert data["methods"]["4"]["command_share"]["3.5"] == pytest.approx(1.0)
    assert not list(out.glob("*.png"))


def test_missing_checkpoint_names_the_file_and_command(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--expert-dir", str(tmp_path / "nothing"),
           "--out", str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 1
    msg = run.stderr.strip().splitlines()
    assert len(msg) == 1 and "Traceback" not in run.stderr, run.stderr
    assert str(tmp_path / "nothing" / "0.5" / "policy.msgpack") in msg[0]
    assert "python ppo_expert.py --speed 0.5" in msg[0]
    assert not out.exists()  # a failed evaluation leaves no folder behind


def test_a_selector_over_other_experts_is_refused_or_noticed(random_checkpoints):
    four = random_checkpoints / "selectors" / "four" / "selector.msgpack"
    sel = policy.checked_selector(four, TIERS, "unused")
    assert sel.q_hidden == (16,)
    with pytest.raises(CheckpointError,
                       match=r"over the experts \[0.5, 1.5, 2.5, 3.5\], expected \[2.5\]"):
        policy.checked_selector(four, (2.5,), "unused")
    with pytest.raises(CheckpointError, match="missing selector .*: make it with `cmd`"):
        policy.checked_selector(four.with_name("other.msgpack"), TIERS, "cmd")
    _, files = load_experts(random_checkpoints / "experts", TIERS)
    assert policy.same_experts(sel.trained_over, files)
    retrained = [dict(f, sha256="0" * 64) if f["speed"] == 0.5 else f for f in files]
    assert not policy.same_experts(sel.trained_over, retrained)
    single = policy.checked_selector(four.parents[1] / "single" / "selector.msgpack", (2.5,), "")
    assert policy.same_experts(single.trained_over, retrained)  # it uses the 2.5 m/s expert only


def write_bent_expert(src, dst):
    """Copy an untrained expert, its last layer changed to bend every joint far from its default
    angle, so that a robot it drives falls."""
    payload = run_lib.read_blob(src)
    last = sorted(payload["params"])[-1]
    payload["params"][last]["bias"] = np.full(12, 8.0, np.float32)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    run_lib.write_blob(dst, payload)


# -- the crossing report ---------------------------------------------------------------------

def test_crossing_counts_falls_and_time_per_tile():
    """Robots 0-3 on an 8 m tile spanning x in [8, 16): 0 crosses from x = 4 at 2 m/s (near edge
    after step 2, far edge after step 6: 4 steps of 1 s), 1 falls on the tile, 2 falls before it,
    3 stands still before it to the end."""
    steps = np.arange(10, dtype=float)[:, None, None]
    x = np.concatenate([4 + 2 * (steps + 1), np.minimum(4 + 2 * (steps + 1), 10.0),
                        np.minimum(4 + (steps + 1), 6.0), np.full_like(steps, 5.0)], axis=-1)
    alive = np.ones((10, 1, 4), bool)
    alive[3:, 0, 1] = False  # the fall of robot 1 in step 3, at x = 10
    alive[1:, 0, 2] = False  # robot 2 falls in step 1, at x = 6
    fell = np.array([[False, True, True, False]])
    trace = {"qpos": np.stack([x, np.zeros_like(x)], axis=-1), "alive": alive}
    c = evaluate.crossing_counts(trace, fell, size=8.0, dt=1.0)
    # [fell before the far edge, crossed, seconds from edge to edge, fell before the near edge]
    assert c[0].tolist() == [[0, 1, 4.0, 0], [1, 0, 0.0, 0], [1, 0, 0.0, 1], [0, 0, 0.0, 0]]


def test_crossing_report_writes_its_tables(random_checkpoints, tmp_path, monkeypatch):
    # 4 s episodes: time for a robot at 3.5 m/s from the first tile's centre to cross the second
    monkeypatch.setattr(evaluate, "CROSSING_EPISODE_S", 4.0)
    experts = tmp_path / "experts"
    shutil.copytree(random_checkpoints / "experts", experts)
    # one map and two noise seeds, as test_rule_commands_end_to_end: the rule bound's rollout is
    # that test's program (one compile in the run's cache)
    args = evaluate.parse_args(["--crossing", "--seeds", "1000", "--noise-seeds", "0", "1",
                                "--episodes", "1", "--expert-dir", str(experts)])
    found = evaluate.crossing_report(args, tmp_path / "out")
    data = json.loads((tmp_path / "out" / "crossing.json").read_text())
    assert data["experts"] == found["experts"] and list(found["experts"]) == [f"{s}" for s in TIERS]
    for cells in found["experts"].values():
        assert list(cells) == [routes.tile_class(*T.crossing_class(j)) for j in range(16)]
        for c in cells.values():  # one map, two noise seeds: two tiles each
            assert c["tiles"] == 2 and c["falls"] + c["crossed"] <= 2
            assert c["falls_before_the_tile"] <= c["falls"]
            assert (c["mean_cross_s"] is None) == (c["crossed"] == 0)
    h = found["hazards"]
    assert 0 <= h["own_falls"] <= 1 and 0 <= h["fast_falls"] <= 1
    assert h["met"] == (h["own_falls"] <= 0.15 and h["fast_falls"] >= 3 * h["own_falls"])
    bound = found["rule_bound"]
    assert routes.uniform_rule(bound["best_fixed"]) and not routes.uniform_rule(bound["best"])
    assert bound["pairs"] == 2 and bound["verdict"] in ("ahead", "behind", "no order")
    assert bound["lead_m"] == pytest.approx(bound["rules"][bound["best"]]["mean_m"]
                                            - bound["rules"][bound["best_fixed"]]["mean_m"])
    assert data["meta"]["command"].startswith("python evaluate.py --seeds 1000 --episodes 1")
    assert data["meta"]["handover_speed"] == 3.5 and data["meta"]["engine"]["engine"] == "mjx"
    assert data["meta"]["episode_s"] == 4.0
    assert data["meta"]["handover_reach_m"] == pytest.approx(1.4)
    table = (tmp_path / "out" / "crossing.md").read_text()
    assert len([line for line in table.splitlines() if line.startswith("| ")]) == 17
    assert "Rule bound" in table and ("met." if h["met"] else "not met.") in table


# -- the report of one expert ---------------------------------------------------------------

def test_expert_report_counts_falls_per_terrain_level(random_checkpoints, tmp_path):
    """The own-terrain part of an expert's report (`--expert`, `--track-speed`)."""
    path = tmp_path / "3.5" / "policy.msgpack"
    write_bent_expert(random_checkpoints / "experts" / "3.5" / "policy.msgpack", path)
    r = evaluate.evaluate_expert(path, episodes=12, layout="train")
    assert r["tier"] == 3.5 and r["layout"] == "train" and r["episodes"] == 12
    assert len(r["episodes_by_level"]) == len(r["falls_by_level"]) == 5
    assert sum(r["episodes_by_level"]) == 12
    assert sum(n > 0 for n in r["episodes_by_level"]) >= 2  # levels drawn over all five, not one
    assert all(0 <= f <= n for f, n in zip(r["falls_by_level"], r["episodes_by_level"]))
    assert sum(r["falls_by_level"]) == round(r["fall_rate"] * 12)
    assert r["fall_rate"] > 0  # this expert falls: the counts are not trivially zero
    assert r["terrain_row"] == 3.5  # its own row, as in the paper
    # its targets bend the knees 0.5 rad past the top of their range: they leave it on most steps
    assert r["knee_in_range"] < 0.5 and 0.0 <= r["joint_speed_ok"] <= 1.0
    assert r["physics"]["engine"] == "mjx" and r["randomize"] == "off"


def test_expert_report_in_plain_mujoco(random_checkpoints):
    """The flat-ground part in the plain-MuJoCo engine: the untrained expert stands, its knees in
    range and its joints slow; the engine refuses the randomised 'edges' robot."""
    path = random_checkpoints / "experts" / "3.5" / "policy.msgpack"
    r = evaluate.evaluate_expert(path, episodes=4, layout="flat", engine="mujoco", workers=2)
    assert r["physics"]["engine"] == "mujoco" and r["physics"]["solver_iterations"] == 100
    assert r["fall_rate"] == 0.0 and abs(r["mean_speed"]) < 0.2
    assert r["knee_in_range"] == 1.0 and r["joint_speed_ok"] == 1.0
    with pytest.raises(go1_env.EnvError, match="randomize 'off'"):
        evaluate.evaluate_expert(path, episodes=4, randomize="edges", engine="mujoco")


def test_expert_report_uses_the_ground_the_expert_trained_on(random_checkpoints):
    """An expert trained with --env.terrain-tier is reported on that row's ground, with its own
    commands (2.5 for 3.5 m/s: the hard-ground recipe); one without, on its own row."""
    own = policy.load_policy(random_checkpoints / "experts" / "3.5" / "policy.msgpack")
    moved_env = dict(own.env_config, terrain_tier=2.5)
    moved = routes.report_env_config(moved_env, 3.5, "train", 0)
    mine = routes.report_env_config(own.env_config, 3.5, "train", 0)
    assert moved.terrain.tier == 2.5 and mine.terrain.tier == 3.5
    assert moved.commands == mine.commands == T.TABLE2[3.5].command_range
    assert moved.noise_level == 0.0 and not moved.auto_reset and not moved.curriculum
    assert mine.randomize == "off"  # the nominal robot, whatever the expert trained with
    assert routes.report_env_config(dict(own.env_config, randomize="uniform"), 3.5, "flat", 0,
                                      "edges").randomize == "edges"
    assert routes.eval_env_config().randomize == "off"
    assert routes.report_env_config(own.env_config, 3.5, "flat", 0).terrain.layout == "flat"
    with pytest.raises(CheckpointError, match="does not know: warp_factor"):
        routes.env_config_from_dict(dict(own.env_config, warp_factor=9))


def test_own_terrain_starts_leave_10_s_of_walking_on_the_map():
    """The own-terrain report's starts: each robot walks along its level towards the far end, so
    that 10 s at its command (at most 3.5 m/s) stay on the map, whatever the tile and the sign."""
    cfg = go1_env.EnvConfig(tier=3.5, terrain=go1_env.TerrainConfig(layout="train", tier=3.5),
                            max_init_level=4, command_range=(-1.0, 3.5), command_curriculum=False)
    env, params = go1_env.make_env(cfg)
    tile, yaw, vx = jax.vmap(routes.own_terrain_start, (None, None, 0))(
        env, params, jax.random.split(jax.random.PRNGKey(0), 512))
    tile, yaw, vx = np.asarray(tile), np.asarray(yaw), np.asarray(vx)
    assert len(np.unique(tile[:, 0])) == 5 and len(np.unique(tile[:, 1])) == env.tiles_shape[1]
    assert (vx < -0.3).any() and (vx > 3.0).any()  # both directions of walking are tried
    start = np.asarray(params.tile_centers)[tile[:, 0], tile[:, 1]]
    end = start + 10.0 * vx[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xmin, xmax, ymin, ymax = np.asarray(params.bounds)
    assert ((end[:, 0] > xmin + 2) & (end[:, 0] < xmax - 2)
            & (end[:, 1] > ymin + 2) & (end[:, 1] < ymax - 2)).all()
    # along the level's row: the robot stays on its level (its coordinate across the row is kept)
    row_axis = np.asarray(params.tile_centers)[0, -1] - np.asarray(params.tile_centers)[0, 0]
    across = np.array([-row_axis[1], row_axis[0]]) / np.linalg.norm(row_axis)
    np.testing.assert_allclose((end - start) @ across, 0.0, atol=1e-3)


def test_flat_starts_leave_10_s_at_3_5_m_s_on_the_map():
    cfg = go1_env.EnvConfig(tier=3.5, terrain=go1_env.TerrainConfig(layout="flat"))
    env, params = go1_env.make_env(cfg)
    tile, yaw, _ = jax.vmap(routes.first_column_start, (None, None, 0))(
        env, params, jax.random.split(jax.random.PRNGKey(0), 64))
    tile = np.asarray(tile)
    assert (tile[:, 0] == 0).all() and len(np.unique(tile[:, 1])) == env.tiles_shape[1]
    start = np.asarray(params.tile_centers)[tile[:, 0], tile[:, 1]]
    np.testing.assert_allclose(np.asarray(yaw), 0.0)
    assert (start[:, 0] + 35.0 < float(params.bounds[1]) - 2.0).all()


FLAT_SPEED = {0.5: 0.56, 1.5: 1.36, 2.5: 2.2, 3.5: 3.05}  # 12% fast, 9% slow, 12% slow, >= 3.0
FLAT_FALLS = {0.5: 0.0, 1.5: 0.02, 2.5: 0.01, 3.5: 0.004}  # target <= 1%
KNEES = {0.5: 0.995, 1.5: 0.98, 2.5: 1.0, 3.5: 0.99}  # target >= 99% of the steps
JOINT_SPEEDS = {0.5: 0.97, 1.5: 1.0, 2.5: 0.99, 3.5: 0.999}  # target >= 99% of the steps
EDGES_FALLS = {0.5: 0.05, 1.5: 0.1, 2.5: 0.0, 3.5: 0.06}  # target <= 5%


def fake_evaluate_expert(path, episodes, layout="flat", command=None, start_speed=0.0,
                         randomize="off", engine="mjx", workers=None):
    """evaluate_expert's results without a rollout, for the report's layout and verdicts."""
    tier = float(Path(path).parent.name)
    physics = {"engine": engine, "physics": f"{engine} (faked)", "solver_iterations": 1,
               "ls_iterations": 5}
    if randomize == "edges":
        assert engine == "mjx" and layout == "flat" and command is None
        return {"tier": tier, "fall_rate": EDGES_FALLS[tier], "physics": physics}
    assert randomize == "off"
    if layout == "flat":
        return {"tier": tier, "command": tier, "mean_speed": FLAT_SPEED[tier], "std_speed": 0.01,
                "fall_rate": FLAT_FALLS[tier], "left_map_rate": 0.0,
                "knee_in_range": KNEES[tier], "joint_speed_ok": JOINT_SPEEDS[tier],
                "physics": physics}
    if start_speed > 0:  # the handover column: commanded the tier's speed, starting at 3.5 m/s
        assert command == tier and start_speed == 3.5
        return {"fall_rate": 0.5, "left_map_rate": 0.0, "episodes_by_level": [2, 2],
                "falls_by_level": [1, 1], "physics": physics}
    return {"fall_rate": 0.25, "left_map_rate": 0.0, "episodes_by_level": [2, 2],
            "falls_by_level": [0, 1], "mean_speed": 1.0, "command": 1.2,
            "terrain_row": 2.5 if tier == 3.5 else tier,  # the 3.5 m/s expert: another row
            "physics": physics}


def report_rows(out: Path) -> tuple[list, dict]:
    """speed_tracking.md's table lines and its rows by expert, the cells of each."""
    table = [line for line in (out / "speed_tracking.md").read_text().splitlines()
             if line.startswith("|")]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[1:-1]]
            for line in table if line.startswith("| ") and "Expert" not in line}
    return table, rows


def test_speed_report_judges_each_target(monkeypatch, tmp_path):
    """The speed-tracking table's verdicts (speed within 10% of the command, >= 3.0 m/s for
    3.5; flat falls <= 1%; knees in range and joints within their speed limits on >= 99% of the
    steps; 'edges' falls <= 5%), with the expert rollouts replaced by fixed numbers."""
    monkeypatch.setattr(evaluate, "evaluate_expert", fake_evaluate_expert)
    out = tmp_path / "report"
    evaluate.speed_report(evaluate.Args(expert_dir=str(tmp_path), expert_episodes=4), out)
    table, rows = report_rows(out)
    assert len(table) == 6 and {line.count("|") for line in table} == {table[0].count("|")}
    header = [c.strip() for c in table[0].split("|")[1:-1]]
    assert header[3:12] == ["within 10%?", "Flat: falls", "<= 1%?", "Flat: knees in range (steps)",
                            ">= 99%?", "Flat: joint speeds within limits (steps)", ">= 99%?",
                            "Edges: falls", "<= 5%?"]
    verdicts = {col: [rows[t][col] for t in ("0.5", "1.5", "2.5", "3.5")]
                for col in (3, 5, 7, 9, 11)}
    assert verdicts == {3: ["no", "yes", "no", "yes"], 5: ["yes", "no", "yes", "yes"],
                        7: ["yes", "no", "yes", "yes"], 9: ["no", "yes", "yes", "yes"],
                        11: ["yes", "no", "yes", "no"]}
    assert rows["1.5"][4] == "2.0%" and rows["1.5"][6] == "98.0%" and rows["0.5"][8] == "97.0%"
    assert rows["1.5"][10] == "10.0%"
    assert rows["3.5"][12] == "2.5" and rows["1.5"][12] == "1.5"
    assert rows["3.5"][13] == "25.0%" and rows["3.5"][14] == "0/2 / 1/2"
    assert rows["3.5"][15] == "50.0%"
    text = (out / "speed_tracking.md").read_text()
    assert text.splitlines()[0].endswith("Physics: mjx (faked), 1 solver iteration, 5 line-search "
                                         "iterations.")
    saved = json.loads((out / "speed_tracking.json").read_text())
    assert [r["tier"] for r in saved["experts"]] == list(TIERS)
    assert saved["meta"]["engine"]["engine"] == "mjx"
    assert saved["meta"]["targets"] == evaluate.TARGETS


def test_speed_report_in_plain_mujoco_has_no_edges_row(monkeypatch, tmp_path):
    monkeypatch.setattr(evaluate, "evaluate_expert", fake_evaluate_expert)
    out = tmp_path / "report"
    evaluate.speed_report(evaluate.Args(expert_dir=str(tmp_path), expert_episodes=4,
                                        engine="mujoco"), out)
    table, rows = report_rows(out)
    assert len(table) == 6 and {line.count("|") for line in table} == {table[0].count("|")}
    assert all(rows[t][10:12] == ["MJX only", "-"] for t in ("0.5", "1.5", "2.5", "3.5"))
    assert rows["0.5"][9] == "no"  # the other targets are judged as in MJX
    saved = json.loads((out / "speed_tracking.json").read_text())
    assert saved["meta"]["engine"]["engine"] == "mujoco"
    assert all("edges" not in r for r in saved["experts"])


def test_expert_flag_prints_one_experts_report(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(evaluate, "evaluate_expert", fake_evaluate_expert)
    path = tmp_path / "1.5" / "policy.msgpack"
    path.parent.mkdir()
    path.write_bytes(b"")  # the rollouts are faked; the file only has to be there
    evaluate.main(evaluate.parse_args(["--expert", str(path)]))
    text = capsys.readouterr().out
    assert "expert 1.5 m/s" in text and "mean forward speed 1.360" in text
    assert "knees inside their Table 3 range on 98.0% of the steps" in text
    assert "within its speed limit on 100.0%" in text and "'edges' robot: falls 0.100" in text
    assert "falls by terrain level: 0: 0/2, 1: 1/2" in text and "falls 0.500" in text
    # with --out, also written: that expert's row of speed_tracking.md / .json
    evaluate.main(evaluate.parse_args(["--expert", str(path), "--out", str(tmp_path / "out")]))
    assert "mean forward speed 1.360" in capsys.readouterr().out
    saved = json.loads((tmp_path / "out" / "speed_tracking.json").read_text())
    assert [r["tier"] for r in saved["experts"]] == [1.5]
    assert saved["meta"]["command"].startswith("python evaluate.py --out ")
    rows = [line for line in (tmp_path / "out" / "speed_tracking.md").read_text().splitlines()
            if line.startswith("| 1.5 |")]
    assert len(rows) == 1
    with pytest.raises(SystemExit) as e:
        evaluate.main(evaluate.parse_args(["--expert", str(tmp_path / "none.msgpack")]))
    assert e.value.code == 1 and "missing expert" in capsys.readouterr().err


# -- scripts/rule_commands.py: tile-class rules in place of the selector ------------------

def _rule_commands():
    sys.path.insert(0, str(ROOT / "scripts"))
    import rule_commands
    return rule_commands


@pytest.mark.parametrize("argv", [["--routes", "8"], ["--seeds", "3"], ["--ahead", "-1"],
                                  ["--noise-seeds", "-2"],
                                  ["--difficulty", "0", "1.5"], ["--difficulty", "1", "0.5"]])
def test_rule_commands_refuses_bad_input(argv, capsys):
    with pytest.raises(SystemExit) as e:
        _rule_commands().parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(f"error: {argv[0]} ")


def test_rule_columns_are_the_tile_classes():
    cfg = routes.eval_env_config()
    env, params, terrains = routes.stacked_maps(cfg, (1000, 1001))
    # on each map, the centre of every tile, then a point on the border
    centres = [np.concatenate([t.tile_centers.reshape(-1, 2), [[-3.0, 4.0]]]) for t in terrains]
    cols = np.asarray(routes.rule_columns(env, terrains)(params, jnp.asarray(np.stack(centres))))
    for k, t in enumerate(terrains):
        kinds, rows = t.tile_types.ravel(), t.tile_tiers.ravel()
        expected = [routes.RULE_COLUMNS.index(routes.tile_class(*c)) for c in zip(kinds, rows)]
        assert cols[k, :-1].tolist() == expected and routes.RULE_COLUMNS[cols[k, -1]] == "flat"
        assert len(set(expected)) > 8  # the maps hold many classes, each its own column
    # a rule sees the row: the 0.5 m/s row's stones and the 3.5 m/s row's are different columns
    rule = routes.RULES["1.5 m/s on the 0.5 m/s row's stepping stones only"]
    assert rule[routes.tile_class(T.STEPPING, 0)] == 1 and rule[routes.tile_class(T.STEPPING, 3)] == 3


def test_rule_commands_end_to_end(random_checkpoints, tmp_path):
    rc = _rule_commands()
    # the random experts share their parameters; give the 2.5 m/s one bent joints, so that a robot
    # it drives falls over and every rule shows which expert drove its robot
    experts = tmp_path / "experts"
    shutil.copytree(random_checkpoints / "experts", experts)
    write_bent_expert(experts / "2.5" / "policy.msgpack", experts / "2.5" / "policy.msgpack")
    out = rc.run(rc.Args(seeds=(1000,), routes=1, noise_seeds=(0, 1), expert_dir=str(experts),
                         out=str(tmp_path / "rules")))
    assert list(out) == list(rc.RULES)
    saved = json.loads((tmp_path / "rules" / "rule_commands.json").read_text())
    assert list(saved["rules"]) == list(out) and saved["bound"]["pairs"] == 2
    assert saved["meta"]["command"].endswith(f"--out {tmp_path / 'rules'}")
    assert saved["rules"][list(out)[-1]]["speed_m_s"] == {c: 2.5 for c in routes.RULE_COLUMNS}
    table = (tmp_path / "rules" / "rule_commands.md").read_text()
    assert all(f"| {name} |" in table for name in out)
    for r in out.values():  # two noise seeds: two episodes of the one route
        assert r["routes"] == 2 and 0 <= r["falls"] <= 2 and r["pairs"] == 2
        assert -5.0 < r["mean_m"] < 35.0  # no faster than the fastest tier
    fast, method5, slow = (out[name] for name in (list(rc.RULES)[0], routes.RULE_METHOD5,
                                                  list(rc.RULES)[-1]))
    assert fast["lead_m"] == 0.0 and slow["lead_m"] == pytest.approx(
        slow["mean_m"] - fast["mean_m"], abs=1e-4)
    # the rules' tiers pick the experts: 2.5 m/s everywhere runs the bent 2.5 m/s expert, 3.5 m/s
    # everywhere the 3.5 m/s one
    assert slow["falls"] == 2 and fast["falls"] == 0
    # the method-5 rule has method 4's commands but keeps the 2.5 m/s expert
    assert rc.RULES[routes.RULE_METHOD5] == rc.RULES[list(rc.RULES)[0]]
    assert method5["falls"] == 2


@pytest.mark.parametrize("given, expected", [
    ("--xla_cpu_enable_fast_math=false",
     "--xla_cpu_enable_fast_math=false --xla_gpu_deterministic_ops=true"),
    ("--xla_gpu_deterministic_ops=false", "--xla_gpu_deterministic_ops=false"),
])
def test_importing_evaluate_turns_on_deterministic_gpu_ops(given, expected):
    """evaluate.py adds XLA's deterministic GPU ops to XLA_FLAGS before JAX starts, keeping the
    user's other flags and a setting of its own."""
    code = "import os, evaluate; print(os.environ['XLA_FLAGS'])"
    env = {**os.environ, "XLA_FLAGS": given, "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == expected


def test_no_script_imports_another():
    """The scripts import dual_layer/ and the ground below it (terrain, go1_env), never each
    other: evaluate.py, play.py and the trainers, scripts/, bench/ and deploy/."""
    scripts = [ROOT / n for n in ("evaluate.py", "play.py", "ppo_expert.py", "ddqn_speed.py")]
    scripts += sorted((ROOT / "scripts").glob("*.py")) + sorted((ROOT / "bench").glob("*.py"))
    scripts += sorted((ROOT / "deploy").glob("*.py"))
    names = {p.stem for p in scripts}
    assert {"ablation", "rule_commands", "contact_slots", "export_onnx", "run_onnx"} <= names
    for path in scripts:
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for node in ast.walk(tree)
                    if isinstance(node, ast.Import) for a in node.names}
        imported |= {name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                     for name in [*(node.module or "").split("."), *(a.name for a in node.names)]}
        assert not imported & (names - {path.stem}), (path.name, imported & names)
