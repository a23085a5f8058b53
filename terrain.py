"""Seeded height maps of the paper's terrains, their MuJoCo heightfield, and a JAX height lookup.

    python terrain.py --layout eval --seed 0          # writes terrain_eval_seed0.png

The paper (Zhang et al. 2024, Appl. Sci. 14(19):8697, §2.7 and §3) trains each speed expert on four
terrain types parameterised by its row of Table 2 and evaluates on a 7x7 grid of 8x8 m tiles with
the types in proportions 2:3:2:3 (concave slope : convex slope : cuboid obstacles : stepping stones).
Our reading of Table 2 (argued in docs/implementation.md):
  - "terrain slope" is the rise over run of the pyramid faces;
  - "platform size" is the flat square at the pyramid's top (convex) or bottom (concave) and the
    flat square around each spawn point on the other types;
  - "obstacles quantity / size" is the number of cuboids on a tile and the range of their
    footprint sides;
  - "step size / step gap" is the side of the square stepping stones and the width of the gaps.
The paper gives neither obstacle heights nor gap depths; the two extra columns of `TABLE2` are our
choice (docs/implementation.md, "Terrain"): hard rows for the slow tiers, gentle rows for the fast ones.

Heights live on a vertex grid of `horizontal_scale` metres; MuJoCo's heightfield joins the vertices
with two triangles per cell, and `height_at` interpolates on the same triangles, so the height scan
sees exactly the surface the feet stand on (`mjx.ray` does not see heightfields).
Everything here is numpy and deterministic in the seed, except `height_at`, which is JAX.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from typing import ClassVar, Literal, Optional, Sequence

import jax.numpy as jnp
import mujoco
import numpy as np

TIERS = (0.5, 1.5, 2.5, 3.5)
"""The four speed tiers (m/s): the experts' speeds and the selector's actions."""

TERRAIN_TYPES = ("flat", "concave", "convex", "obstacles", "stepping")
FLAT, CONCAVE, CONVEX, OBSTACLES, STEPPING = range(len(TERRAIN_TYPES))
PAPER_TYPES = (CONCAVE, CONVEX, OBSTACLES, STEPPING)
PAPER_PROPORTIONS = (2, 3, 2, 3)
"""Types of the paper's Figure 3 and their proportions (concave : convex : obstacles : stepping)."""

EVAL_SEEDS = tuple(range(1000, 1010))
"""Terrain seeds reserved for evaluate.py; every training seed must lie outside this set."""

