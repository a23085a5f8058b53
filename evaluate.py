"""Table 4 of the paper from the shipped experts and selectors, with its breakdown and Figures 4-5,
the report of one expert, and the crossing report.

    python evaluate.py                                   # Table 4: 10 maps x 7 routes x 5 seeds
    python evaluate.py --expert assets/experts/3.5/policy.msgpack   # one expert's report
    python evaluate.py --crossing                        # can slowing down pay?
    python evaluate.py --variants look fast fall hard all   # the selector variants as methods 7-11

The paper (Zhang et al., Appl. Sci. 14(19):8697, 2024, §3, Table 4) compares the distance the Go1
walks forward in 10 s under six control methods:
  1-4  a fixed 0.5 / 1.5 / 2.5 / 3.5 m/s command, each with its own expert;
  5    the 2.5 m/s expert, its command chosen every 0.4 s by a selector trained over it;
  6    the dual layer: the selector picks the command and the matching expert.
Every method walks the same routes: on each evaluation map (the 7x7 mixed layout, seeds
terrain.EVAL_SEEDS, disjoint from every training seed) a robot starts at the centre of each tile of
the grid's first column facing +x (10 s at 3.5 m/s stays on the map), once per noise seed
(--noise-seeds, five by default); each selector's lead over the furthest fixed command is paired
over (map, noise seed). Distance = displacement
along the initial heading; a fall stops the distance where the robot fell. All routes of all
methods run as one batch through one compiled rollout (dual_layer/routes.py, each policy step
dual_layer.policy's dual-layer step), in a few chunks so that progress shows.

An expert's report (`--expert`, and `--track-speed` for all four): speed tracking, knee range and
joint speeds on flat ground, falls on its own training terrain by curriculum level, falls after a
handover start (the trunk already moving at 3.5 m/s) and falls of the hardest randomised robot
('edges'), all with exact observations and the deterministic policy.

Selectors beyond the paper's (ddqn_speed.py's look-ahead scan, decision period and fall penalty)
join as methods 7, 8, ... with --variants, each a dual layer over the four experts.
scripts/ablation.py runs them against the fixed commands over several noise seeds.

Two physics engines run every number: MJX (`--engine mjx`, the default), the experts' training
physics with its single solver iteration, and plain MuJoCo (`--engine mujoco`,
dual_layer.routes.MujocoEngine): `mujoco.mj_step` in C on the same model and maps with a converged
solver, as a deployment simulator runs it. Both share the control law, observation, rewards, ends
and every statistic.

How it differs from the paper: 70 routes per method (10 maps x 7) instead of 10 runs; the robots
observe with the experts' training sensor noise; Figure 5 shows the table's own route where the two
methods part, not a step obstacle (docs/implementation.md, "Evaluation").

Outputs under --out (by default results/, and results/mujoco/ for the plain-MuJoCo engine):
table4.md, table4.json, table4.png (ours beside the paper), breakdown.md (distance and falls per
terrain type and per tile class), figure4.png (training curves from the log.csv files beside the
checkpoints), figure5.png (frames rendered by dual_layer/render.py when an offscreen OpenGL is
available, and speed and command along that route), speed_tracking.md/.json (--track-speed),
crossing.md/.json (--crossing: each expert's falls and time on one tile of each class after a
handover from 3.5 m/s, and the tile-class rules' bound: can slowing down pay?).
Each table's header and json name the engine and its solver settings.

A run repeats bit for bit on one machine, on a GPU too: this module turns on XLA's deterministic
GPU ops (`--xla_gpu_deterministic_ops`, added to XLA_FLAGS before JAX starts, unless XLA_FLAGS
already sets it), which sum MJX's scatter-adds in a fixed order instead of with atomic additions.
They cost an evaluation no measurable time but training over a third of its env throughput
(results/gpu/throughput.json), so the training scripts leave them off. A program that starts JAX
before it imports this module runs without them.
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import json
import sys
import textwrap
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal, Optional, Sequence

import dual_layer  # noqa: E402  (imports nothing heavy: it runs before JAX starts)

dual_layer.deterministic_gpu_ops()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import go1_env  # noqa: E402
import terrain as terrain_lib  # noqa: E402
from dual_layer import run as run_lib  # noqa: E402
from dual_layer.policy import (DECISION_STEPS, load_experts, load_policy,  # noqa: E402
                               policy_action)
from dual_layer.render import render_frames  # noqa: E402
from dual_layer.routes import (CHECKPOINT_ERRORS, EXPERT_DIR, PAPER_TABLE4,  # noqa: E402
                               SELECTOR_DIR, SELECTOR_FOUR, SELECTOR_SINGLE, MujocoEngine,
                               Plan, bound_text, check_chunks, check_difficulty, check_variants,
                               difficulty_text, draw_tiles, engine_info, eval_env_config,
                               first_column_start, last_step, load_policies, md_head,
                               merge_seeds, own_terrain_start, paired_lead, paired_verdict,
                               physics_text, print_progress, report_env_config, rule_bound,
                               run_meta, run_methods, run_rollout, run_rules, stack_params,
                               stacked_maps, tile_class, walking_steps)
from dual_layer.run import CheckpointError, pyplot, read_column, running_mean  # noqa: E402
from go1_env import EnvError  # noqa: E402
from terrain import TERRAIN_TYPES, TIERS  # noqa: E402

HANDOVER_SPEED = TIERS[-1]
"""Start speed of the handover report (m/s): the selector hands over robots running this fast."""


@dataclass(frozen=True)
class Args:
    """Evaluate the shipped checkpoints: Table 4, its breakdown, Figures 4 and 5; or one expert."""

    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); 1000 and up, the seeds no training run uses."""
    methods: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    """Methods of Table 4 to run (1-6)."""
    episodes: int = 7
    """Routes per map: a robot starts on each of the first `episodes` tiles of the grid's first
    column."""
    out: Optional[str] = None
    """Folder for the tables and figures (made when they are written); None = results/ for the MJX
    engine, results/mujoco/ for the plain-MuJoCo one."""
    engine: Literal["mjx", "mujoco"] = "mjx"
    """Physics of every rollout (Table 4 and the expert report): 'mjx', the experts' training
    physics (1 solver iteration); 'mujoco', plain MuJoCo's mj_step with a converged solver (100
    iterations, 50 line-search iterations), as a deployment simulator runs it."""
    workers: Optional[int] = None
    """Threads that step the plain-MuJoCo engine's robots; None = one per CPU core."""
    expert_dir: str = EXPERT_DIR
    """Folder with <speed>/policy.msgpack for the four experts (and their log.csv for Figure 4)."""
    selector_four: str = SELECTOR_FOUR
    """Selector over the four experts (method 6)."""
    selector_single: str = SELECTOR_SINGLE
    """Selector over the 2.5 m/s expert (method 5)."""
    variants: tuple[str, ...] = ()
    """More dual-layer rows, methods 7, 8, ...: the selectors
    <selector-dir>/<name>/selector.msgpack over the four experts (dual_layer.policy.
    SELECTOR_VARIANTS names those scripts/train_all.sh trains, e.g. --variants look fast fall hard
    all)."""
    selector_dir: str = SELECTOR_DIR
    """Folder of the --variants selectors."""
    figures: bool = True
    """Write the figures: table4.png, Figure 5 (needs methods 4 and 6) and Figure 4."""
    figure4: bool = True
    """With --figures, also Figure 4: the training curves from the log.csv beside each checkpoint,
    the same under every evaluation setting."""
    expert: Optional[str] = None
    """Report this one expert (a policy.msgpack) instead of running Table 4; printed, and with
    --out written to its speed_tracking.md / .json."""
    crossing: bool = False
    """Instead of Table 4, the crossing report (crossing.md): whether slowing down can pay, from
    each expert's falls and time on one tile of each class after a handover from 3.5 m/s, and
    the tile-class rules' bound on Table 4's routes (CPU: about 20 minutes)."""
    track_speed: bool = False
    """Also report each of the four experts, as --expert does, into speed_tracking.md."""
    expert_episodes: int = 256
    """Episodes of 10 s per part of an expert's report."""
    chunks: int = 5
    """An episode (25 of the paper's 0.4 s decisions) runs in this many compiled calls, with
    progress between them; must divide 25."""
    noise_level: float = 1.0
    """Observation noise, in units of the training noise (legged_gym's noise scales): 1 = the
    sensor model every expert trained with; 0 = exact observations."""
    noise_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of the observation noise, one episode of every route per seed; robot (map, route)
    draws the same noise key under every method, so that methods compare over (map, seed)
    pairs."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the evaluation tiles' difficulty, uniform per tile: (0, 1) = the range the experts'
    curricula span (the paper's test tiles); (1, 1) = every tile at its Table 2 row's full
    heights. The maps' tile types and rows stay the same."""

    RANGES: ClassVar[dict] = dict(
        seeds=(min(terrain_lib.EVAL_SEEDS), 2**31 - 1), methods=(1, 6), episodes=(1, 7),
        expert_episodes=(1, 65536), chunks=(1, 25), noise_level=(0.0, 10.0),
        noise_seeds=(0, 2**31 - 1), difficulty=(0.0, 1.0), workers=(1, 1024))


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------

def write_table(results: dict, out: Path, meta: dict) -> str:
    """table4.md, table4.json and breakdown.md into `out`; returns table4.md's text."""
    seeds = meta["noise_seeds"]
    lines = [f"Table 4: distance walked forward in 10 s, mean +- std over {meta['maps']} "
             f"evaluation maps (seeds {meta['seeds'][0]}..{meta['seeds'][-1]}; each map's mean "
             f"over its {meta['routes_per_map']} routes and {len(seeds)} noise seed"
             f"{'s' if len(seeds) > 1 else ''}), observation noise "
             f"{meta['noise_level']:g} x training noise"
             + difficulty_text(meta["difficulty"]) + ". Physics: "
             + physics_text(meta["engine"]) + ".",
             "", *md_head("Method", "Control method", "Paper (m)", "Ours (m)", "Ours - paper (m)",
                          "Falls", "Mean command (m/s)")]
    for m, r in results.items():
        paper = (("-", "-") if r["paper_m"] is None else
                 (f"{r['paper_m']:.1f}", f"{r['mean_m'] - r['paper_m']:+.1f}"))
        lines.append(f"| {m} | {r['description']} | {paper[0]} | {r['mean_m']:.1f} +- "
                     f"{r['std_over_maps_m']:.1f} | {paper[1]} | "
                     f"{r['falls']} / {r['routes']} | {r['mean_command_mps']:.2f} |")
    leads = [(m, lead) for m, r in results.items() for lead in r.get("lead", ())]
    if leads:
        pairs = leads[0][1]["pairs"]
        lines += ["", f"Paired over the {pairs} (map, noise seed) pairs (each pair's mean over "
                  "its routes; mean +- standard error; 'ahead' or 'behind' where two standard "
                  "errors leave out 0, else 'no order'): " + "; ".join(
                      f"method {m} - method {d['over']}"
                      + (" (the furthest fixed command)" if d["over"] <= 4 else "")
                      + f": {d['mean_m']:+.2f} +- {d['se_m']:.2f} m, {d['verdict']}"
                      for m, d in leads) + "."]
    lines += ["", "Checkpoints: " + ", ".join(f"{k} {v[:12]}"
                                            for k, v in meta["checkpoints"].items())]
    variants = {m: meta["variants"][m - 7] for m in results if m >= 7}
    if variants:
        lines += ["", "Selectors of the methods beyond the paper's, trained by: " + "; ".join(
            f"{m} '{name}': `{meta['selectors_trained_by'][name]}`"
            for m, name in variants.items())]
    other = [k for k, same in meta["selector_trained_over_these_experts"].items() if not same]
    if other:
        lines += ["", "Note: the " + " and ".join(f"'{k}'" for k in other) + " selector(s) were "
                  "trained over other expert files than these (their sha256 differ)."]
    text = "\n".join(lines) + "\n"
    (out / "table4.md").write_text(text)
    (out / "table4.json").write_text(json.dumps({"meta": meta, "methods": results}, indent=1))

    breakdown = ["Distance walked on each terrain type per route (m) and falls that happened on "
                 f"it. Physics: {physics_text(meta['engine'])}.", "",
                 *md_head("Method", *TERRAIN_TYPES)]
    for m, r in results.items():
        cells = [f"{r['per_type'][t]['distance_per_route']:.1f} m, "
                 f"{r['per_type'][t]['falls']} falls" for t in TERRAIN_TYPES]
        breakdown.append(f"| {m} | " + " | ".join(cells) + " |")
    breakdown += ["", "'flat' is the border and the flat parts of no tile type: routes that run "
                  "past the grid's last column.", "",
                  "Falls by the tile they happened on, its type and the Table 2 row its "
                  "parameters were drawn from (the 0.5 m/s tier's row is the hardest ground): "
                  "falls / tiles of that class the method's robots entered. Classes no method "
                  "fell on are left out.",
                  ""]
    kinds = sorted({k for r in results.values() for k, v in r["falls_by_tile"].items()
                    if v["falls"]})
    if kinds:
        breakdown += md_head("Method", *kinds, "All falls")
        for m, r in results.items():
            cells = [r["falls_by_tile"].get(k, {"falls": 0, "entered": 0}) for k in kinds]
            counts = " | ".join(f"{c['falls']} / {c['entered']}" for c in cells)
            breakdown.append(f"| {m} | {counts} | {r['falls']} |")
    else:
        breakdown.append("No method fell.")
    (out / "breakdown.md").write_text("\n".join(breakdown) + "\n")
    return text


def paired_leads(plan: Plan, dist, results: dict) -> dict:
    """{method: [lead]} for each selector's method (5 and up): its lead over the furthest fixed
    command among methods 1-4 run, method 6's over method 5, and a variant's (7 and up) over
    methods 5 and 6, each {"over", "mean_m", "se_m", "pairs", "verdict"} over (map, noise seed)
    pairs (paired_lead, paired_verdict). dist [seeds, maps, R] per robot of `plan`; every method
    walks the same routes in the same order."""
    fixed = [m for m in results if m <= 4]
    best = [max(fixed, key=lambda m: results[m]["mean_m"])] if fixed else []
    out = {}
    for m in (m for m in results if m >= 5):
        out[m] = []
        others = {5: [], 6: [5]}.get(m, [5, 6])  # method 5: none; 6: 5; a variant: 5 and 6
        for k in best + [k for k in others if k in results]:
            lead, se, pairs = paired_lead(dist[..., plan.method == m], dist[..., plan.method == k])
            out[m].append({"over": k, "mean_m": lead, "se_m": se, "pairs": pairs,
                           "verdict": paired_verdict(lead, se)})
    return out


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------

def save_quantized(fig, path: Path) -> None:
    """Save a figure with rendered frames as a 256-colour PNG: a quarter of the bytes of a
    full-colour one, no difference a reader sees."""
    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    image = Image.open(buffer).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(path, optimize=True)


def plot_table(results: dict, path: Path, engine: dict) -> None:
    plt = pyplot()
    ms = list(results)
    x = np.arange(len(ms))
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax.bar(x - 0.2, [PAPER_TABLE4.get(m, np.nan) for m in ms], 0.4, color="0.7",
           label="paper (Isaac Gym)")
    ax.bar(x + 0.2, [results[m]["mean_m"] for m in ms], 0.4,
           yerr=[results[m]["std_over_maps_m"] for m in ms], color="tab:blue", capsize=3,
           label=f"ours ({'MJX' if engine['engine'] == 'mjx' else 'plain MuJoCo'})")
    ax.set_xticks(x, [f"{m}" for m in ms])
    ax.set(xlabel="method", ylabel="distance in 10 s (m)",
           title="Table 4: distance walked in 10 s")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


EXPERT_WINDOW = 20
"""Figure 4: iterations per running mean of an expert's curve (its episodes end unevenly)."""


def figure4(args: Args, path: Path) -> None:
    """The paper's Figure 4 from the log.csv beside each checkpoint: mean episode return against
    the training iteration (the paper's 'episode'), the four PPO experts (lower layer) and the
    two DDQN selectors (upper layer)."""
    plt = pyplot()
    fig, (ax_ppo, ax_sel) = plt.subplots(1, 2, figsize=(12, 4.2), dpi=110)
    colors = dict(zip(TIERS, ("tab:green", "tab:olive", "tab:orange", "tab:red")))
    missing = []
    for s in TIERS:
        log = Path(args.expert_dir) / f"{s}" / "log.csv"
        if not log.is_file():
            missing.append(str(log))
            continue
        x, y = running_mean(*read_column(log), EXPERT_WINDOW)
        ax_ppo.plot(x, y, color=colors[s], lw=1.6, label=f"{s} m/s expert")
    ax_ppo.text(0.01, 0.99, "drops: a resumed run's robots start fresh episodes",
                transform=ax_ppo.transAxes, ha="left", va="top", fontsize=8, color="0.35")
    ax_ppo.set(title=f"PPO speed experts (running mean of {EXPERT_WINDOW} iterations)",
               xlabel="training iteration (the paper's 'episode')",
               ylabel="mean episode return (Table 1 rewards)")
    for path_, label, color in ((args.selector_four, "method 6: over the four experts",
                                 "tab:blue"),
                                (args.selector_single, "method 5: over the 2.5 m/s expert",
                                 "tab:purple")):
        log = Path(path_).with_name("log.csv")
        if not log.is_file():
            missing.append(str(log))
            continue
        ax_sel.plot(*read_column(log), color=color, lw=1.8, marker="o", ms=3, label=label)
    ax_sel.set(title="DDQN speed selectors", xlabel="training iteration (the paper's 'episode')",
               ylabel="mean episode return (Eq. 4, 25 decisions)")
    for ax in (ax_ppo, ax_sel):
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8, loc="lower right")
    if missing:
        fig.text(0.5, 0.01, "no log at " + ", ".join(missing), ha="center", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


PART_WINDOW = 3.0
"""Figure 5 (m): the selector's first slower command must come at most this far before the place
where the fixed 3.5 m/s robot falls, and after as much walking at 3.5 m/s."""


def contrast_route(plan: Plan, x, command, alive, fell) -> Optional[tuple[int, int]]:
    """Figure 5's route, (map index, route), where the dual layer (method 6) and the fixed 3.5 m/s
    command (method 4) part: method 4 falls, method 6 does not, and the selector first commands a
    slower speed shortly before that place (PART_WINDOW), having walked at 3.5 m/s until then; of
    those routes the one where method 6 walks furthest past the fall. Without one: the route of
    the largest gain where only method 4 fell, else of the largest distance difference.
    x (distance along the route), command, alive [T, maps, R]; fell [maps, R]. None without
    both methods."""
    if not {4, 6} <= set(plan.method.tolist()):
        return None
    r4, r6 = (np.flatnonzero(plan.method == m) for m in (4, 6))  # same route order (make_plan)
    end = last_step(alive)  # [maps, R]
    reach = np.take_along_axis(x, end[None], axis=0)[0]  # [maps, R]
    gain = reach[:, r6] - reach[:, r4]
    saved = fell[:, r4] & ~fell[:, r6]
    slower = command[:, :, r6] < TIERS[-1] - 1e-3  # [T, maps, routes]
    first = np.where(slower.any(axis=0), np.argmax(slower, axis=0), -1)
    where = np.take_along_axis(x[:, :, r6], np.maximum(first, 0)[None], axis=0)[0]
    near = (where >= reach[:, r4] - PART_WINDOW) & (where <= reach[:, r4])
    parts = saved & (first >= 0) & (where >= PART_WINDOW) & near
    for pick in (parts, saved):
        if pick.any():
            score = np.where(pick, gain, -np.inf)
            break
    else:
        score = np.abs(gain)
    k, r = np.unravel_index(np.argmax(score), score.shape)
    return int(k), int(plan.route[r4][r])


def first_at(x: np.ndarray, target: float) -> int:
    """First step at which x [T] reaches target, or the last step if it never does."""
    hit = np.flatnonzero(x >= target)
    return int(hit[0]) if hit.size else len(x) - 1


def figure5(plan: Plan, trace: dict, fell, terrains, seeds, dt: float, path: Path,
            picked: Optional[tuple[int, int]]) -> str:
    """Method 6 (A) beside method 4 (B) on the route where they part (picked: contrast_route's
    map index and route): frames where the selector slows down, where the fixed command falls and
    after, then speed and command along the route over its tiles. Returns the caption, which the
    figure carries too."""
    x = trace["qpos"][..., 0] - trace["start_x"]  # [T, maps, R]: distance along the route
    if picked is None:
        return "Figure 5 needs methods 4 and 6"
    k, route = picked
    terrain = terrains[k]
    robot = {m: int(np.flatnonzero((plan.method == m) & (plan.route == route))[0]) for m in (4, 6)}
    xs = {m: x[:, k, r] for m, r in robot.items()}
    qpos = {m: trace["qpos"][:, k, r] for m, r in robot.items()}  # [T, 19]
    cmd = {m: trace["command"][:, k, r] for m, r in robot.items()}
    end = {m: int(last_step(trace["alive"][:, k, r])) for m, r in robot.items()}
    fallen = {m: bool(fell[k, r]) for m, r in robot.items()}
    slower = np.flatnonzero(cmd[6][:end[6] + 1] < TIERS[-1] - 1e-3)
    # the place where they part: where method 4 fell, else where the selector first slowed down
    if fallen[4]:
        place = xs[4][end[4]]
    else:
        place = xs[6][slower[0]] if slower.size else xs[6][end[6]] / 2
    start = xs[6][slower[0]] if slower.size and xs[6][slower[0]] < place else place - 1.0
    picks = {}
    for m in (4, 6):
        at = min(first_at(xs[m], place), end[m])
        after = (min(end[m] + int(0.6 / dt), len(xs[m]) - 1) if fallen[m] and end[m] <= at + 1
                 else first_at(xs[m], place + 2.0))
        picks[m] = [min(first_at(xs[m], start), end[m]), at, after]
    frames = {m: render_frames(terrain, [qpos[m][i] for i in picks[m]]) for m in (4, 6)}
    have_frames = all(f is not None for f in frames.values())

    x0 = trace["start_x"][k, robot[4]]
    there = 4 if fallen[4] else 6  # the robot whose position at that place names its tile
    i, j, _ = terrain_lib.tile_of(qpos[there][picks[there][1], :2], terrain.tile_size,
                                  terrain.tile_types.shape, np)
    ground = (f"a {TERRAIN_TYPES[terrain.tile_types[i, j]]} tile of the "
              f"{TIERS[terrain.tile_tiers[i, j]]} m/s row")
    if not slower.size:
        story = ["The selector commands 3.5 m/s throughout, as the fixed command does"]
    elif xs[6][slower[0]] < 0.5:
        story = [f"The selector commands {cmd[6][slower[0]]:g} m/s from the start"]
    else:
        story = [f"Both robots are commanded 3.5 m/s until, at {xs[6][slower[0]]:.1f} m, the "
                 f"selector commands {cmd[6][slower[0]]:g} m/s"]
    if fallen[4]:
        story.append(f"at {place:.1f} m, on {ground}, the robot with the fixed 3.5 m/s command "
                     "(B) falls")
    else:
        story.append(f"the robot with the fixed 3.5 m/s command (B) walks {xs[4][end[4]]:.1f} m")
    if fallen[6]:
        story.append(f"the dual layer (A) falls at {xs[6][end[6]]:.1f} m")
    elif fallen[4] and xs[6][end[6]] > place:
        story.append(f"the dual layer (A) crosses that place at {cmd[6][picks[6][1]]:g} m/s and "
                     f"walks {xs[6][end[6]]:.1f} m in 10 s")
    else:
        story.append(f"the dual layer (A) walks {xs[6][end[6]]:.1f} m in 10 s")
    caption = f"Map {seeds[k]}, route {route}. " + "; ".join(story) + "."

    plt = pyplot()
    fig = plt.figure(figsize=(12, 10.5 if have_frames else 4.6), dpi=110)
    grid = fig.add_gridspec(3 if have_frames else 1, 3,
                            height_ratios=[1, 1, 1.0] if have_frames else [1])
    if have_frames:
        for row, (m, label) in enumerate(((6, "A: dual layer"), (4, "B: fixed 3.5 m/s"))):
            for col in range(3):
                ax = fig.add_subplot(grid[row, col])
                ax.imshow(frames[m][col])
                ax.set_axis_off()
                s = picks[m][col]
                ax.set_title(f"{label[0]}{col + 1}: {xs[m][s]:.1f} m, t = {(s + 1) * dt:.2f} s, "
                             f"command {cmd[m][s]:g} m/s", fontsize=9)
            fig.axes[-3].text(-0.04, 0.5, label, transform=fig.axes[-3].transAxes, rotation=90,
                              ha="right", va="center", fontsize=10)
    ax = fig.add_subplot(grid[-1, :])
    far = max(xs[4][end[4]], xs[6][end[6]]) + 0.5
    draw_tiles(ax, terrain, route, x0, far, 4.1)
    for m, color, label in ((4, "tab:red", "B: fixed 3.5 m/s"), (6, "tab:blue", "A: dual layer")):
        n = end[m] + 1
        speed = trace["speed"][:n, k, robot[m]]
        ax.plot(xs[m][:n], speed, color=color, lw=1.3, label=f"{label}: speed")
        ax.plot(xs[m][:n], cmd[m][:n], color=color, lw=1.3, ls="--", label=f"{label}: command")
        if fallen[m]:
            ax.plot(xs[m][end[m]], speed[-1], "x", color=color, ms=10, mew=2,
                    label=f"{label}: fall")
    lowest = min(trace["speed"][:end[m] + 1, k, robot[m]].min() for m in (4, 6))
    ax.set(xlim=(0, far), ylim=(min(-0.6, lowest - 0.2), 4.6),
           xlabel="distance walked along the route (m)", ylabel="forward speed (m/s)")
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda n: labels[n])  # A's lines, then B's
    ax.legend([handles[n] for n in order], [labels[n] for n in order], fontsize=8, ncol=3,
              loc="lower left", bbox_to_anchor=(0.03, 0.0))
    ax.grid(alpha=0.3)
    fig.suptitle(textwrap.fill("Figure 5. " + caption, 140), fontsize=10)
    fig.tight_layout()
    save_quantized(fig, path)
    plt.close(fig)
    if not have_frames:
        caption += " (no offscreen OpenGL: frames left out; setup.sh installs OSMesa)"
    return caption


