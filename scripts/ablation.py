"""The selector ablation: each selector over the four experts (the paper's, method 6, and the
variants of --variants, methods 7, 8, ...) against the fixed 1.5 / 2.5 / 3.5 m/s commands
(methods 2-4), over several noise seeds, at the default and at full difficulty.

    python scripts/ablation.py --variants look fast fall hard all   # -> results/ablation/

Every robot walks Table 4's routes (dual_layer/routes.py, as evaluate.py's): the evaluation maps,
one route per tile of the grid's first column, the experts' training sensor noise, one episode of
10 s per noise seed. For each selector: its lead over the fixed 3.5 m/s command (method 4), with
its standard error over (map, seed) pairs, its falls, whether it meets ABLATION_TARGETS, its
command per terrain type, and the command along one route (commands.png). Outputs in --out:
ablation.md, ablation.json, commands.png; the header and json name the engine and its solver
settings. Like evaluate.py it turns on XLA's deterministic GPU ops, so a run repeats bit for bit.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import dual_layer  # noqa: E402  (imports nothing heavy: it runs before JAX starts)

dual_layer.deterministic_gpu_ops()

import json  # noqa: E402

import numpy as np  # noqa: E402

import terrain as terrain_lib  # noqa: E402
from dual_layer import run as run_lib  # noqa: E402
from dual_layer.run import pyplot  # noqa: E402
from dual_layer.routes import (CHECKPOINT_ERRORS, EXPERT_DIR, SELECTOR_DIR,  # noqa: E402
                               SELECTOR_FOUR, check_chunks, check_variants, command_by_type,
                               command_table, difficulty_text, draw_tiles, last_step,
                               load_policies, md_head, method_description, paired_lead,
                               physics_text, run_meta, run_methods)
from go1_env import EnvError  # noqa: E402
from terrain import TERRAIN_TYPES, TIERS  # noqa: E402

ABLATION_FIXED = (2, 3, 4)
"""The fixed commands the selectors are measured against (1.5 / 2.5 / 3.5 m/s)."""
ABLATION_DIFFICULTIES = {"default": (0.0, 1.0), "full": (1.0, 1.0)}
"""The two settings of --difficulty the ablation runs: the paper's test tiles and every tile at
its Table 2 row's full heights."""
ABLATION_TARGETS = {"default": {"lead_m": 2.0, "se_m": 0.5}, "full": {"lead_m": 3.0,
                                                                       "fall_ratio": 0.5}}
"""What a selector is asked to reach over the fixed 3.5 m/s command: at the default difficulty a
lead of 2 m with a standard error under 0.5 m, at full difficulty a lead of 3 m with at most half
its falls."""


@dataclass(frozen=True)
class Args:
    """The selectors against the fixed commands over noise seeds, at two difficulties."""

    noise_seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the observation noise: one episode of every route per seed and difficulty."""
    variants: tuple[str, ...] = ()
    """The selectors beyond the paper's, methods 7, 8, ...: <selector-dir>/<name>/selector.msgpack
    over the four experts (dual_layer.policy.SELECTOR_VARIANTS names those scripts/train_all.sh
    trains, e.g. --variants look fast fall hard all)."""
    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); 1000 and up, the seeds no training run uses."""
    episodes: int = 7
    """Routes per map: a robot starts on each of the first `episodes` tiles of the grid's first
    column."""
    engine: Literal["mjx", "mujoco"] = "mjx"
    """Physics of every rollout: 'mjx', the experts' training physics (1 solver iteration);
    'mujoco', plain MuJoCo's mj_step with a converged solver, as evaluate.py's --engine."""
    workers: Optional[int] = None
    """Threads that step the plain-MuJoCo engine's robots; None = one per CPU core."""
    expert_dir: str = EXPERT_DIR
    """Folder with <speed>/policy.msgpack for the four experts."""
    selector_four: str = SELECTOR_FOUR
    """The paper's selector over the four experts (method 6)."""
    selector_dir: str = SELECTOR_DIR
    """Folder of the --variants selectors."""
    noise_level: float = 1.0
    """Observation noise, in units of the training noise: 1 = the sensor model every expert
    trained with; 0 = exact observations."""
    chunks: int = 5
    """An episode (25 of the paper's 0.4 s decisions) runs in this many compiled calls, with
    progress between them; must divide 25."""
    out: Optional[str] = None
    """Folder of ablation.md, ablation.json and commands.png (made when they are written); None =
    results/ablation/ for the MJX engine, results/mujoco/ablation/ for the plain-MuJoCo one."""
    figures: bool = True
    """Write commands.png."""

    RANGES: ClassVar[dict] = dict(
        noise_seeds=(0, 2**31 - 1), seeds=(min(terrain_lib.EVAL_SEEDS), 2**31 - 1),
        episodes=(1, 7), workers=(1, 1024), noise_level=(0.0, 10.0), chunks=(1, 25))


