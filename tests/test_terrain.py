"""terrain.py: deterministic maps, the paper's layout, each type's defining feature measured from the
heights, the JAX height lookup against numpy and against MuJoCo's own heightfield, and bad input."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy import ndimage

import go1_env
import terrain as T

REPO = Path(__file__).resolve().parents[1]

N = 80  # vertices per 8 m tile at 0.1 m
C = N // 2  # local index of the tile centre (the spawn point)


@pytest.fixture(scope="module")
def train_terrain():
    return T.make_terrain(T.TerrainConfig(layout="train", tier=2.5, seed=0))


def _row(terrain, i, j) -> T.TierRow:
    return T.TABLE2[T.TIERS[terrain.tile_tiers[i, j]]]


def _tiles_of(terrain, kind):
    return [tuple(ij) for ij in np.argwhere(terrain.tile_types == kind)]


# ----------------------------------------------------------------------------------------------
# determinism and layout
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["eval", "train"])
def test_same_seed_same_bytes(layout):
    a = T.make_terrain(T.TerrainConfig(layout=layout, seed=7))
    b = T.make_terrain(T.TerrainConfig(layout=layout, seed=7))
    assert a.heights.dtype == np.float32
    assert a.heights.tobytes() == b.heights.tobytes()
    assert a.tile_types.tobytes() == b.tile_types.tobytes()
    assert a.tile_tiers.tobytes() == b.tile_tiers.tobytes()
    assert a.obstacle_counts.tobytes() == b.obstacle_counts.tobytes()


@pytest.mark.parametrize("layout", ["eval", "train"])
def test_different_seeds_differ(layout):
    a = T.make_terrain(T.TerrainConfig(layout=layout, seed=0))
    b = T.make_terrain(T.TerrainConfig(layout=layout, seed=1))
    assert a.heights.shape == b.heights.shape  # same static shapes for every seed
    assert a.heights.tobytes() != b.heights.tobytes()


def test_proportion_counts():
    assert T.proportion_counts(49).tolist() == [10, 15, 10, 14]
    assert T.proportion_counts(10).tolist() == [2, 3, 2, 3]
    for n in (1, 7, 13, 49, 100):
        assert T.proportion_counts(n).sum() == n


def test_eval_layout_is_7x7_in_2_3_2_3(eval_terrain):
    t = eval_terrain
    assert t.tile_types.shape == (7, 7)
    counts = [int((t.tile_types == k).sum()) for k in T.PAPER_TYPES]
    assert counts == [10, 15, 10, 14]  # concave, convex, obstacles, stepping
    assert not np.any(t.tile_types == T.FLAT)
    assert np.all(t.tile_difficulty == 1.0)
    assert len(np.unique(t.tile_tiers)) > 1  # tiles draw their rows from several tiers
    # vertices: 7 tiles of 80 plus a 6 m border on both sides, plus the closing vertex
    assert t.heights.shape == (7 * N + 2 * 60 + 1,) * 2
    # tile (i, j)'s spawn point is its centre, (i + 0.5, j + 0.5) * 8 m
    np.testing.assert_allclose(t.tile_centers[2, 5], [20.0, 44.0])
    assert t.extent == pytest.approx((-6.0, 62.0, -6.0, 62.0))


def test_default_eval_difficulty_scales_each_full_tile(eval_terrain, tile_heights):
    """The default map draws a difficulty d in [0, 1] per tile from its own stream: the same types,
    tiers and cuboids as the full-difficulty map, and every tile's heights are d x the full tile's."""
    full = eval_terrain
    t = T.make_terrain(dataclasses.replace(full.config, eval_difficulty=T.TerrainConfig().eval_difficulty))
    assert T.TerrainConfig().eval_difficulty == (0.0, 1.0)
    np.testing.assert_array_equal(t.tile_types, full.tile_types)
    np.testing.assert_array_equal(t.tile_tiers, full.tile_tiers)
    np.testing.assert_array_equal(t.obstacle_counts, full.obstacle_counts)
    d = t.tile_difficulty
    assert d.min() >= 0.0 and d.max() <= 1.0 and np.ptp(d) > 0.5 and len(np.unique(d)) == d.size
    for i in range(7):
        for j in range(7):
            np.testing.assert_allclose(tile_heights(t, i, j, closed=False), d[i, j] * tile_heights(full, i, j, closed=False),
                                       atol=1e-5)
    # a narrower range stays inside it; a point range is constant
    mid = T.make_terrain(dataclasses.replace(full.config, eval_difficulty=(0.4, 0.6))).tile_difficulty
    assert mid.min() >= 0.4 - 1e-6 and mid.max() <= 0.6 + 1e-6
    half = T.make_terrain(dataclasses.replace(full.config, eval_difficulty=(0.5, 0.5)))
    assert np.all(half.tile_difficulty == 0.5)
    np.testing.assert_allclose(half.heights, 0.5 * full.heights, atol=1e-6)


def test_train_layout_types_repeat_along_y_and_difficulty_grows_along_x(train_terrain):
    t = train_terrain
    assert t.tile_types.shape == (5, 10)
    assert np.all(t.tile_types == t.tile_types[0])  # each column keeps its type along x
    counts = [int((t.tile_types[0] == k).sum()) for k in T.PAPER_TYPES]
    assert counts == [2, 3, 2, 3]
    np.testing.assert_allclose(t.tile_difficulty[:, 0], [0.0, 0.25, 0.5, 0.75, 1.0])
    assert np.all(t.tile_tiers == T.TIERS.index(2.5))


def test_border_is_flat(eval_terrain):
    h = eval_terrain.heights
    b = 60
    for band in (h[:b], h[-b:], h[:, :b], h[:, -b:]):
        assert np.all(band == 0.0)


# ----------------------------------------------------------------------------------------------
# each type's defining feature
# ----------------------------------------------------------------------------------------------

def _measured_face_slope(block, platform):
    """Fit heights along the four half-lines from the centre, off the platform: (slope, max
    residual) of h = h_centre_line vs distance, as rise per metre outward (negative = falls).
    `block` is the open tile [n, n]: its far edge vertex belongs to the next tile."""
    start = int(round(platform / 2 / 0.1)) + 1
    fits = []
    for line in (block[C + start:, C], block[C, C + start:], block[C - start::-1, C], block[C, C - start::-1]):
        d = np.arange(len(line)) * 0.1
        slope, intercept = np.polyfit(d, line.astype(np.float64), 1)
        fits.append((slope, np.abs(slope * d + intercept - line).max()))
    return fits


@pytest.mark.parametrize("kind", [T.CONCAVE, T.CONVEX])
def test_pyramid_faces_have_the_tier_slope(eval_terrain, tile_heights, kind):
    t = eval_terrain
    tiles = _tiles_of(t, kind)
    assert tiles
    for i, j in tiles:
        row = _row(t, i, j)
        block = tile_heights(t, i, j, closed=False)
        for slope, resid in _measured_face_slope(block, row.platform):
            assert resid < 1e-5  # a plane face
            # concave: the face rises outward from a low centre; convex: falls from a high centre
            expected = row.slope if kind == T.CONCAVE else -row.slope
            assert slope == pytest.approx(expected, abs=1e-4), (i, j)
        centre = block[C, C]
        edge = block[0, C]
        assert edge == 0.0
        drop = row.slope * (4.0 - row.platform / 2)
        assert centre == pytest.approx(-drop if kind == T.CONCAVE else drop, abs=1e-5)
        assert (centre < edge) if kind == T.CONCAVE else (centre > edge)


def test_train_pyramid_slope_grows_with_level(train_terrain, tile_heights):
    t = train_terrain
    row = T.tier_row(2.5)
    j = _tiles_of(t, T.CONVEX)[0][1]
    measured = [_measured_face_slope(tile_heights(t, i, j, closed=False), row.platform)[0][0]
                for i in range(5)]
    np.testing.assert_allclose(measured, -row.slope * np.linspace(0, 1, 5), atol=1e-4)


def test_obstacle_tiles_have_the_row_number_of_cuboids(eval_terrain, tile_heights):
    t = eval_terrain
    tiles = _tiles_of(t, T.OBSTACLES)
    assert tiles
    for i, j in tiles:
        row = _row(t, i, j)
        block = tile_heights(t, i, j, closed=False)
        labels, count = ndimage.label(block > 0)
        assert count == row.obstacle_count == t.obstacle_counts[i, j], (i, j)
        lo, hi = (int(round(s / 0.1)) for s in row.obstacle_size)
        for k, (sx, sy) in enumerate(ndimage.find_objects(labels), start=1):
            cells = block[labels == k]
            # a cuboid: a filled rectangle of one height, sides within the row's size range
            assert cells.size == (sx.stop - sx.start) * (sy.stop - sy.start)
            assert np.ptp(cells) == 0.0
            assert lo <= sx.stop - sx.start <= hi and lo <= sy.stop - sy.start <= hi
            assert 0.5 * row.obstacle_height - 1e-6 <= cells[0] <= row.obstacle_height + 1e-6
        assert np.all(block >= 0.0)
        # none on the spawn platform
        p = int(round(row.platform / 2 / 0.1))
        assert np.all(block[C - p:C + p + 1, C - p:C + p + 1] == 0.0)


def _runs(line):
    """Run lengths of (is_gap) along a 1D array: list of (is_gap, length), interior runs only."""
    gap = line < 0
    edges = np.flatnonzero(np.diff(gap.astype(int))) + 1
    pieces = np.split(gap, edges)
    return [(bool(p[0]), len(p)) for p in pieces[1:-1]]  # the end runs may be cut by the tile edge


def test_stepping_stone_tiles_have_the_row_gaps(eval_terrain, tile_heights):
    t = eval_terrain
    tiles = _tiles_of(t, T.STEPPING)
    assert tiles
    for i, j in tiles:
        row = _row(t, i, j)
        block = tile_heights(t, i, j, closed=False).astype(np.float64)
        gap_px, stone_px = int(round(row.step_gap / 0.1)), int(round(row.step_size / 0.1))
        # heights are either a stone (0) or a gap of the row's depth
        values = np.unique(block)
        assert len(values) == 2
        np.testing.assert_allclose(values, [-row.gap_depth, 0.0], atol=1e-6)
        # a line of vertices through stones (not through the platform), in x and in y
        p = int(round(row.platform / 2 / 0.1))
        for arr in (block, block.T):
            rows = [k for k in range(N) if abs(k - C) > p and arr[k].max() == 0.0 and arr[k].min() < 0]
            assert rows, (i, j)
            runs = _runs(arr[rows[0]])
            assert runs
            gaps = {n for g, n in runs if g}
            stones = {n for g, n in runs if not g}
            assert gaps == {gap_px}, (i, j, runs)
            assert stones == {stone_px}, (i, j, runs)


def test_platforms_are_flat(eval_terrain, tile_heights):
    t = eval_terrain
    for i in range(7):
        for j in range(7):
            row = _row(t, i, j)
            p = int(round(row.platform / 2 / 0.1))
            plat = tile_heights(t, i, j)[C - p:C + p + 1, C - p:C + p + 1]
            assert plat.shape == (2 * p + 1,) * 2
            assert np.ptp(plat) == 0.0, (i, j)
            if t.tile_types[i, j] in (T.OBSTACLES, T.STEPPING):
                assert plat[0, 0] == 0.0


def test_flat_layout_is_flat(flat_terrain):
    assert np.all(flat_terrain.heights == 0.0)
    assert np.all(flat_terrain.tile_types == T.FLAT)
    assert flat_terrain.heights.shape == T.make_terrain(T.TerrainConfig(layout="eval")).heights.shape


def test_crossing_layout_puts_each_tile_class_between_two_flat_tiles():
    t = T.make_terrain(T.TerrainConfig(layout="crossing", seed=1000))
    assert t.tile_types.shape == (3, 16)
    classes = {(int(t.tile_types[1, j]), int(t.tile_tiers[1, j])) for j in range(16)}
    assert classes == {(k, r) for k in T.PAPER_TYPES for r in range(len(T.TIERS))}
    for j in range(16):
        assert (t.tile_types[1, j], t.tile_tiers[1, j]) == T.crossing_class(j)
    assert np.all(t.tile_types[[0, 2]] == T.FLAT) and np.all(t.tile_difficulty[[0, 2]] == 0)
    assert np.all(t.heights[:C + N, :] == 0.0)  # the border and the first tile: flat run-up
    assert 0 <= t.tile_difficulty[1].min() < t.tile_difficulty[1].max() <= 1
    full = T.make_terrain(T.TerrainConfig(layout="crossing", seed=1000, eval_difficulty=(1, 1)))
    assert np.all(full.tile_difficulty[1] == 1) and np.ptp(full.heights) > np.ptp(t.heights)


# ----------------------------------------------------------------------------------------------
# height_at
# ----------------------------------------------------------------------------------------------

def _height_at(heights, origin, scale, xy):
    return np.asarray(T.height_at(jnp.asarray(heights, jnp.float32), jnp.asarray(origin, jnp.float32),
                                  scale, jnp.asarray(xy, jnp.float32)))


def test_tile_of_finds_the_tile_and_the_border_alike_in_numpy_and_jax(eval_terrain):
    s, shape = eval_terrain.tile_size, eval_terrain.tile_types.shape  # 7 x 7 tiles
    xy = np.array([[0.5 * s, 0.5 * s], [2.0 * s, 3.999 * s], [6.9 * s, 6.9 * s],  # on the grid
                   [-0.1, 4.0], [7.0 * s + 0.1, 0.5 * s], [3.5 * s, -2.0]])  # on the border
    expected_i, expected_j = [0, 2, 6, 0, 6, 3], [0, 3, 6, 0, 0, 0]  # border points: the nearest tile
    for xp in (np, jnp):
        i, j, inside = T.tile_of(xp.asarray(xy), s, shape, xp)
        assert np.asarray(i).tolist() == expected_i and np.asarray(j).tolist() == expected_j, xp.__name__
        assert np.asarray(inside).tolist() == [True] * 3 + [False] * 3, xp.__name__


def test_height_at_on_a_known_slope(np_height):
    # a plane h = 0.3 x - 0.2 y + 0.1 sampled on a 0.1 m grid: every triangle is exact
    origin, scale = (-1.0, 2.0), 0.1
    xs = origin[0] + np.arange(30) * scale
    ys = origin[1] + np.arange(20) * scale
    heights = 0.3 * xs[:, None] - 0.2 * ys[None, :] + 0.1
    rng = np.random.default_rng(0)
    xy = rng.uniform([xs[0], ys[0]], [xs[-1], ys[-1]], size=(200, 2))
    expected = 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 0.1
    np.testing.assert_allclose(_height_at(heights, origin, scale, xy), expected, atol=1e-5)
    np.testing.assert_allclose(np_height(heights, origin, scale, xy), expected, atol=1e-9)


def test_height_at_on_an_obstacle_edge(np_height):
    # a 0.5 m cuboid covering vertices i >= 10, j >= 10 of a flat grid
    H, scale, origin = 0.5, 0.1, (0.0, 0.0)
    heights = np.zeros((20, 20))
    heights[10:, 10:] = H
    # straight edge (cell 9..10 in x, inside the cuboid in y): a linear ramp in x, either triangle
    for fu, fv in [(0.3, 0.6), (0.6, 0.3), (0.25, 0.25)]:
        xy = np.array([[(9 + fu) * scale, (14 + fv) * scale]])
        assert _height_at(heights, origin, scale, xy)[0] == pytest.approx(fu * H, abs=1e-5)
    # the corner cell (9, 9): only h11 is raised; on the (0,0)-(1,1) split the height is
    # min(fu, fv) * H (the other diagonal would give max(0, fu + fv - 1) * H)
    for fu, fv in [(0.8, 0.3), (0.3, 0.8), (0.6, 0.6), (0.2, 0.1)]:
        xy = np.array([[(9 + fu) * scale, (9 + fv) * scale]])
        expected = min(fu, fv) * H
        assert _height_at(heights, origin, scale, xy)[0] == pytest.approx(expected, abs=1e-5)
        assert np_height(heights, origin, scale, xy)[0] == pytest.approx(expected, abs=1e-9)
    # off the map: the nearest edge cell's height
    assert _height_at(heights, origin, scale, np.array([[50.0, 50.0]]))[0] == pytest.approx(H)
    assert _height_at(heights, origin, scale, np.array([[-3.0, -3.0]]))[0] == pytest.approx(0.0)


def _ray_heights(m, d, xy, geom_id, groups):
    """Heights of the geom `geom_id` under xy by vertical rays from above (plain MuJoCo)."""
    out = np.empty(len(xy))
    hit = np.zeros(1, np.int32)
    for k, (x, y) in enumerate(xy):
        dist = mujoco.mj_ray(m, d, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]), groups, 1, -1, hit)
        assert hit[0] == geom_id, (x, y)
        out[k] = 5.0 - dist
    return out


def _probe_points(terrain, rng, n_random=600):
    """Random points, points on both sides of the diagonal of random cells, and points in cells
    that straddle a height change (obstacle edges, stone edges, pyramid ridges)."""
    xmin, xmax, ymin, ymax = terrain.extent
    s = terrain.scale
    ox, oy = terrain.origin
    pts = [rng.uniform([xmin, ymin], [xmax, ymax], size=(n_random, 2))]
    h = terrain.heights
    cells = rng.integers(0, np.array(h.shape) - 1, size=(100, 2))
    # cells whose four vertices are not coplanar, i.e. where the diagonal matters
    nonplanar = np.argwhere(np.abs(h[:-1, :-1] + h[1:, 1:] - h[1:, :-1] - h[:-1, 1:]) > 0.01)
    assert len(nonplanar) > 100
    cells = np.concatenate([cells, nonplanar[rng.choice(len(nonplanar), 200, replace=False)]])
    # steep cells: obstacle and gap edges
    steep = np.argwhere(np.abs(np.diff(h, axis=0))[:, :-1] > 0.05)
    cells = np.concatenate([cells, steep[rng.choice(len(steep), 100, replace=False)]])
    for fu, fv in [(0.7, 0.2), (0.2, 0.7), (0.55, 0.45), (0.45, 0.55), (0.95, 0.9), (0.05, 0.1)]:
        pts.append(np.stack([ox + (cells[:, 0] + fu) * s, oy + (cells[:, 1] + fv) * s], -1))
    return np.concatenate(pts)


def test_height_at_matches_mujoco_heightfield_eval_map(eval_terrain):
    """Minimal model: the heightfield alone, written by add_heightfield + write_heights."""
    spec = mujoco.MjSpec()
    T.add_heightfield(spec, eval_terrain)
    m = spec.compile()
    T.write_heights(m, eval_terrain)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    pts = _probe_points(eval_terrain, np.random.default_rng(1))
    ray = _ray_heights(m, d, pts, m.geom("terrain").id, None)
    ours = _height_at(eval_terrain.heights, eval_terrain.origin, eval_terrain.scale, pts)
    assert np.ptp(ray) > 1.0  # the probes do see the relief
    np.testing.assert_allclose(ours, ray, atol=1e-4)


def test_height_at_matches_mujoco_heightfield_in_env_model(train_terrain):
    """The env's own model (robot + heightfield) on the non-square train map, so a transposed
    heightfield could not pass by symmetry."""
    t = train_terrain
    nx, ny = t.heights.shape
    assert nx != ny
    m = go1_env.build_mj_model(go1_env.EnvConfig(tier=2.5), t)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    tid = m.geom("terrain").id
    pts = _probe_points(t, np.random.default_rng(2))
    # keep rays away from the robot standing at the world origin
    pts = pts[np.linalg.norm(pts, axis=1) > 1.0]
    ray = _ray_heights(m, d, pts, tid, None)
    ours = _height_at(t.heights, t.origin, t.scale, pts)
    assert np.ptp(ray) > 0.3
    np.testing.assert_allclose(ours, ray, atol=1e-4)


def test_height_at_is_the_surface_mjx_collides_with():
    """A 2 mm sphere put 1 mm into the height_at surface (along the face normal) of a random rough
    map penetrates by exactly 1 mm in MJX (impl="jax") and in MuJoCo: the collision surface is the
    one height_at interpolates, triangle split included (every cell of the map is non-planar)."""
    t = T.make_terrain(T.TerrainConfig(layout="flat", eval_tiles=(1, 1), tile_size=2.0, border=2.0))
    rng = np.random.default_rng(3)
    h = rng.uniform(0.0, 0.05, t.heights.shape).astype(np.float32)
    t = dataclasses.replace(t, heights=h)
    spec = mujoco.MjSpec()
    T.add_heightfield(spec, t)
    body = spec.worldbody.add_body(name="ball")
    body.add_freejoint()
    r, depth = 0.002, 0.001
    body.add_geom(name="ball", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], contype=0, conaffinity=1,
                  mass=0.1)
    m = spec.compile()
    T.write_heights(m, t)

    k = 32
    cells = rng.integers(5, h.shape[0] - 6, size=(k, 2))
    upper = np.arange(k) % 2 == 1  # alternate the two triangles of the cell
    far, near = rng.uniform(0.55, 0.75, k), rng.uniform(0.25, 0.4, k)
    fu, fv = np.where(upper, near, far), np.where(upper, far, near)
    xy = np.stack([t.origin[0] + (cells[:, 0] + fu) * t.scale, t.origin[1] + (cells[:, 1] + fv) * t.scale], -1)
    z = _height_at(h, t.origin, t.scale, xy).astype(np.float64)
    grad = np.empty((k, 2))
    for n, ((i, j), up) in enumerate(zip(cells, upper)):
        h00, h10, h01, h11 = (float(h[i + a, j + b]) for a, b in ((0, 0), (1, 0), (0, 1), (1, 1)))
        grad[n] = ((h11 - h01), (h01 - h00)) if up else ((h10 - h00), (h11 - h10))
    normal = np.concatenate([-grad / t.scale, np.ones((k, 1))], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centres = np.concatenate([xy, z[:, None]], 1) + normal * (r - depth)
    # the other triangulation of these cells would put the surface elsewhere by much more than 1 mm
    other = np.array([0.5 * abs(h[i, j] + h[i + 1, j + 1] - h[i + 1, j] - h[i, j + 1]) for i, j in cells])
    assert np.median(other) > 0.005

    mx = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mx, impl="jax")

    def min_dist(c):
        qpos = jnp.concatenate([c, jnp.array([1.0, 0.0, 0.0, 0.0])])
        return mjx.forward(mx, d0.replace(qpos=qpos))._impl.contact.dist.min()

    mjx_dist = np.asarray(jax.jit(jax.vmap(min_dist))(jnp.asarray(centres, jnp.float32)))
    np.testing.assert_allclose(mjx_dist, -depth, atol=2e-5)
    for c in centres:
        d = mujoco.MjData(m)
        d.qpos[:3], d.qpos[3] = c, 1.0
        mujoco.mj_forward(m, d)
        assert d.ncon > 0
        assert d.contact.dist[:d.ncon].min() == pytest.approx(-depth, abs=2e-5)


# ----------------------------------------------------------------------------------------------
# bad input and the command line
# ----------------------------------------------------------------------------------------------

def test_tier_row_rejects_unknown_tier():
    with pytest.raises(T.TerrainError) as e:
        T.tier_row(2.0)
    msg = str(e.value)
    assert "2.0" in msg and "\n" not in msg
    for tier in T.TIERS:
        assert str(tier) in msg
    assert T.tier_row(1.5).slope == 0.30  # the known tiers still resolve


@pytest.mark.parametrize("kwargs", [
    dict(horizontal_scale=0.2), dict(horizontal_scale=0.0), dict(tier=3.0), dict(border=1.0),
    dict(tile_size=8.05), dict(tile_size=1.5), dict(eval_difficulty=(0.6, 0.4)),
    dict(eval_difficulty=(-0.1, 1.0)), dict(eval_difficulty=(0.0, 1.5)),
])
def test_terrain_config_rejects_bad_values(kwargs):
    """Consistency errors on construction; out-of-range values before any map is built."""
    with pytest.raises(T.TerrainError) as e:
        T.make_terrain(T.TerrainConfig(**kwargs))
    assert "\n" not in str(e.value)


def _run_cli(*args):
    return subprocess.run([sys.executable, str(REPO / "terrain.py"), *args], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env=dict(os.environ, COLUMNS="200"))


def test_cli_writes_png(tmp_path):
    out = tmp_path / "eval0.png"
    r = _run_cli("--layout", "eval", "--seed", "0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert "concave': 10" in r.stdout and "convex': 15" in r.stdout
    assert str(out) in r.stdout


def test_cli_bad_tier_fails_cleanly(tmp_path):
    out = tmp_path / "bad.png"
    r = _run_cli("--tier", "2.0", "--layout", "train", "--out", str(out))
    assert r.returncode != 0
    text = r.stdout + r.stderr
    assert "Traceback" not in text
    assert "tier" in text
    for tier in T.TIERS:
        assert str(tier) in text
    assert not out.exists()