# ----------------------------------------------------------------------------------------------
# The report of one expert
# ----------------------------------------------------------------------------------------------

def evaluate_expert(path, episodes: int = 256, seed: int = 0, layout: str = "flat",
                    command: Optional[float] = None, start_speed: float = 0.0,
                    randomize: str = "off", engine: str = "mjx",
                    workers: Optional[int] = None) -> dict:
    """Deterministic rollouts of `episodes` 10 s episodes (one per robot, no noise), in MJX or
    (engine 'mujoco') plain MuJoCo.

    layout 'flat': speed tracking at `command` (default the tier speed) from the first column of
    tiles, facing +x (`first_column_start`); 'train': the expert's own training terrain (its
    tier's Table 2 row, or the row of --env.terrain-tier if it trained with one) at a random level
    and the tier's random commands (or `command`), each robot walking along its level
    (`own_terrain_start`). start_speed > 0: a handover, the trunk already moving forward at that
    speed (m/s) at the start, as when the selector hands a running robot to this expert.
    randomize: the robot's dynamics ('off' the nominal robot, 'edges' the hardest; MJX only).
    Returns mean forward speed (body frame, over the steps before the episode ended), its spread
    over robots, the fall fraction, the fraction that left the map (an end but not a fall, as in
    training; both starts leave room for 10 s), the shares of the steps walked with all four
    knees inside Table 3's range and with every joint within its motor's speed limit, the
    physics (engine_info), and (train layout) the episodes and falls on each terrain level."""
    policy = load_policy(path)
    cfg = report_env_config(policy.env_config, policy.tier, layout, seed, randomize)
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    env_params = env.make_params(terrain)
    vx = policy.tier if command is None else env.check_command(command)
    knees = np.array([j for j in range(go1_env.NUM_ACTIONS)
                      if env.mj_model.joint(j + 1).name.endswith("calf_joint")])

    def start(key):
        def one(k):
            k_start, k_reset = jax.random.split(k)
            tile, yaw, vx0 = (own_terrain_start(env, env_params, k_start) if layout == "train"
                              else first_column_start(env, env_params, k_start))
            return env.reset_to(env_params, k_reset, tile, yaw, vx0, v0=start_speed)

        state = jax.vmap(one)(jax.random.split(key, episodes))
        if layout == "flat" or command is not None:
            state = jax.vmap(env.set_command, (0, None))(state, vx)
        return state

    def act(actor_params, normalizer, state):
        return policy_action(policy.actor_hidden, actor_params, normalizer, state.obs)

    def tally(t: dict, state: go1_env.State) -> dict:
        """The counts after a step, of the robots still walking before it (so the step that ended
        an episode counts). An episode ends at a fall or, as in training, where the robot leaves
        the map (past that it would walk off the heightfield's edge and drop: not a fall of the
        policy)."""
        walking = t["walking"]
        knee = state.data.qpos[..., 7:][..., knees]
        in_range = ((knee >= env.lower_limit[knees]) & (knee <= env.upper_limit[knees])).all(-1)
        slow = (jnp.abs(state.data.qvel[..., 6:]) <= env.speed_limit).all(-1)
        speed = jnp.where(walking, state.metrics["speed/forward"], 0.0)
        return {"walking": walking & ~(state.terminated | state.truncated),
                "fell": t["fell"] | (walking & state.terminated),
                "speed_sum": t["speed_sum"] + speed,
                "steps": t["steps"] + walking,
                "knee_steps": t["knee_steps"] + (walking & in_range),
                "slow_steps": t["slow_steps"] + (walking & slow)}

    def tally0(shape) -> dict:
        zeros = jnp.zeros(shape)
        return {"walking": jnp.ones(shape, bool), "fell": jnp.zeros(shape, bool),
                "speed_sum": zeros, "steps": zeros, "knee_steps": zeros, "slow_steps": zeros}

    key = jax.random.PRNGKey(seed)
    if engine == "mjx":
        @jax.jit
        def run(key, actor_params, normalizer):
            def body(carry, _):
                state, t = carry
                state = jax.vmap(env.step, (None, 0, 0))(env_params, state,
                                                         act(actor_params, normalizer, state))
                return (state, tally(t, state)), None

            init = (start(key), tally0(episodes))
            return jax.lax.scan(body, init, None, length=cfg.max_steps)[0]

        state, t = run(key, policy.params, policy.normalizer)
    else:  # the same starts, actions and counts on a batch of one map
        sim = MujocoEngine(env, [terrain], episodes, workers)
        params = stack_params([env_params])
        state = jax.tree.map(lambda x: x[None], jax.jit(start)(key))
        t = tally0((1, episodes))
        act_jit, tally_jit = jax.jit(act), jax.jit(tally)
        every = int(round(2.0 / cfg.ctrl_dt))  # a progress line per 2 s simulated
        print(f"  expert {policy.tier} m/s, {layout} ground"
              f"{', handover' if start_speed > 0 else ''}, plain MuJoCo:", flush=True)
        t0 = time.time()
        for i in range(cfg.max_steps):
            state = sim.step(params, state, act_jit(policy.params, policy.normalizer, state))
            t = tally_jit(t, state)
            if (i + 1) % every == 0:
                print_progress((i + 1) * cfg.ctrl_dt, cfg.episode_length_s, time.time() - t0,
                               first=i + 1 == every)
                t0 = time.time()
        state, t = jax.tree.map(lambda x: x[0], (state, t))

    t, commands, level = jax.device_get((t, state.command[:, 0], state.tile[:, 0]))
    fell, steps, walked = t["fell"], t["steps"], max(float(t["steps"].sum()), 1.0)
    speed = t["speed_sum"] / np.maximum(steps, 1)
    out = {"tier": policy.tier, "layout": layout, "episodes": episodes,
           "start_speed": float(start_speed), "randomize": randomize,
           "command": float(vx) if layout == "flat" else float(np.mean(commands)),
           "mean_speed": float(speed.mean()), "std_speed": float(speed.std()),
           "fall_rate": float(fell.mean()),
           "left_map_rate": float((~fell & (steps < cfg.max_steps)).mean()),
           "knee_in_range": float(t["knee_steps"].sum() / walked),
           "joint_speed_ok": float(t["slow_steps"].sum() / walked),
           "physics": engine_info(engine, env.mj_model)}
    if layout == "train":  # no curriculum and no auto-reset here: each robot stays on its level
        out["terrain_row"] = float(cfg.terrain.tier)  # the Table 2 row it trained on
        levels = range(cfg.terrain.train_levels)
        out["episodes_by_level"] = [int((level == i).sum()) for i in levels]
        out["falls_by_level"] = [int(((level == i) & fell).sum()) for i in levels]
    return out


