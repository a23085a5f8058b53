"""evaluate.py: the distance measure, the shared routes, a tiny end-to-end run, bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import ddqn_speed
import evaluate
import go1_env
import ppo_expert
import terrain as T
from terrain import TIERS

ROOT = Path(__file__).resolve().parents[1]


# -- the distance measure ---------------------------------------------------------------------

def test_distance_straight_walk():
    t = np.arange(1, 501)
    x = (4.0 + 0.02 * t)[:, None]  # 1 m/s along +x
    alive = np.ones((500, 1), bool)
    np.testing.assert_allclose(evaluate.route_distance(np.array([4.0]), x, alive), [10.0], atol=1e-9)


def test_distance_is_along_the_initial_heading_when_turning():
    # a robot that turns 90 degrees left after 2 m and walks 3 m along +y has walked 2 m forward
    x = np.concatenate([4.0 + np.linspace(0.02, 2.0, 100), np.full(400, 6.0)])[:, None]
    alive = np.ones((500, 1), bool)
    np.testing.assert_allclose(evaluate.route_distance(np.array([4.0]), x, alive), [2.0], atol=1e-9)


def test_distance_stops_where_the_robot_fell():
    t = np.arange(1, 501)
    x = (4.0 + 0.05 * t)[:, None]  # 2.5 m/s, but it falls at step 200 and slides on
    alive = np.ones((500, 1), bool)
    alive[199:] = False  # alive[t] is False from the step of the fall on
    np.testing.assert_allclose(evaluate.route_distance(np.array([4.0]), x, alive), [0.05 * 200], atol=1e-9)


def test_falls_are_placed_on_the_tile_they_happened_on():
    t = T.make_terrain(T.TerrainConfig(layout="eval", seed=1000))
    size = t.tile_size
    # three robots, three steps: one falls on tile (2, 4) at its second step and slides on to tile (3, 4),
    # one walks on without falling, one falls beyond the grid's last column (on the border)
    xy = np.array([[[2.5 * size, 4.5 * size], [1.0, 1.0], [7.2 * size, 0.5 * size]],
                   [[2.6 * size, 4.5 * size], [1.5, 1.0], [7.4 * size, 0.5 * size]],
                   [[3.5 * size, 4.5 * size], [2.0, 1.0], [7.6 * size, 0.5 * size]]])[:, None]
    alive = np.array([[True, True, True], [False, True, False], [False, True, False]])[:, None]
    fell = np.array([[True, False, True]])
    falls = evaluate.fall_tiles([t], xy, alive, fell, dt=0.02)
    kind, row = falls["kind"], falls["row"]
    assert kind.tolist() == [[int(t.tile_types[2, 4]), -1, -1]]
    assert row.tolist() == [[int(t.tile_tiers[2, 4]), -1, -1]]
    assert falls["difficulty"][0, 0] == pytest.approx(t.tile_difficulty[2, 4]) and np.isnan(falls["difficulty"][0, 1:]).all()
    assert falls["x_in_tile"][0, 0] == pytest.approx(0.6 * size) and np.isnan(falls["x_in_tile"][0, 1:]).all()
    assert falls["time_s"][0, 0] == pytest.approx(0.04) and np.isnan(falls["time_s"][0, 1])  # fell in step 2
    assert falls["time_s"][0, 2] == pytest.approx(0.04)  # a fall on the border has a time but no tile
    # the first robot stood on tile (2, 4) up to its fall (not on (3, 4), where it slid after), the
    # second on tile (0, 0), the third on no tile
    entered = evaluate.tiles_entered([t], xy, alive)
    assert entered.shape == (1, 3, len(T.TERRAIN_TYPES), len(TIERS)) and entered.sum() == 2
    assert entered[0, 0, t.tile_types[2, 4], t.tile_tiers[2, 4]] == 1
    assert entered[0, 1, t.tile_types[0, 0], t.tile_tiers[0, 0]] == 1 and entered[0, 2].sum() == 0
    name = lambda i, j: f"{T.TERRAIN_TYPES[t.tile_types[i, j]]}, {TIERS[t.tile_tiers[i, j]]} m/s row"
    # the two tiles may be of one class: count into the expected dict
    expected = {name(0, 0): {"falls": 0, "entered": 0}, name(2, 4): {"falls": 0, "entered": 0}}
    expected[name(0, 0)]["entered"] += 1
    expected[name(2, 4)]["entered"] += 1
    expected[name(2, 4)]["falls"] += 1
    assert evaluate.falls_by_tile(kind, row, entered) == expected
    assert evaluate.fall_list(falls, seeds=(1000,), routes=np.array([4, 0, 0])) == [
        {"map_seed": 1000, "route": 4, "tile": name(2, 4), "difficulty": round(float(t.tile_difficulty[2, 4]), 3),
         "x_in_tile_m": round(0.6 * size, 2), "time_s": 0.04}]


def test_plan_gives_every_method_the_same_routes():
    plan = evaluate.make_plan((1, 4, 5, 6), 3)
    for m in (1, 4, 5, 6):
        assert plan.route[plan.method == m].tolist() == [0, 1, 2]
    assert plan.fixed[plan.method == 4].tolist() == [3, 3, 3] and (plan.fixed[plan.method >= 5] == -1).all()
    assert (plan.expert[plan.method == 5] == TIERS.index(2.5)).all() and (plan.expert[plan.method == 6] == -1).all()
    assert plan.selector[plan.method == 5].tolist() == [1, 1, 1] and plan.selector[plan.method == 6].tolist() == [2, 2, 2]


def test_command_use_counts_only_the_steps_walked():
    # two robots, four steps: the first walks all four, the second falls on its second step
    command = np.array([[0.5, 3.5], [0.5, 2.5], [3.5, 0.5], [3.5, 0.5]])
    alive = np.array([[True, True], [True, False], [True, False], [True, False]])
    mean, share = evaluate.command_use(command, alive)
    np.testing.assert_allclose(mean, [2.0, 3.0])  # (0.5+0.5+3.5+3.5)/4; (3.5+2.5)/2
    np.testing.assert_allclose(share, [[0.5, 0.0, 0.0, 0.5], [0.0, 0.0, 0.5, 0.5]])


def test_bad_methods_and_seeds_are_refused():
    with pytest.raises(go1_env.EnvError, match="methods are 1-6"):
        evaluate.Args(methods=(7,))
    with pytest.raises(go1_env.EnvError, match="training seeds"):
        evaluate.Args(seeds=(3, 1000))
    with pytest.raises(go1_env.EnvError, match="noise-level"):
        evaluate.Args(noise_level=-0.5)
    with pytest.raises(go1_env.EnvError, match="0 <= low <= high <= 1"):
        evaluate.Args(difficulty=(1.0, 0.5))


def test_every_method_meets_the_same_observation_noise():
    """Robot (map, route) draws the same noise under every method; maps and routes draw their own."""
    plan = evaluate.make_plan((1, 6), 2)
    first_obs = {}
    for level in (1.0, 0.0):
        env, one_map = go1_env.make_env(evaluate.eval_env_config(level), seed=1000)
        start, _ = evaluate.make_rollout(env, plan, (16,), {}, 1, noise_seed=3)
        first_obs[level] = np.asarray(start(ddqn_speed.stack_params([one_map, one_map]))[0].obs)  # [2, R, 235]
    noisy, exact = first_obs[1.0], first_obs[0.0]
    np.testing.assert_array_equal(noisy[:, plan.method == 1], noisy[:, plan.method == 6])
    assert not np.allclose(noisy[0], noisy[1])  # the same terrain twice, two noise draws
    assert not np.allclose(noisy[0, 0], noisy[0, 1])  # two routes of one map
    np.testing.assert_array_equal(exact[0], exact[1])
    assert 0.0 < np.abs(noisy - exact).max() < 1.0


# -- a tiny end-to-end run on random checkpoints ------------------------------------------------

@pytest.fixture(scope="module")
def random_checkpoints(tmp_path_factory):
    """Untrained experts (small networks) and untrained selectors over them."""
    root = tmp_path_factory.mktemp("ckpt")
    mesh = ppo_expert.make_mesh()
    for s in TIERS:
        args = ppo_expert.Args(speed=s, num_envs=2, num_minibatches=1, actor_hidden=(16, 16), critic_hidden=(16,))
        env, params = go1_env.make_env(args.env)
        init = ppo_expert.make_train(args, env, mesh)[0]
        ppo_expert.save_checkpoint(root / "experts" / f"{s}" / "checkpoint.msgpack", args,
                                   init(jax.random.PRNGKey(0), params), 0, 0.0)
    for kind in ("four", "single"):
        args = ddqn_speed.Args(experts=kind, expert_dir=str(root / "experts"), num_envs=2, num_maps=1,
                               buffer_size=4, q_hidden=(16,))
        speeds = TIERS if kind == "four" else (2.5,)
        experts, hidden, files = ddqn_speed.load_experts(args.expert_dir, speeds)
        env, params = ddqn_speed.make_maps(args)
        init = ddqn_speed.make_train(args, env, hidden)[0]
        ddqn_speed.save_checkpoint(root / "selectors" / kind / "checkpoint.msgpack", args,
                                   init(jax.random.PRNGKey(1), params), files, 0, 0.0)
    return root


def test_end_to_end_writes_table_and_figures(random_checkpoints, tmp_path):
    root = random_checkpoints
    out = tmp_path / "results"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--seeds", "1000", "1001", "--methods", "1", "4", "5", "6",
           "--episodes", "1", "--out", str(out), "--expert-dir", str(root / "experts"),
           "--selector-four", str(root / "selectors/four/checkpoint.msgpack"),
           "--selector-single", str(root / "selectors/single/checkpoint.msgpack")]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "simulated 10.0 s of 10 s" in run.stdout
    table = (out / "table4.md").read_text()
    for m, paper in ((1, "4.8"), (4, "20.5"), (5, "24.2"), (6, "25.5")):
        assert any(line.startswith(f"| {m} |") and f"| {paper} |" in line for line in table.splitlines())
    data = json.loads((out / "table4.json").read_text())
    breakdown = (out / "breakdown.md").read_text()
    for name, text in (("table4.md", table), ("breakdown.md", breakdown)):
        tables = [block.splitlines() for block in text.split("\n\n") if block.startswith("|")]
        assert len(tables) == (1 if name == "table4.md" or "No method fell." in text else 2), name
        for rows in tables:  # each row has its table's header's cells
            assert len(rows) == 6 and {line.count("|") for line in rows} == {rows[0].count("|")}, name
    if "No method fell." not in breakdown:  # the falls-by-tile table's totals are the methods' falls
        totals = {line.split("|")[1].strip(): line.split("|")[-2].strip()
                  for line in breakdown.split("\n\n")[-1].splitlines()[2:]}
        assert totals == {m: str(data["methods"][m]["falls"]) for m in ("1", "4", "5", "6")}
        for m in ("1", "4", "5", "6"):
            assert len(data["methods"][m]["fall_list"]) == sum(c["falls"] for c in data["methods"][m]["falls_by_tile"].values())
            by_tile = data["methods"][m]["falls_by_tile"].values()
            assert sum(c["falls"] for c in by_tile) <= data["methods"][m]["falls"]
            assert all(0 <= c["falls"] <= c["entered"] for c in by_tile)
    assert data["meta"]["seeds"] == [1000, 1001]
    assert data["meta"]["selector_trained_over_these_experts"] == {"single": True, "four": True}
    assert "trained over other expert checkpoints" not in run.stdout + table
    for m in ("1", "4", "5", "6"):
        r = data["methods"][m]
        assert r["routes"] == 2 and len(r["per_map_m"]) == 2
        assert np.isfinite(r["mean_m"]) and 0 <= r["falls"] <= 2
        # an untrained expert cannot walk 10 s at more than the fastest tier's speed
        assert -5.0 < r["mean_m"] < 35.0
        shares = r["command_share"]
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        assert 0.5 - 1e-6 <= r["mean_command_mps"] <= 3.5 + 1e-6
    assert data["methods"]["1"]["mean_command_mps"] == pytest.approx(0.5, abs=1e-6)
    assert data["methods"]["4"]["command_share"]["3.5"] == pytest.approx(1.0)
    assert "| Method |" in (out / "breakdown.md").read_text()
    for png in ("table4.png", "figure4.png", "figure4_experts.png", "figure5.png"):
        assert (out / png).stat().st_size > 5000, png


def test_missing_checkpoint_names_the_file_and_command(tmp_path):
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--expert-dir", str(tmp_path / "nothing")]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode != 0
    msg = run.stderr.strip().splitlines()
    assert len(msg) == 1 and "Traceback" not in run.stderr, run.stderr
    assert str(tmp_path / "nothing" / "0.5" / "checkpoint.msgpack") in msg[0]
    assert "python ppo_expert.py --speed 0.5" in msg[0]


def test_a_selector_is_refused_on_its_own_training_maps(random_checkpoints):
    path = random_checkpoints / "selectors/four/checkpoint.msgpack"
    sel = evaluate.load_selector(path, "four", "unused", seeds=(1000, 1001))
    assert sel.map_seeds == (0,)  # trained with terrain_seed 0 on one map
    with pytest.raises(go1_env.EnvError, match=r"evaluation seeds \[0\] were training maps"):
        evaluate.load_selector(path, "four", "unused", seeds=(0, 1000))
    with pytest.raises(ppo_expert.CheckpointError, match="over 'four' experts, expected 'single'"):
        evaluate.load_selector(path, "single", "unused", seeds=(1000,))


def write_bent_expert(src, dst):
    """Copy an untrained expert, its last layer changed to bend every joint far from its default
    angle, so that a robot it drives falls."""
    payload = ppo_expert.read_blob(src)
    last = sorted(payload["params"]["actor"])[-1]
    payload["params"]["actor"][last]["bias"] = np.full(12, 8.0, np.float32)
    ppo_expert.write_blob(dst, payload)


# -- scripts/rule_commands.py: terrain-type rules in place of the selector ------------------

def _rule_commands():
    sys.path.insert(0, str(ROOT / "scripts"))
    import rule_commands
    return rule_commands


def test_rule_commands_refuses_bad_input():
    rc = _rule_commands()
    with pytest.raises(go1_env.EnvError, match="1-7 routes"):
        rc.Args(routes=8)
    with pytest.raises(go1_env.EnvError, match="seeds must be >= 1000"):
        rc.Args(seeds=(3,))
    with pytest.raises(go1_env.EnvError, match="--ahead"):
        rc.Args(ahead=-1.0)


def test_rule_columns_single_out_the_hardest_stepping_stones():
    rc = _rule_commands()
    cfg = evaluate.eval_env_config()
    env, params, terrains = evaluate.eval_maps(cfg, (1000, 1001))
    # on each map, the centre of every tile, then a point on the border
    centres = [np.concatenate([t.tile_centers.reshape(-1, 2), [[-3.0, 4.0]]]) for t in terrains]
    cols = np.asarray(rc.rule_columns(env, terrains)(params, jax.numpy.asarray(np.stack(centres))))
    for k, t in enumerate(terrains):
        kinds, rows = t.tile_types.ravel(), t.tile_tiers.ravel()
        hard = (kinds == T.STEPPING) & (rows == TIERS.index(0.5))
        assert hard.any() and ((kinds == T.STEPPING) & ~hard).any()  # both kinds of stones are on these maps
        expected = np.where(hard, rc.TYPES.index(rc.HARD), kinds)
        assert cols[k, :-1].tolist() == expected.tolist() and cols[k, -1] == T.FLAT


def test_rule_commands_end_to_end(random_checkpoints, tmp_path):
    rc = _rule_commands()
    # the random experts share their parameters; give the 2.5 m/s one bent joints, so that a robot
    # it drives falls over and every rule shows which expert drove its robot
    experts = tmp_path / "experts"
    shutil.copytree(random_checkpoints / "experts", experts)
    write_bent_expert(experts / "2.5" / "checkpoint.msgpack", experts / "2.5" / "checkpoint.msgpack")
    out = rc.run(rc.Args(seeds=(1000,), routes=1, expert_dir=str(experts)))
    assert list(out) == list(rc.RULES)
    for r in out.values():
        assert r["routes"] == 1 and 0 <= r["falls"] <= 1
        assert -5.0 < r["mean_m"] < 35.0  # no faster than the fastest tier
    fast, method5, slow = (out[name] for name in (list(rc.RULES)[0], rc.METHOD5_EXPERT, list(rc.RULES)[-1]))
    # the rules' tiers pick the experts: 2.5 m/s everywhere runs the bent 2.5 m/s expert, 3.5 m/s
    # everywhere the 3.5 m/s one
    assert slow["falls"] == 1 and fast["falls"] == 0
    # the method-5 rule has method 4's commands but keeps the 2.5 m/s expert
    assert rc.RULES[rc.METHOD5_EXPERT] == rc.RULES[list(rc.RULES)[0]]
    assert method5["falls"] == 1


def test_expert_report_counts_falls_per_terrain_level(random_checkpoints, tmp_path):
    """The own-terrain part of the speed-tracking report (`--track-speed`, `ppo_expert.py --eval`)."""
    path = tmp_path / "3.5" / "checkpoint.msgpack"
    write_bent_expert(random_checkpoints / "experts" / "3.5" / "checkpoint.msgpack", path)
    r = ppo_expert.evaluate_expert(path, episodes=12, layout="train")
    assert r["tier"] == 3.5 and r["layout"] == "train" and r["episodes"] == 12
    assert len(r["episodes_by_level"]) == len(r["falls_by_level"]) == 5
    assert sum(r["episodes_by_level"]) == 12
    assert sum(n > 0 for n in r["episodes_by_level"]) >= 2  # levels drawn over all five, not one
    assert all(0 <= f <= n for f, n in zip(r["falls_by_level"], r["episodes_by_level"]))
    assert sum(r["falls_by_level"]) == round(r["fall_rate"] * 12)
    assert r["fall_rate"] > 0  # this expert falls: the counts are not trivially zero
    assert r["terrain_row"] == 3.5


def test_expert_report_uses_the_ground_the_expert_trained_on(random_checkpoints, tmp_path):
    """An expert trained with --env.terrain-tier is reported on that row's ground, with its own
    commands; one without, on its tier's row."""
    src = random_checkpoints / "experts" / "3.5" / "checkpoint.msgpack"
    payload = ppo_expert.read_blob(src)
    args = json.loads(payload["args"])
    args["env"]["terrain_tier"] = 2.5
    payload["args"] = json.dumps(args)
    ppo_expert.write_blob(tmp_path / "checkpoint.msgpack", payload)
    policy = ppo_expert.load_policy(tmp_path / "checkpoint.msgpack")
    moved = ppo_expert.report_env_config(policy, "train", 0)
    own = ppo_expert.report_env_config(ppo_expert.load_policy(src), "train", 0)
    assert moved.terrain.tier == 2.5 and own.terrain.tier == 3.5
    assert moved.commands == own.commands == T.TABLE2[3.5].command_range
    assert ppo_expert.report_env_config(policy, "flat", 0).terrain.layout == "flat"