# The heightfield's vertical frame is fixed, so that every map has the same static MJX model
# metadata and a jitted function compiled for one seed runs on any other seed unchanged.
Z_MIN, Z_RANGE, HFIELD_BASE = -2.0, 4.0, 1.0  # m


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bound(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def parse_cli(cls, argv: Optional[Sequence[str]] = None, **kwargs):
    """tyro.cli(cls, args=argv, **kwargs), with tyro's own refusals (an unknown flag, a value
    outside a flag's choices or of the wrong type) as one `error: ...` line on stderr and exit 2,
    as every script's range checks refuse: tyro draws a box of several lines, of which the first
    (the title) and everything from the first rule on are left out. --help still exits 0."""
    import contextlib
    import io

    import tyro

    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            return tyro.cli(cls, args=argv, **kwargs)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        # the box's frame drawn in Unicode, in ASCII, or (no terminal) as bare rules
        lines = [line.strip("│╭╮╰╯|+ ") for line in box.getvalue().splitlines()[1:]]
        rule = [bool(line) and set(line) <= {"─", "-"} for line in lines]
        first = next((i for i, r in enumerate(rule) if not r), len(lines))
        text = lines[first:next((i for i in range(first, len(lines)) if rule[i]), len(lines))]
        print(f"error: {' '.join(t for t in text if t) or 'invalid command line (see --help)'}",
              file=sys.stderr)
        raise SystemExit(2)


def range_violation(obj, prefix: str = "--") -> Optional[str]:
    """The first numeric field of a config dataclass (or of a dataclass nested in it) outside the
    inclusive range its class declares in `RANGES`, as one line naming the command-line flag
    (`--env.kp -1.0 must lie in [0, 1000]`); None if every value is valid. NaN never is, and a
    numeric field without a declared range is reported too, so that no flag goes unchecked."""
    ranges = getattr(type(obj), "RANGES", {})
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        flag = prefix + f.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            message = range_violation(value, flag + ".")
            if message:
                return message
            continue
        items = value if isinstance(value, tuple) else (value,)
        if not items or not all(_is_number(v) for v in items):
            continue
        if f.name not in ranges:
            return f"{flag} has no valid range ({type(obj).__name__}.RANGES lacks it)"
        lo, hi = ranges[f.name]
        if not all(math.isfinite(v) and lo <= v <= hi for v in items):
            shown = tuple(value) if isinstance(value, tuple) else value
            return f"{flag} {shown} must lie in [{_bound(lo)}, {_bound(hi)}]"
    return None


class TerrainError(Exception):
    """Bad terrain input; the message is one line that names the valid values.

    Not a ValueError: tyro reformats those into a multi-line box, the scripts print ours on one line."""


@dataclass(frozen=True)
class TierRow:
    """One row of the paper's Table 2, plus the two heights the paper leaves out (ours)."""

    speed: float
    """Tier speed (m/s)."""
    command_range: tuple[float, float]
    """"Random speed command": range of the forward-speed command during training (m/s)."""
    slope: float
    """Rise over run of the pyramid faces (m/m)."""
    platform: float
    """Side of the flat square at the pyramid top/bottom and around each spawn point (m)."""
    obstacle_count: int
    """Number of cuboids on an obstacle tile."""
    obstacle_size: tuple[float, float]
    """Range of each cuboid footprint side (m)."""
    step_size: float
    """Side of a square stepping stone (m)."""
    step_gap: float
    """Width of the gaps between stepping stones (m)."""
    obstacle_height: float
    """Ours: tallest cuboid (m); each cuboid is U(0.5, 1) times this."""
    gap_depth: float
    """Ours: depth of the gaps between stepping stones (m)."""


TABLE2 = {
    0.5: TierRow(0.5, (-1.0, 1.0), 0.39, 1.0, 20, (0.5, 1.0), 0.30, 0.2, 0.15, 0.25),
    1.5: TierRow(1.5, (-1.0, 2.0), 0.30, 1.0, 20, (0.3, 0.8), 0.56, 0.1, 0.12, 0.20),
    2.5: TierRow(2.5, (-1.0, 3.0), 0.15, 1.0, 20, (0.2, 0.5), 1.00, 0.1, 0.08, 0.15),
    3.5: TierRow(3.5, (-1.0, 3.5), 0.02, 1.0, 10, (0.1, 0.2), 2.00, 0.1, 0.05, 0.10),
}


def tier_row(speed: float) -> TierRow:
    """Table 2's row for a tier speed; a one-line error for anything else."""
    for tier in TIERS:
        if abs(float(speed) - tier) < 1e-6:
            return TABLE2[tier]
    raise TerrainError(f"unknown speed tier {speed}: the tiers are {', '.join(map(str, TIERS))} m/s")


def tier_index(speed: float) -> int:
    return TIERS.index(tier_row(speed).speed)


@dataclass(frozen=True)
class TerrainConfig:
    """Which map to build. Sizes in metres."""

    layout: Literal["train", "eval", "flat", "crossing"] = "eval"
    """train: one tier's Table 2 row on a difficulty curriculum (rows of tiles along x get harder);
    eval: the paper's 7x7 mixed grid, each tile's parameters drawn from a random tier's row;
    flat: the eval grid's size, all flat (speed tracking); crossing: one tile of each tile class
    (the paper's four types x the four Table 2 rows, `crossing_class`) in a column of its own,
    between a flat tile before it and one after it along x, at eval's difficulties
    (evaluate.py --crossing)."""
    tier: float = 2.5
    """Speed tier whose Table 2 row builds the train layout (m/s); unused by eval and flat."""
    seed: int = 0
    """Seed of the map; the same seed gives byte-identical heights."""
    tile_size: float = 8.0
    """Side of a square tile (m)."""
    horizontal_scale: float = 0.1
    """Spacing of the height vertices (m); at most 0.1."""
    border: float = 6.0
    """Flat margin around the tile grid (m)."""
    eval_tiles: tuple[int, int] = (7, 7)
    """Tiles along (x, y) of the eval and flat layouts."""
    eval_difficulty: tuple[float, float] = (0.0, 1.0)
    """Range of the eval tiles' difficulty, drawn uniformly per tile. (0, 1), the default, spans the
    experts' training curricula: the paper samples its test tiles from "the parameters used in
    training" (§3). (1, 1) builds every tile at its row's full heights and slopes, a harder map.
    Types and tiers do not depend on it: the same seed gives the same tiles."""
    train_levels: int = 5
    """Difficulty levels of the train layout (tiles along x); level l has difficulty l/(levels-1)."""
    train_columns: int = 10
    """Tiles along y of the train layout, typed in the 2:3:2:3 proportions."""

    RANGES: ClassVar[dict] = dict(
        tier=(0.5, 3.5), seed=(0, 2**31 - 1), tile_size=(2.0, 40.0), horizontal_scale=(0.02, 0.1),
        border=(2.0, 40.0), eval_tiles=(1, 20), eval_difficulty=(0.0, 1.0), train_levels=(2, 20),
        train_columns=(1, 40))

    def __post_init__(self):
        if range_violation(self) is not None:
            return  # refused by the caller's range check, with the flag's name
        tier_row(self.tier)
        px = self.tile_size / self.horizontal_scale
        if abs(px - round(px)) > 1e-6 or round(px) < 20:
            raise TerrainError(f"tile_size {self.tile_size} m must be a whole number (>= 20) of "
                               f"horizontal_scale {self.horizontal_scale} m")
        lo, hi = self.eval_difficulty
        if lo > hi:
            raise TerrainError(f"eval_difficulty {tuple(self.eval_difficulty)}: low must not exceed high")
        if self.tile_size < 2 * max(r.platform for r in TABLE2.values()):
            raise TerrainError(f"tile_size {self.tile_size} m does not fit the {TABLE2[0.5].platform} m "
                               "spawn platform twice")

    @property
    def tiles(self) -> tuple[int, int]:
        """Number of tiles along (x, y)."""
        if self.layout == "train":
            return (self.train_levels, self.train_columns)
        if self.layout == "crossing":
            return (3, len(PAPER_TYPES) * len(TIERS))
        return tuple(self.eval_tiles)


@dataclass(frozen=True)
class Terrain:
    """A height map and its tiles. heights[i, j] is the terrain height at origin + (i, j) * scale."""

    heights: np.ndarray  # [nx, ny] float32, metres
    origin: tuple[float, float]  # world (x, y) of heights[0, 0]
    scale: float  # vertex spacing (m)
    tile_size: float
    tile_types: np.ndarray  # [tx, ty] int, index into TERRAIN_TYPES
    tile_tiers: np.ndarray  # [tx, ty] int, index into TIERS: the Table 2 row the tile was built from
    tile_difficulty: np.ndarray  # [tx, ty] float in [0, 1]: scale of the row's heights and slopes
    tile_centers: np.ndarray  # [tx, ty, 2] world (x, y) of each tile's spawn point
    obstacle_counts: np.ndarray  # [tx, ty] int, cuboids actually placed (0 on other types)
    config: TerrainConfig

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the whole map, border included."""
        nx, ny = self.heights.shape
        return (self.origin[0], self.origin[0] + (nx - 1) * self.scale,
                self.origin[1], self.origin[1] + (ny - 1) * self.scale)


# ----------------------------------------------------------------------------------------------
# One tile. Each function returns an [n, n] array of vertex heights for local vertex coordinates
# u_k = k * scale, k = 0..n-1, with the spawn point at the tile centre (n/2 * scale).
# ----------------------------------------------------------------------------------------------

def _chebyshev_from_centre(n: int, scale: float) -> np.ndarray:
    u = (np.arange(n) - n / 2) * scale
    return np.maximum(np.abs(u)[:, None], np.abs(u)[None, :])


def _pyramid(n: int, scale: float, slope: float, platform: float, sign: float) -> np.ndarray:
    """Square pyramid, 0 at the tile edge; sign +1 a hill (convex), -1 a pit (concave)."""
    half = n * scale / 2
    d = np.maximum(_chebyshev_from_centre(n, scale), platform / 2)
    return sign * slope * (half - d)


def _platform_mask(n: int, scale: float, platform: float) -> np.ndarray:
    return _chebyshev_from_centre(n, scale) <= platform / 2 + 1e-9


def _obstacles(n: int, scale: float, row: TierRow, difficulty: float,
               rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Up to `obstacle_count` raised cuboids that overlap neither each other nor the spawn platform."""
    h = np.zeros((n, n))
    taken = _platform_mask(n, scale, row.platform + 2 * scale)  # keep a vertex of flat around it
    lo, hi = (max(1, int(round(s / scale))) for s in row.obstacle_size)
    placed = 0
    for _ in range(row.obstacle_count):
        for _attempt in range(200):
            wx, wy = rng.integers(lo, hi + 1, size=2)
            x0, y0 = rng.integers(1, n - wx), rng.integers(1, n - wy)
            # one vertex of flat ground around each cuboid so that cuboids stay separate
            if taken[x0 - 1:x0 + wx + 1, y0 - 1:y0 + wy + 1].any():
                continue
            height = difficulty * row.obstacle_height * rng.uniform(0.5, 1.0)
            h[x0:x0 + wx, y0:y0 + wy] = height
            taken[x0:x0 + wx, y0:y0 + wy] = True
            placed += 1
            break
    return h, placed


def _stepping(n: int, scale: float, row: TierRow, difficulty: float,
              rng: np.random.Generator) -> np.ndarray:
    """Square stones at height 0 separated by gaps `gap_depth` deep, on a randomly offset grid."""
    stone = max(1, int(round(row.step_size / scale)))
    gap = max(1, int(round(row.step_gap / scale)))
    pitch = stone + gap
    off = rng.integers(0, pitch, size=2)
    on_x = (np.arange(n) - off[0]) % pitch < stone
    on_y = (np.arange(n) - off[1]) % pitch < stone
    h = np.where(on_x[:, None] & on_y[None, :], 0.0, -difficulty * row.gap_depth)
    h[_platform_mask(n, scale, row.platform)] = 0.0
    return h


def make_tile(kind: int, row: TierRow, difficulty: float, n: int, scale: float,
              rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Heights [n, n] of one tile and the number of cuboids placed on it."""
    if kind == FLAT:
        return np.zeros((n, n)), 0
    if kind == CONCAVE:
        return _pyramid(n, scale, difficulty * row.slope, row.platform, -1.0), 0
    if kind == CONVEX:
        return _pyramid(n, scale, difficulty * row.slope, row.platform, +1.0), 0
    if kind == OBSTACLES:
        return _obstacles(n, scale, row, difficulty, rng)
    if kind == STEPPING:
        return _stepping(n, scale, row, difficulty, rng), 0
    raise TerrainError(f"unknown terrain type {kind}: the types are {', '.join(TERRAIN_TYPES)}")


# ----------------------------------------------------------------------------------------------
# Layouts
# ----------------------------------------------------------------------------------------------

def proportion_counts(n: int, proportions=PAPER_PROPORTIONS) -> np.ndarray:
    """Split n tiles in the given proportions by largest remainder (49 tiles -> 10, 15, 10, 14)."""
    p = np.asarray(proportions, dtype=float)
    exact = n * p / p.sum()
    counts = np.floor(exact).astype(int)
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[: n - counts.sum()]] += 1
    return counts


def crossing_class(column: int) -> tuple[int, int]:
    """(type, tier index) of the crossing layout's middle tile in `column`: the rows of Table 2
    from the hardest (0.5 m/s), each with the paper's four types in turn."""
    return PAPER_TYPES[column % len(PAPER_TYPES)], column // len(PAPER_TYPES)


def _tile_plan(cfg: TerrainConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Type, tier index and difficulty of every tile."""
    tx, ty = cfg.tiles
    rng = np.random.default_rng([cfg.seed, 0])
    if cfg.layout == "flat":
        return (np.full((tx, ty), FLAT), np.full((tx, ty), TIERS.index(3.5)), np.zeros((tx, ty)))
    if cfg.layout == "eval":
        kinds = np.repeat(PAPER_TYPES, proportion_counts(tx * ty))
        kinds = rng.permutation(kinds).reshape(tx, ty)
        tiers = rng.integers(0, len(TIERS), size=(tx, ty))
        lo, hi = cfg.eval_difficulty
        # a stream of its own, so that the difficulty range leaves types and tiers unchanged
        difficulty = np.random.default_rng([cfg.seed, 2]).uniform(lo, hi, size=(tx, ty))
        return kinds, tiers, difficulty
    if cfg.layout == "crossing":  # column j: tile class j between two flat tiles
        kinds, tiers = np.full((tx, ty), FLAT), np.full((tx, ty), TIERS.index(3.5))
        kinds[1], tiers[1] = zip(*(crossing_class(j) for j in range(ty)))
        difficulty = np.zeros((tx, ty))
        lo, hi = cfg.eval_difficulty
        difficulty[1] = np.random.default_rng([cfg.seed, 2]).uniform(lo, hi, size=ty)
        return kinds, tiers, difficulty
    # train: every tile uses the tier's row; difficulty grows along x, types repeat along y
    kinds = np.repeat(PAPER_TYPES, proportion_counts(ty))[None, :].repeat(tx, axis=0)
    tiers = np.full((tx, ty), tier_index(cfg.tier))
    difficulty = np.linspace(0.0, 1.0, tx)[:, None].repeat(ty, axis=1)
    return kinds, tiers, difficulty


def make_terrain(cfg: TerrainConfig) -> Terrain:
    """Build the map of a config; pure in (cfg), byte-identical for the same seed."""
    message = range_violation(cfg, prefix="terrain.")
    if message:
        raise TerrainError(message)
    kinds, tiers, difficulty = _tile_plan(cfg)
    tx, ty = kinds.shape
    scale = cfg.horizontal_scale
    n = int(round(cfg.tile_size / scale))
    b = int(round(cfg.border / scale))
    heights = np.zeros((tx * n + 2 * b + 1, ty * n + 2 * b + 1))
    counts = np.zeros((tx, ty), dtype=np.int32)
    for i in range(tx):
        for j in range(ty):
            rng = np.random.default_rng([cfg.seed, 1, i, j])
            tile, counts[i, j] = make_tile(int(kinds[i, j]), TABLE2[TIERS[tiers[i, j]]],
                                           float(difficulty[i, j]), n, scale, rng)
            heights[b + i * n:b + (i + 1) * n, b + j * n:b + (j + 1) * n] = tile
    if heights.min() < Z_MIN or heights.max() > Z_MIN + Z_RANGE:
        raise TerrainError(f"heights span [{heights.min():.2f}, {heights.max():.2f}] m, outside the "
                           f"heightfield's [{Z_MIN}, {Z_MIN + Z_RANGE}] m: use a smaller tile_size")
    # tile i spans world x in [i * tile_size, (i + 1) * tile_size); the spawn point is its centre,
    # which falls on a vertex (local index n/2)
    centres = np.stack(np.meshgrid((np.arange(tx) + 0.5) * cfg.tile_size,
                                   (np.arange(ty) + 0.5) * cfg.tile_size, indexing="ij"), axis=-1)
    return Terrain(
        heights=heights.astype(np.float32),
        origin=(-b * scale, -b * scale),
        scale=scale,
        tile_size=cfg.tile_size,
        tile_types=kinds.astype(np.int32),
        tile_tiers=tiers.astype(np.int32),
        tile_difficulty=difficulty.astype(np.float32),
        tile_centers=centres.astype(np.float32),
        obstacle_counts=counts,
        config=cfg,
    )


def tile_of(xy, tile_size: float, grid_shape, xp=jnp):
    """Tile (i, j) under points xy [..., 2] (world frame; tile i spans x in [i, i + 1) * tile_size),
    each [...] and clipped to the grid, and whether the point lies on the grid rather than on the
    flat border around it. xp = jax.numpy (traced code) or numpy (host arrays)."""
    tile = xp.floor(xp.asarray(xy) / tile_size).astype(xp.int32)
    i, j = tile[..., 0], tile[..., 1]
    tx, ty = grid_shape
    inside = (i >= 0) & (i < tx) & (j >= 0) & (j < ty)
    return xp.clip(i, 0, tx - 1), xp.clip(j, 0, ty - 1), inside


def height_at(heights: jnp.ndarray, origin: jnp.ndarray, scale: float, xy: jnp.ndarray) -> jnp.ndarray:
    """Terrain height under points xy [..., 2] (world frame), on MuJoCo's heightfield surface.

    MuJoCo (and MJX, `collision_convex._hfield_collision`) splits every cell (i, j)-(i+1, j+1)
    along its (i, j)-(i+1, j+1) diagonal into two triangles; we interpolate on the same triangles.
    Points off the map take the height of the nearest edge cell.
    """
    nx, ny = heights.shape
    u = (xy[..., 0] - origin[0]) / scale
    v = (xy[..., 1] - origin[1]) / scale
    i = jnp.clip(jnp.floor(u), 0, nx - 2).astype(jnp.int32)
    j = jnp.clip(jnp.floor(v), 0, ny - 2).astype(jnp.int32)
    fu = jnp.clip(u - i, 0.0, 1.0)
    fv = jnp.clip(v - j, 0.0, 1.0)
    h00, h10 = heights[i, j], heights[i + 1, j]
    h01, h11 = heights[i, j + 1], heights[i + 1, j + 1]
    upper = h00 + fu * (h11 - h01) + fv * (h01 - h00)  # triangle (0,0) (1,1) (0,1)
    lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)  # triangle (0,0) (1,0) (1,1)
    return jnp.where(fv > fu, upper, lower)


def add_heightfield(spec: mujoco.MjSpec, terrain: Terrain, name: str = "terrain") -> None:
    """Add the terrain as a heightfield asset and a world geom to a model spec (before compile).

    The elevations are written by `write_heights` after compiling, because MuJoCo's compiler
    normalises user data to [0, 1] and we keep a fixed vertical frame (Z_MIN, Z_RANGE).
    """
    nx, ny = terrain.heights.shape
    sx, sy = (nx - 1) * terrain.scale / 2, (ny - 1) * terrain.scale / 2
    hfield = spec.add_hfield(name=name, nrow=ny, ncol=nx, size=[sx, sy, Z_RANGE, HFIELD_BASE])
    hfield.userdata = _normalised(terrain).tolist()  # the compiler needs data; rescaled on compile
    spec.worldbody.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname=name,
        pos=[terrain.origin[0] + sx, terrain.origin[1] + sy, Z_MIN],
        contype=1, conaffinity=0, condim=1, friction=[1.0, 0.005, 0.0001],
        rgba=[0.55, 0.6, 0.65, 1.0],
    )


def write_heights(model: mujoco.MjModel, terrain: Terrain, name: str = "terrain") -> None:
    """Write the terrain's heights into a compiled model's heightfield, in place."""
    hf = model.hfield(name)
    nx, ny = terrain.heights.shape
    if (int(hf.nrow[0]), int(hf.ncol[0])) != (ny, nx):
        raise TerrainError(f"heightfield '{name}' is {hf.ncol[0]}x{hf.nrow[0]} vertices, the terrain "
                           f"{nx}x{ny}: build the model from this terrain's layout")
    adr = int(model.hfield_adr[hf.id])
    model.hfield_data[adr:adr + nx * ny] = _normalised(terrain)


def _normalised(terrain: Terrain) -> np.ndarray:
    """Heights in the heightfield's units, row-major [nrow = y, ncol = x] as MuJoCo stores them."""
    return ((terrain.heights.T - Z_MIN) / Z_RANGE).ravel()


# ----------------------------------------------------------------------------------------------
# Picture
# ----------------------------------------------------------------------------------------------

def plot_terrain(terrain: Terrain, path: str) -> None:
    """Top view of the heights with each tile's type and Table 2 row written on it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xmin, xmax, ymin, ymax = terrain.extent
    tx, ty = terrain.tile_types.shape
    fig, ax = plt.subplots(figsize=(2.0 + 1.3 * tx, 1.0 + 1.3 * ty), dpi=110)
    im = ax.imshow(terrain.heights.T, origin="lower", extent=(xmin, xmax, ymin, ymax),
                   cmap="terrain", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="height (m)", shrink=0.8)
    for i in range(tx):
        for j in range(ty):
            x, y = terrain.tile_centers[i, j]
            label = TERRAIN_TYPES[terrain.tile_types[i, j]]
            if terrain.tile_types[i, j] != FLAT:
                label += f"\nrow {TIERS[terrain.tile_tiers[i, j]]}"
                label += f"\nd={terrain.tile_difficulty[i, j]:.2f}"
            ax.text(x, y, label, ha="center", va="center", fontsize=7,
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", alpha=0.7, lw=0))
    edges_x = np.arange(tx + 1) * terrain.tile_size
    edges_y = np.arange(ty + 1) * terrain.tile_size
    ax.vlines(edges_x, edges_y[0], edges_y[-1], colors="k", lw=0.4)
    ax.hlines(edges_y, edges_x[0], edges_x[-1], colors="k", lw=0.4)
    cfg = terrain.config
    title = f"{cfg.layout} layout, seed {cfg.seed}"
    if cfg.layout == "train":
        title += f", tier {cfg.tier} m/s (difficulty grows with x)"
    ax.set(title=title, xlabel="x (m)", ylabel="y (m)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@dataclass(frozen=True)
class Args:
    """Draw one map."""

    terrain: TerrainConfig = dataclasses.field(default_factory=TerrainConfig)
    out: Optional[str] = None
    """PNG path; default terrain_<layout>_seed<seed>.png."""


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """tyro's parse, then every range and consistency check; a bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any file is written."""
    import tyro

    try:
        args = parse_cli(Args, argv, config=(tyro.conf.FlagConversionOff, tyro.conf.OmitArgPrefixes))
        message = range_violation(args.terrain)  # the terrain's flags carry no prefix here
        if message:
            raise TerrainError(message)
    except TerrainError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(args: Args) -> None:
    terrain = make_terrain(args.terrain)
    cfg = args.terrain
    path = args.out or f"terrain_{cfg.layout}_seed{cfg.seed}.png"
    plot_terrain(terrain, path)
    counts = {TERRAIN_TYPES[k]: int((terrain.tile_types == k).sum()) for k in range(len(TERRAIN_TYPES))}
    print(f"{cfg.layout} layout seed {cfg.seed}: {terrain.heights.shape[0]}x{terrain.heights.shape[1]} "
          f"vertices at {terrain.scale} m, heights [{terrain.heights.min():.2f}, "
          f"{terrain.heights.max():.2f}] m, tiles {counts} -> {path}")


if __name__ == "__main__":
    main(parse_args())