TARGETS = {"flat_falls": 0.01, "knee_in_range": 0.99, "joint_speed_ok": 0.99, "edges_falls": 0.05}
"""The expert report's targets: falls on flat ground at the tier speed at most 1%, all four knees
inside Table 3's range and every joint within its motor's speed limit on at least 99% of the
steps, falls of the 'edges' robot at most 5% (and the speed: `speed_on_target`)."""


def speed_on_target(tier: float, speed: float) -> bool:
    """Flat-ground speed within 10% of the tier's; for the 3.5 m/s tier, at least 3.0 m/s."""
    return abs(speed - tier) <= 0.1 * tier if tier < TIERS[-1] else speed >= 3.0


def expert_report(path, episodes: int = 256, engine: str = "mjx",
                  workers: Optional[int] = None) -> dict:
    """The report of an expert: 'flat', speed tracking, knee range and joint speeds at the tier
    speed; 'train', falls on its own training terrain from rest; 'handover', the same starts with
    the trunk moving at HANDOVER_SPEED and the command the tier speed; in MJX also 'edges', flat
    ground at the tier speed with every randomised range at its harder end and a push at 5 s
    (the plain-MuJoCo engine has no randomised robots)."""
    run = partial(evaluate_expert, path, episodes, engine=engine, workers=workers)
    flat = run(layout="flat")
    report = {"flat": flat, "train": run(layout="train"),
              "handover": run(layout="train", command=flat["tier"], start_speed=HANDOVER_SPEED)}
    if engine == "mjx":
        report["edges"] = run(layout="flat", randomize="edges")
    return report