def plot_commands(routes: dict, terrain: terrain_lib.Terrain, route: int, seed: int,
                  path: Path) -> None:
    """commands.png: the commanded speed along one route under each selector in `routes`
    ({label: {"x", "command", "end", "fell"}}), over its tiles coloured by type."""
    plt = pyplot()
    fig, axes = plt.subplots(len(routes), 1, figsize=(11, 2.6 * len(routes) + 0.6), dpi=110,
                             sharex=True, squeeze=False)
    far = max(r["x"][r["end"]] for r in routes.values()) + 0.5
    x0 = float(routes[next(iter(routes))]["x0"])
    for ax, (label, r) in zip(axes[:, 0], routes.items()):
        draw_tiles(ax, terrain, route, x0, far, 3.9)
        for edge in np.arange(terrain.tile_types.shape[0] + 1) * terrain.tile_size - x0:
            if 0 < edge < far:
                ax.axvline(edge, color="0.5", lw=0.6)
        n = r["end"] + 1
        ax.step(r["x"][:n], r["command"][:n], where="post", color="k", lw=1.4)
        if r["fell"]:
            ax.plot(r["x"][r["end"]], r["command"][r["end"]], "x", color="tab:red", ms=10, mew=2,
                    label="fall")
            ax.legend(fontsize=8, loc="lower right")
        ax.set(ylim=(0, 4.5), yticks=TIERS, ylabel="command (m/s)")
        ax.set_title(f"{label}: {r['x'][r['end']]:.1f} m" + (", fell" if r["fell"] else ""),
                     fontsize=10, loc="left")
        ax.grid(axis="y", alpha=0.3)
    axes[-1, 0].set(xlim=(0, far), xlabel="distance walked along the route (m)")
    fig.suptitle(f"Commanded speed along map {seed}'s route {route}, every tile at full "
                 "difficulty; shading: the tile's terrain type", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def ablation(args: Args) -> dict:
    """The selectors (method 6 and the --variants) against the fixed commands over
    --noise-seeds at the default and at full difficulty: <out>/ablation.md, .json and
    commands.png. Returns the json's content."""
    out = out_dir(args)
    t0 = time.time()
    selectors = (6,) + tuple(range(7, 7 + len(args.variants)))
    methods = ABLATION_FIXED + selectors
    pol = load_policies(methods, args.expert_dir, selector_four=args.selector_four,
                        selector_dir=args.selector_dir, variants=args.variants)
    label = {m: "the paper's" if m == 6 else f"'{args.variants[m - 7]}'" for m in selectors}
    found, physics, threads, shown = {}, None, None, None
    for setting, difficulty in ABLATION_DIFFICULTIES.items():
        dist = {m: [] for m in methods}
        falls = {m: [] for m in methods}
        commands = {m: np.zeros((len(TERRAIN_TYPES), len(TIERS)), np.int64) for m in selectors}
        print(f"ablation, {setting} difficulty: ", end="")
        for run in run_methods(pol, methods, args.noise_seeds, difficulty, args.seeds,
                               args.episodes, args.noise_level, args.engine, args.workers,
                               args.chunks):
            plan, trace, fell = run["plan"], run["trace"], run["walk"].fell
            physics, threads = run["physics"], run["threads"]
            for m in methods:
                cols = plan.method == m
                dist[m].append(run["dist"][:, cols])
                falls[m].append(int(fell[:, cols].sum()))
            counts = command_by_type(plan, selectors, run["terrains"], trace["qpos"][..., :2],
                                     trace["command"], trace["alive"])
            for m in selectors:
                commands[m] += counts[m]
            if setting == "full" and shown is None:  # the plot's routes: the first seed's
                x = trace["qpos"][..., 0] - trace["start_x"]
                shown = {"plan": plan, "x": x, "command": trace["command"],
                         "end": last_step(trace["alive"]), "fell": fell, "start_x":
                         trace["start_x"], "terrains": run["terrains"], "dist": run["dist"]}
        rows = {}
        for m in methods:
            d = np.stack(dist[m])  # [seeds, maps, routes]
            row = {"method": m, "description": method_description(m, args.variants),
                   "mean_m": float(d.mean()), "falls_per_seed": float(np.mean(falls[m])),
                   "falls": falls[m]}
            if m in selectors:
                lead, se, pairs = paired_lead(d, np.stack(dist[4]))
                ratio = np.mean(falls[m]) / max(np.mean(falls[4]), 1e-9)
                t = ABLATION_TARGETS[setting]
                met = lead >= t["lead_m"] and (se < t["se_m"] if "se_m" in t
                                               else ratio <= t["fall_ratio"])
                row.update(lead_m=lead, lead_se_m=se, pairs=pairs, fall_ratio=float(ratio),
                           target_met=bool(met),
                           command_by_type={TERRAIN_TYPES[k]: commands[m][k].tolist()
                                            for k in range(len(TERRAIN_TYPES))})
            rows[m] = row
        found[setting] = {"difficulty": list(difficulty), "methods": rows}

    best = max(selectors, key=lambda m: found["full"]["methods"][m]["lead_m"])
    meta = run_meta(pol, methods, physics, threads, t0, args.seeds, args.episodes,
                    args.noise_level, run_lib.command_line("scripts/ablation.py", args, Args()))
    meta.update(noise_seeds=list(args.noise_seeds), best_selector=best)
    out.mkdir(parents=True, exist_ok=True)
    text = ablation_text(found, meta, label, best)
    (out / "ablation.md").write_text(text)
    (out / "ablation.json").write_text(json.dumps({"meta": meta, "settings": found}, indent=1))
    if args.figures:
        # the route where the best selector gains most over the paper's (over the fixed 3.5 m/s
        # command, if the paper's is the best), among those where it commands a slower speed
        plan = shown["plan"]
        r6, rb = (np.flatnonzero(plan.method == m) for m in (6 if best != 6 else 4, best))
        gain = shown["dist"][:, rb] - shown["dist"][:, r6]  # [maps, routes]
        steps = np.arange(shown["command"].shape[0])[:, None, None]
        walked = steps <= shown["end"][None, :, rb]
        slower = ((shown["command"][:, :, rb] < TIERS[-1] - 1e-3) & walked).any(axis=0)
        gain = np.where(slower, gain, gain - 1e3) if slower.any() else gain
        k, r = np.unravel_index(np.argmax(gain), gain.shape)
        routes = {}
        for m in dict.fromkeys((6, best)):
            robot = int(np.flatnonzero((plan.method == m) & (plan.route == plan.route[r6][r]))[0])
            routes[f"{label[m]} selector"] = {
                "x": shown["x"][:, k, robot], "command": shown["command"][:, k, robot],
                "end": int(shown["end"][k, robot]), "fell": bool(shown["fell"][k, robot]),
                "x0": shown["start_x"][k, robot]}
        plot_commands(routes, shown["terrains"][k], int(plan.route[r6][r]), args.seeds[k],
                      out / "commands.png")
    print()
    print(text)
    print(f"wrote {out}/ in {time.time() - t0:.0f} s")
    return {"meta": meta, "settings": found}


def ablation_text(found: dict, meta: dict, label: dict, best: int) -> str:
    seeds = meta["noise_seeds"]
    lines = [f"Selector ablation: distance walked forward in 10 s on {meta['maps']} evaluation "
             f"maps x {meta['routes_per_map']} routes, observation noise {meta['noise_level']:g} "
             f"x training noise, noise seeds {', '.join(map(str, seeds))}. Lead: over the fixed "
             "3.5 m/s command (method 4), mean +- standard error over the "
             f"{meta['maps'] * len(seeds)} (map, seed) pairs. Physics: "
             + physics_text(meta["engine"]) + "."]
    for setting, res in found.items():
        t = ABLATION_TARGETS[setting]
        want = (f"lead >= {t['lead_m']:g} m, SE < {t['se_m']:g} m" if "se_m" in t
                else f"lead >= {t['lead_m']:g} m, falls <= {t['fall_ratio']:g} x method 4's")
        lines += ["", f"**{setting.capitalize()} difficulty**" + difficulty_text(res["difficulty"])
                  + ".", "", *md_head("Method", "Control", "Distance (m)", "Lead (m)",
                                      "Falls per seed", f"Target ({want})")]
        for m, r in res["methods"].items():
            if "lead_m" in r:
                lead = f"{r['lead_m']:+.2f} +- {r['lead_se_m']:.2f}"
                target = "yes" if r["target_met"] else "no"
                control = f"{label[m]} selector"
            else:
                lead, target, control = "-", "-", f"fixed {TIERS[m - 1]} m/s"
            lines.append(f"| {m} | {control} | {r['mean_m']:.1f} | {lead} | "
                         f"{r['falls_per_seed']:.1f} / {meta['maps'] * meta['routes_per_map']} | "
                         f"{target} |")
    lines += ["", f"Best at full difficulty: {label[best]} selector.", "",
              "Commanded speed per terrain type at full difficulty: share of walking time at "
              "each command, over all seeds (the tile under the trunk; commands.png shows one "
              "route)."]
    for m, r in found["full"]["methods"].items():
        if "command_by_type" in r:
            counts = np.array([r["command_by_type"][name] for name in TERRAIN_TYPES])
            lines += ["", f"{label[m]} selector:", "",
                      *md_head("Terrain type", *(f"{s} m/s" for s in TIERS),
                               "Mean command (m/s)"), *command_table(counts)]
    if meta["variants"]:
        lines += ["", "Variants trained by: " + "; ".join(
            f"'{n}': `{meta['selectors_trained_by'][n]}`" for n in meta["variants"]) + "."]
    lines += ["", f"Command: `{meta['command']}`; commit {meta['commit']}; {meta['device']}; "
              f"{meta['date']}; {meta['wall_time_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def out_dir(args: Args) -> Path:
    """--out, by default results/ablation/ (MJX) or results/mujoco/ablation/ (plain MuJoCo)."""
    if args.out is not None:
        return Path(args.out)
    return Path("results", "mujoco", "ablation") if args.engine == "mujoco" else \
        Path("results", "ablation")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range check and those across flags (at least one map and noise
    seed, the variants' names, --chunks); a bad flag prints one line `error: ...` to stderr and
    exits 2, before any work or file."""
    def check(args: Args) -> None:
        if not args.seeds or not args.noise_seeds:
            raise EnvError("--seeds and --noise-seeds each need at least one value")
        check_chunks(args.chunks)
        check_variants(args.variants)

    return run_lib.parse_flags(Args, argv, check)


def main(args: Args) -> None:
    try:
        ablation(args)
    except CHECKPOINT_ERRORS as e:  # one line on stderr, exit 1
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main(parse_args())
