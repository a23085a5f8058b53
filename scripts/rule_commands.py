"""Diagnostic: how far would the four experts walk if the speed command came from a rule that
knows the tile class, instead of from the DDQN selector?

Each rule (dual_layer.routes.RULES) maps a tile class - the flat border, or a tile's type and the
Table 2 row its parameters came from (the 0.5 m/s row: the steepest pyramids, the smallest stones
and the widest, deepest gaps) - to a tier. Every 0.4 s (the selector's decision interval) a robot
looks up the tile class under it and `--ahead` metres in front of it and takes the slower of the
two tiers; the matching expert drives it, as in method 6 (one rule keeps the 2.5 m/s expert at
every command instead, as method 5 does). The rules see the map's tile classes, which the selector
does not, so they bound what a selector that slows down on certain terrain could gain with these
experts. Same maps, routes, noise, rollout and distance measure as `evaluate.py`
(`dual_layer.routes.run_rules`); each rule's lead over the fixed 3.5 m/s command is paired over
(map, noise seed).
`python evaluate.py --crossing` prints the best rule's line beside its crossing table.

    python scripts/rule_commands.py                 # the 10 evaluation maps, 7 routes each
    python scripts/rule_commands.py --out results/rules   # also rule_commands.md / .json there
    python scripts/rule_commands.py --seeds 1000 --routes 1 --noise-seeds 0
    python scripts/rule_commands.py --difficulty 1 1 --ahead 1.5   # every tile at full height
"""

from __future__ import annotations

import datetime
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import terrain as terrain_lib  # noqa: E402
from dual_layer import routes  # noqa: E402
from dual_layer import run as run_lib  # noqa: E402
from dual_layer.policy import load_experts  # noqa: E402
from dual_layer.routes import RULES  # noqa: E402
from go1_env import EnvError  # noqa: E402
from terrain import TIERS  # noqa: E402

FAST = next(iter(RULES))  # 3.5 m/s everywhere: method 4's commands and experts


@dataclass(frozen=True)
class Args:
    """Drive the four experts with tile-class speed rules on evaluate.py's maps and routes."""

    seeds: tuple[int, ...] = terrain_lib.EVAL_SEEDS
    """Evaluation map seeds (7x7 mixed layout); 1000 and up, the seeds no training run uses."""
    routes: int = 7
    """Routes per map (tiles of the grid's first column)."""
    noise_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of the observation noise, one episode of every route per seed, as evaluate.py's."""
    ahead: float = 0.5
    """How far ahead of the robot (m) the rule also looks at the tile type."""
    noise_level: float = 1.0
    """Observation noise in units of the training noise, as in evaluate.py."""
    difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the tiles' difficulty, as evaluate.py's --difficulty: (0, 1) the paper's test
    tiles, (1, 1) every tile at its Table 2 row's full heights."""
    expert_dir: str = "assets/experts"
    """Folder with <speed>/policy.msgpack for the four experts."""
    out: Optional[str] = None
    """Folder to write rule_commands.md and rule_commands.json into (the table, and the rules'
    statistics with the command, commit, machine and date); None = print only."""

    RANGES: ClassVar[dict] = dict(seeds=(min(terrain_lib.EVAL_SEEDS), 2**31 - 1), routes=(1, 7),
                                  noise_seeds=(0, 2**31 - 1), ahead=(0.0, 8.0),
                                  noise_level=(0.0, 10.0), difficulty=(0.0, 1.0))


def run(args: Args) -> dict:
    """Every rule's distance (mean over maps, routes and noise seeds), falls and lead over the
    fixed 3.5 m/s command (paired over (map, noise seed)); prints the table (and with --out
    writes it) and returns the rules' statistics."""
    experts, files = load_experts(args.expert_dir, TIERS)
    t = time.time()
    runs = list(routes.run_rules(experts, args.seeds, args.routes, args.noise_seeds, args.ahead,
                                 args.noise_level, args.difficulty))
    bound = routes.rule_bound(runs)
    out = bound["rules"]
    print(f"done in {time.time() - t:.0f} s\n")
    lines = [f"| rule (looks {args.ahead} m ahead) | distance (m) | lead over {FAST} (m, paired "
             f"over {out[FAST]['pairs']} (map, noise seed) pairs) | falls |", "|---|---|---|---|"]
    for name, r in out.items():
        lines.append(f"| {name} | {r['mean_m']:.1f} +- {r['std_over_maps_m']:.1f} | "
                     f"{r['lead_m']:+.2f} +- {r['lead_se_m']:.2f} | {r['falls']} / {r['routes']} |")
    verdict = "Bound: " + routes.bound_text(bound)
    print("\n".join(lines) + "\n\n" + verdict)
    if args.out is not None:
        meta = {"what": "tile-class speed rules driving the four experts on Table 4's routes",
                "seeds": list(args.seeds), "routes_per_map": args.routes,
                "noise_seeds": list(args.noise_seeds), "ahead_m": args.ahead,
                "noise_level": args.noise_level, "difficulty": list(args.difficulty),
                "checkpoints": {f"expert {f['speed']}": f["sha256"] for f in files},
                "command": run_lib.command_line("scripts/rule_commands.py", args, Args()),
                "commit": run_lib.git_commit(), "machine": run_lib.machine(),
                "date": datetime.date.today().isoformat(),
                "wall_time_s": round(time.time() - t, 1)}
        folder = Path(args.out)
        folder.mkdir(parents=True, exist_ok=True)
        head = (f"Speed rules that see the tile classes, on Table 4's routes ({len(args.seeds)} "
                f"maps x {args.routes} routes x {len(args.noise_seeds)} noise seeds"
                f"{routes.difficulty_text(args.difficulty)}); each rule's tier per tile class: "
                "dual_layer.routes.RULES.")
        (folder / "rule_commands.md").write_text(head + "\n\n" + "\n".join(lines) + "\n\n"
                                                 + verdict + "\n")
        (folder / "rule_commands.json").write_text(json.dumps(
            {"meta": meta, "rules": {n: {**out[n], "speed_m_s": {
                c: TIERS[i] for c, i in routes.RULES[n].items()}} for n in out},
             "bound": {k: v for k, v in bound.items() if k != "rules"}}, indent=1))
        print(f"wrote {folder}/rule_commands.md")
    return out


def check_args(args: Args) -> None:
    if not args.seeds or not args.noise_seeds:
        raise EnvError("--seeds and --noise-seeds each need at least one value")
    routes.check_difficulty(args.difficulty)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range check; a bad flag prints one line `error: ...` to stderr
    and exits 2 (tyro's own code), before any work."""
    return run_lib.parse_flags(Args, argv, check_args)


def main(args: Args) -> None:
    try:
        run(args)
    except routes.CHECKPOINT_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main(parse_args())