def print_expert_report(report: dict, episodes: int) -> None:
    flat, rough, handover = report["flat"], report["train"], report["handover"]
    print(f"expert {flat['tier']} m/s, {episodes} episodes of 10 s, deterministic policy, "
          f"exact observations; {physics_text(flat['physics'])}")
    print(f"  flat ground, command {flat['command']:.2f} m/s: mean forward speed "
          f"{flat['mean_speed']:.3f} +- {flat['std_speed']:.3f} m/s, falls "
          f"{flat['fall_rate']:.3f}")
    print(f"  flat ground: all four knees inside their Table 3 range on "
          f"{flat['knee_in_range']:.1%} of the steps, every joint within its speed limit on "
          f"{flat['joint_speed_ok']:.1%}")
    print(f"  own training terrain (Table 2's {rough['terrain_row']} m/s row, all levels): falls "
          f"{rough['fall_rate']:.3f}, mean speed {rough['mean_speed']:.3f} m/s at mean command "
          f"{rough['command']:.2f}")
    print("  falls by terrain level: " + ", ".join(
        f"{i}: {f}/{n}" for i, (f, n) in enumerate(zip(rough["falls_by_level"],
                                                       rough["episodes_by_level"]))))
    print(f"  own training terrain, handover (trunk starting at {HANDOVER_SPEED} m/s, command "
          f"{flat['tier']} m/s): falls {handover['fall_rate']:.3f}", flush=True)
    if "edges" in report:
        print(f"  flat ground, the 'edges' robot: falls {report['edges']['fall_rate']:.3f}",
              flush=True)