def test_own_terrain_starts_leave_10_s_of_walking_on_the_map():
    """The own-terrain report's starts: each robot walks along its level towards the far end, so
    that 10 s at its command (at most 3.5 m/s) stay on the map, whatever the tile and the sign."""
    cfg = go1_env.EnvConfig(tier=3.5, terrain=go1_env.TerrainConfig(layout="train", tier=3.5),
                            max_init_level=4, command_range=(-1.0, 3.5), command_curriculum=False)
    env, params = go1_env.make_env(cfg)
    tile, yaw, vx = jax.vmap(ppo_expert.own_terrain_start, (None, None, 0))(
        env, params, jax.random.split(jax.random.PRNGKey(0), 512))
    tile, yaw, vx = np.asarray(tile), np.asarray(yaw), np.asarray(vx)
    assert len(np.unique(tile[:, 0])) == 5 and len(np.unique(tile[:, 1])) == env.tiles_shape[1]
    assert (vx < -0.3).any() and (vx > 3.0).any()  # both directions of walking are tried
    start = np.asarray(params.tile_centers)[tile[:, 0], tile[:, 1]]
    end = start + 10.0 * vx[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xmin, xmax, ymin, ymax = np.asarray(params.bounds)
    assert ((end[:, 0] > xmin + 2) & (end[:, 0] < xmax - 2) & (end[:, 1] > ymin + 2) & (end[:, 1] < ymax - 2)).all()
    # along the level's row: the robot stays on its level (its coordinate across the row is kept)
    row_axis = np.asarray(params.tile_centers)[0, -1] - np.asarray(params.tile_centers)[0, 0]
    across = np.array([-row_axis[1], row_axis[0]]) / np.linalg.norm(row_axis)
    np.testing.assert_allclose((end - start) @ across, 0.0, atol=1e-3)


def test_a_selector_over_other_experts_is_noticed(random_checkpoints):
    root = random_checkpoints
    sel = ddqn_speed.load_selector(root / "selectors" / "four" / "checkpoint.msgpack")
    _, _, files = ddqn_speed.load_experts(root / "experts", TIERS)
    assert ddqn_speed.same_experts(sel.expert_files, files)
    retrained = [dict(f, sha256="0" * 64) if f["speed"] == 0.5 else f for f in files]
    assert not ddqn_speed.same_experts(sel.expert_files, retrained)
    single = ddqn_speed.load_selector(root / "selectors" / "single" / "checkpoint.msgpack")
    assert ddqn_speed.same_experts(single.expert_files, retrained)  # it uses the 2.5 m/s expert only


def test_flat_starts_leave_10_s_at_3_5_m_s_on_the_map():
    env, params = go1_env.make_env(go1_env.EnvConfig(tier=3.5, terrain=go1_env.TerrainConfig(layout="flat")))
    tile, yaw, _ = jax.vmap(ppo_expert.first_column_start, (None, None, 0))(
        env, params, jax.random.split(jax.random.PRNGKey(0), 64))
    tile = np.asarray(tile)
    assert (tile[:, 0] == 0).all() and len(np.unique(tile[:, 1])) == env.tiles_shape[1]
    start = np.asarray(params.tile_centers)[tile[:, 0], tile[:, 1]]
    np.testing.assert_allclose(np.asarray(yaw), 0.0)
    assert (start[:, 0] + 35.0 < float(params.bounds[1]) - 2.0).all()


def test_speed_report_judges_each_target(monkeypatch, tmp_path):
    """The speed-tracking table's verdicts (within 10% of the command; >= 3.0 m/s for 3.5), with
    the expert rollouts replaced by fixed numbers."""
    flat = {0.5: 0.56, 1.5: 1.36, 2.5: 2.2, 3.5: 3.05}  # 12% fast, 9% slow, 12% slow, >= 3.0

    def fake(path, episodes, layout="flat", command=None, start_speed=0.0):
        tier = float(Path(path).parent.name)
        if layout == "flat":
            return {"tier": tier, "mean_speed": flat[tier], "std_speed": 0.01, "fall_rate": 0.0, "left_map_rate": 0.0}
        if start_speed > 0:  # the handover column: commanded the tier's speed, starting at 3.5 m/s
            assert command == tier and start_speed == 3.5
            return {"fall_rate": 0.5, "left_map_rate": 0.0, "episodes_by_level": [2, 2], "falls_by_level": [1, 1]}
        return {"fall_rate": 0.25, "left_map_rate": 0.0, "episodes_by_level": [2, 2], "falls_by_level": [0, 1],
                "terrain_row": 2.5 if tier == 3.5 else tier}  # the 3.5 m/s expert trained on another row

    monkeypatch.setattr(ppo_expert, "evaluate_expert", fake)
    evaluate.speed_report(evaluate.Args(expert_dir=str(tmp_path), track_episodes=4), tmp_path)
    table = [line for line in (tmp_path / "speed_tracking.md").read_text().splitlines() if line.startswith("|")]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[1:-1]]
            for line in table if line.startswith("| ") and "Expert" not in line}
    assert len(table) == 6 and {line.count("|") for line in table} == {table[0].count("|")}
    assert [rows[t][3] for t in ("0.5", "1.5", "2.5", "3.5")] == ["no", "yes", "no", "yes"]
    assert rows["3.5"][4] == "2.5" and rows["1.5"][4] == "1.5"
    assert rows["3.5"][5] == "25.0%" and rows["3.5"][6] == "0/2 / 1/2" and rows["3.5"][7] == "50.0%"
    saved = json.loads((tmp_path / "speed_tracking.json").read_text())
    assert [r["tier"] for r in saved] == list(TIERS)