def speed_report(args: Args, out: Optional[Path]) -> None:
    """The report of each of the four experts of --expert-dir (of --expert alone, if given), in
    the engine of --engine, printed; with `out`, also its table with a yes / no per target
    (TARGETS, speed_on_target), printed and written to speed_tracking.md / .json there."""
    reports = []
    paths = [args.expert] if args.expert else [
        Path(args.expert_dir) / f"{s}" / "policy.msgpack" for s in TIERS]
    for path in paths:
        report = expert_report(path, args.expert_episodes, args.engine, args.workers)
        print_expert_report(report, args.expert_episodes)
        reports.append(report)
    if out is None:
        return
    physics = reports[0]["flat"]["physics"]
    yes = lambda ok: "yes" if ok else "no"  # noqa: E731
    levels = " / ".join(str(i) for i in range(len(reports[0]["train"]["falls_by_level"])))
    lines = [f"Speed tracking of the experts: {args.expert_episodes} episodes of 10 s each, "
             f"deterministic policy, exact observations. Physics: {physics_text(physics)}.", "",
             *md_head("Expert", "Flat: commanded (m/s)", "Flat: mean forward speed (m/s)",
                      "within 10%?", "Flat: falls", "<= 1%?", "Flat: knees in range (steps)",
                      ">= 99%?", "Flat: joint speeds within limits (steps)", ">= 99%?",
                      "Edges: falls", "<= 5%?", "Own terrain: Table 2 row (m/s)",
                      "Own terrain: falls", f"falls / episodes on level {levels}",
                      f"Own terrain, handover (starts at {HANDOVER_SPEED} m/s, commanded the tier "
                      "speed): falls")]
    for report in reports:
        flat, rough, handover = report["flat"], report["train"], report["handover"]
        s = flat["tier"]
        if "edges" in report:
            edges = report["edges"]["fall_rate"]
            edge_cells = [f"{edges:.1%}", yes(edges <= TARGETS["edges_falls"])]
        else:
            edge_cells = ["MJX only", "-"]
        by_level = " / ".join(f"{f}/{n}" for f, n in zip(rough["falls_by_level"],
                                                         rough["episodes_by_level"]))
        cells = [f"{s}", f"{s}", f"{flat['mean_speed']:.2f} +- {flat['std_speed']:.2f}",
                 yes(speed_on_target(s, flat["mean_speed"])),
                 f"{flat['fall_rate']:.1%}", yes(flat["fall_rate"] <= TARGETS["flat_falls"]),
                 f"{flat['knee_in_range']:.1%}",
                 yes(flat["knee_in_range"] >= TARGETS["knee_in_range"]),
                 f"{flat['joint_speed_ok']:.1%}",
                 yes(flat["joint_speed_ok"] >= TARGETS["joint_speed_ok"]), *edge_cells,
                 f"{rough['terrain_row']:g}", f"{rough['fall_rate']:.1%}", by_level,
                 f"{handover['fall_rate']:.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Flat: the tier's speed command from the first column of the flat map; knees in "
              "range: the share of the steps walked with all four calf joints inside Table 3's "
              "range; joint speeds: with every joint's speed within its motor's limit. Edges "
              "(MJX only: the plain-MuJoCo engine has one nominal model per map): the same walk "
              "with every randomised range at its harder end (EnvConfig.randomize 'edges': the "
              "lowest ground friction, the heaviest trunk, the weakest motors, the longest "
              "action delay) and one full-strength push at 5 s. Own terrain: the tier's training "
              "map, every level, the tier's random commands, from rest; its ground is the Table 2 "
              "row the expert last trained on (its own tier's, unless --env.terrain-tier). "
              f"Handover: the same starts, but the trunk already moving forward at "
              f"{HANDOVER_SPEED} m/s and the command the tier's speed, as when method 6's "
              "selector slows a running robot down."]
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed_tracking.md").write_text("\n".join(lines) + "\n")
    meta = {"engine": physics, "episodes": args.expert_episodes, "targets": TARGETS,
            "command": command_line(args), "commit": run_lib.git_commit(),
            "machine": run_lib.machine(), "date": datetime.date.today().isoformat()}
    (out / "speed_tracking.json").write_text(json.dumps(
        {"meta": meta, "experts": [{"tier": r["flat"]["tier"], **r} for r in reports]}, indent=1))
    print("\n".join(lines))


# ----------------------------------------------------------------------------------------------
# The crossing report: can slowing down pay?
# ----------------------------------------------------------------------------------------------

CROSSING_EPISODE_S = 20.0
"""Episode of the crossing report (s): the 0.5 m/s expert needs about 15 s for a tile."""
CROSSING_TARGET = {"own_falls": 0.15, "fast_ratio": 3.0}
"""On the 0.5 and 1.5 m/s rows' obstacles and stepping stones, the row's own expert falls on at
most 15% of the tiles it crosses, the 3.5 m/s expert on at least 3 times as many."""


def crossing_counts(trace: dict, fell, size: float, dt: float) -> np.ndarray:
    """[maps, R, 4]: per robot whether it fell before the tile's far edge, whether it crossed it,
    the time from the near edge to the far edge (s, 0 if it did not cross) and whether it fell
    before the near edge. trace: run_rollout's, on the crossing layout (the tile spans x in [size,
    2 size)); fell [maps, R]."""
    x, walking = trace["qpos"][..., 0], walking_steps(trace["alive"])
    near, far = walking & (x >= size), walking & (x >= 2 * size)
    crossed = far.any(axis=0)
    time_s = np.where(crossed, (far.argmax(axis=0) - near.argmax(axis=0)) * dt, 0.0)
    return np.stack([fell & ~crossed, crossed, time_s, fell & ~near.any(axis=0)], axis=-1)


def crossing_report(args: Args, out: Path) -> dict:
    """crossing.md / .json: can slowing down pay with these experts on this ground? Each expert
    crosses one tile of every class (type x Table 2 row: the crossing layout, maps of --seeds,
    tiles at --difficulty), entering as method 6's robots would: the robot starts on the flat
    tile before it, its trunk moving at HANDOVER_SPEED, the 3.5 m/s expert runs it up, and from
    the first 0.4 s decision within reach of the tile (HANDOVER_SPEED x 0.4 s of its near edge)
    the expert under test drives it at its own speed command. Per expert and class: falls before
    the far edge per tile (the handover included), and the time from the near edge to the far
    one. Then the rule bound: the tile-class rules on Table 4's routes (routes.RULES), the
    furthest against the furthest fixed command, paired over (map, noise seed). Both in the
    engine of --engine, one episode per noise seed."""
    t0 = time.time()
    experts, files = load_experts(args.expert_dir, TIERS)
    base = eval_env_config(args.noise_level, args.difficulty)
    cfg = dataclasses.replace(base, episode_length_s=CROSSING_EPISODE_S,
                              terrain=dataclasses.replace(base.terrain, layout="crossing"))
    env, params, terrains = stacked_maps(cfg, args.seeds)
    columns = terrains[0].tile_types.shape[1]
    tested = np.repeat(np.arange(len(TIERS)), columns)  # robot r: expert tested[r], column r % 16
    none = np.full(tested.size, -1)
    plan = Plan(method=tested, route=np.tile(np.arange(columns), len(TIERS)), fixed=none,
                selector=none, expert=none, every=np.ones_like(tested))
    size, reach = cfg.terrain.tile_size, HANDOVER_SPEED * DECISION_STEPS * cfg.ctrl_dt

    def handover(params, state):  # [maps, R]: the fast expert until the tile is within reach
        near = state.data.qpos[..., 0] + reach >= size
        return jnp.where(near, jnp.asarray(tested), TIERS.index(HANDOVER_SPEED))

    mujoco = args.engine == "mujoco"
    sim = MujocoEngine(env, terrains, tested.size, args.workers) if mujoco else None
    physics = engine_info(args.engine, env.mj_model)
    print(f"crossing: {len(TIERS)} experts x {columns} tile classes x {len(args.seeds)} maps, "
          f"noise seeds {', '.join(map(str, args.noise_seeds))}{difficulty_text(args.difficulty)}"
          f"; {physics_text(physics)}", flush=True)
    counts = np.zeros((len(TIERS), columns, 5))  # robots, falls, crossed, time, falls before
    for walk, trace in run_rollout(env, plan, params, experts, {}, args.chunks, args.noise_seeds,
                                   handover, sim, start_speed=HANDOVER_SPEED):
        c = crossing_counts(trace, walk.fell, size, cfg.ctrl_dt)  # [maps, R, 4]
        tiles = np.ones(c.shape[:-1] + (1,))  # one tile per robot and map
        np.add.at(counts, (tested, plan.route), np.concatenate([tiles, c], -1).sum(axis=0))
    classes = [tile_class(*terrain_lib.crossing_class(j)) for j in range(columns)]
    table = {f"{s}": {name: {"tiles": int(n), "falls": int(f), "crossed": int(x),
                             "mean_cross_s": float(t / x) if x else None,
                             "falls_before_the_tile": int(b)}
                      for name, (n, f, x, t, b) in zip(classes, counts[e])}
             for e, s in enumerate(TIERS)}
    hazards = [tile_class(k, r) for r in (0, 1) for k in (terrain_lib.OBSTACLES,
                                                          terrain_lib.STEPPING)]
    # falls / tiles pooled over (expert, class) pairs: each row's own expert, the fast one
    rate = lambda pairs: (sum(table[s][n]["falls"] for s, n in pairs)  # noqa: E731
                          / max(sum(table[s][n]["tiles"] for s, n in pairs), 1))
    own = rate([("0.5", n) for n in hazards[:2]] + [("1.5", n) for n in hazards[2:]])
    fast = rate([(f"{HANDOVER_SPEED}", n) for n in hazards])
    met = own <= CROSSING_TARGET["own_falls"] and fast >= CROSSING_TARGET["fast_ratio"] * own
    print("rule bound on Table 4's routes: ", end="")
    bound = rule_bound(list(run_rules(experts, args.seeds, args.episodes, args.noise_seeds,
                                      noise_level=args.noise_level, difficulty=args.difficulty,
                                      engine=args.engine, workers=args.workers,
                                      chunks=args.chunks)))
    meta = {"what": "falls and time per tile crossed after a handover, per expert and tile class; "
                    "the tile-class rules' bound", "seeds": list(args.seeds),
            "noise_seeds": list(args.noise_seeds), "noise_level": args.noise_level,
            "difficulty": list(args.difficulty), "handover_speed": HANDOVER_SPEED,
            "handover_reach_m": reach, "episode_s": CROSSING_EPISODE_S, "engine": physics,
            "checkpoints": {f"expert {f['speed']}": f["sha256"] for f in files},
            "command": command_line(args), "commit": run_lib.git_commit(),
            "machine": run_lib.machine(), "date": datetime.date.today().isoformat(),
            "wall_time_s": round(time.time() - t0, 1)}
    verdict = {"own_falls": own, "fast_falls": fast, "target": CROSSING_TARGET, "met": bool(met)}
    text = crossing_text(table, classes, verdict, bound, meta)
    out.mkdir(parents=True, exist_ok=True)
    (out / "crossing.md").write_text(text)
    (out / "crossing.json").write_text(json.dumps(
        {"meta": meta, "experts": table, "hazards": verdict, "rule_bound": bound}, indent=1))
    print("\n" + text + f"\nwrote {out}/crossing.md in {time.time() - t0:.0f} s")
    return {"experts": table, "hazards": verdict, "rule_bound": bound}


def crossing_text(table: dict, classes: list, verdict: dict, bound: dict, meta: dict) -> str:
    n = len(meta["seeds"]) * len(meta["noise_seeds"])
    lines = [f"Crossing one tile after a handover: each expert takes over a robot running at "
             f"{meta['handover_speed']} m/s at the last 0.4 s decision before the tile (within "
             f"{meta['handover_reach_m']:.1f} m of it) and crosses it at its own speed; falls "
             f"before the far edge / tiles ({n} per cell: maps x noise seeds, "
             f"{len(meta['seeds'])} x {len(meta['noise_seeds'])}) and the mean time from edge "
             "to edge (s). "
             f"Observation noise {meta['noise_level']:g} x training noise"
             + difficulty_text(meta["difficulty"]) + ". Physics: "
             + physics_text(meta["engine"]) + ".", "",
             *md_head("Tile class", *(f"{s} m/s expert" for s in table))]
    for name in classes:
        cells = []
        for s in table:
            c = table[s][name]
            time_s = "-" if c["mean_cross_s"] is None else f"{c['mean_cross_s']:.1f} s"
            cells.append(f"{c['falls']} / {c['tiles']}, {time_s}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    t = verdict["target"]
    lines += ["", f"On the 0.5 and 1.5 m/s rows' obstacles and stepping stones the row's own "
              f"expert falls on {verdict['own_falls']:.0%} of the tiles (target <= "
              f"{t['own_falls']:.0%}), the 3.5 m/s expert on {verdict['fast_falls']:.0%} (target "
              f">= {t['fast_ratio']:g} x the own expert's): "
              + ("met." if verdict["met"] else "not met."), "",
              "Rule bound (Table 4's routes, the rules of scripts/rule_commands.py, which see "
              "the tile classes): " + bound_text(bound)
              + ("" if bound["verdict"] == "ahead" else " No tile-class rule is ahead; a "
                 "selector, which also sees the robot's state, may still be (Table 4's paired "
                 "leads).")]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------

def command_line(args: Args) -> str:
    """`python evaluate.py` with the flags whose values differ from the defaults."""
    return run_lib.command_line("evaluate.py", args, Args())


def all_methods(args: Args) -> tuple[int, ...]:
    """--methods, then 7, 8, ... for the --variants."""
    return tuple(args.methods) + tuple(range(7, 7 + len(args.variants)))


def evaluate(args: Args) -> dict:
    """Table 4 (and its breakdown and figures) into out_dir(args); returns the per-method
    results."""
    out = out_dir(args)
    t0 = time.time()
    methods = all_methods(args)
    pol = load_policies(methods, args.expert_dir, args.selector_four, args.selector_single,
                        args.selector_dir, args.variants)
    print("Table 4: ", end="")
    per_seed, dist, first = [], [], None
    for run in run_methods(pol, methods, args.noise_seeds, args.difficulty, args.seeds,
                           args.episodes, args.noise_level, args.engine, args.workers,
                           args.chunks):
        per_seed.append(run["results"])
        dist.append(run["dist"])  # [maps, R]
        first = first or run  # Figure 5 shows the first seed's routes
    results = merge_seeds(per_seed, args.noise_seeds)
    plan, trace, fell = first["plan"], first["trace"], first["walk"].fell
    dist = np.stack(dist)  # [seeds, maps, R]
    for m, lead in paired_leads(plan, dist, results).items():
        results[m]["lead"] = lead
    meta = run_meta(pol, methods, first["physics"], first["threads"], t0, args.seeds,
                    args.episodes, args.noise_level, command_line(args))
    meta.update(noise_seeds=list(args.noise_seeds), difficulty=list(args.difficulty))
    # Figure 5's route (and play.py's default): the first noise seed's, by contrast_route's rule
    picked = contrast_route(plan, trace["qpos"][..., 0] - trace["start_x"], trace["command"],
                            trace["alive"], fell)
    if picked is not None:
        meta["figure5_route"] = {"map_seed": args.seeds[picked[0]], "route": picked[1],
                                 "noise_seed": args.noise_seeds[0]}
    out.mkdir(parents=True, exist_ok=True)
    text = write_table(results, out, meta)
    print()
    print(text)
    if args.figures:
        plot_table(results, out / "table4.png", first["physics"])
        caption = figure5(plan, trace, fell, first["terrains"], args.seeds,
                          first["cfg"].ctrl_dt, out / "figure5.png", picked)
        print(f"figure 5: {caption}")
    if args.figures and args.figure4:
        figure4(args, out / "figure4.png")
    if args.track_speed:
        speed_report(args, out)
    print(f"wrote {out}/ in {time.time() - t0:.0f} s")
    return results


def out_dir(args: Args) -> Path:
    """--out, by default results/ (MJX) or results/mujoco/ (plain MuJoCo): the two engines'
    numbers never overwrite each other."""
    if args.out is not None:
        return Path(args.out)
    return Path("results", "mujoco") if args.engine == "mujoco" else Path("results")


def check_args(args: Args) -> None:
    """The checks across flags (EnvError): at least one map and method, the variants' names,
    --chunks and --difficulty."""
    if not args.seeds or not args.noise_seeds or not (args.methods or args.variants):
        raise EnvError("--seeds, --noise-seeds and --methods (or --variants) each need at least "
                       "one value")
    if len(set(args.noise_seeds)) < len(args.noise_seeds):
        raise EnvError(f"--noise-seeds {' '.join(map(str, args.noise_seeds))}: a seed repeats "
                       "(its episodes would count twice)")
    check_variants(args.variants)
    check_chunks(args.chunks)
    check_difficulty(args.difficulty)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    return run_lib.parse_flags(Args, argv, check_args)


def main(args: Args) -> None:
    try:
        if args.crossing:
            crossing_report(args, out_dir(args))
        elif args.expert:
            if not Path(args.expert).is_file():
                raise CheckpointError(f"missing expert {args.expert}")
            speed_report(args, None if args.out is None else Path(args.out))
        else:
            evaluate(args)
    except CHECKPOINT_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main(parse_args())
