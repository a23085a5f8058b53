"""Shared fixtures: the Go1 envs and their jitted, vmapped reset/step, built once per test run.

Compiling `env.step` takes about 20 s on CPU, so every test that steps a robot reuses the few
compiled functions here. Each compiled function is built lazily, on first use, so that running one
test file compiles only what that file needs.

  - `eval_env`: the paper's 7x7 mixed grid (EnvConfig(tier=2.5, terrain=eval)), observation noise
    and domain randomisation off so that observations and torques can be compared with a numpy
    reference exactly; every episode from rest.
  - `train_env`: the tier-2.5 training grid (EnvConfig(tier=2.5)), with the default noise and
    domain randomisation, every episode from rest (no handover starts).
  - `flat_params`: a 'flat' layout map in the eval env. The flat and eval layouts have the same grid
    and the same (non-train) sampling code, so the eval env's compiled step runs on it unchanged.

Helpers that several files use (a numpy reference of the heightfield surface and of the height
scan) are fixtures too, so that test files need not import each other.

For the training scripts (test_ppo.py, test_ddqn.py): `compile_cache` (JAX's persistent compilation
cache in a folder of the test run, so that runs of the same shapes compile once), `cache_env` (the
environment of a script subprocess that shares it) and `run_train` (a script's `train` in-process,
optionally recording the TrainState of each checkpoint).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import shutil
import signal
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

# CPU only, and no device-count flags: a later test forces host devices in its own subprocess.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# JAX's persistent compilation cache, one folder for the whole test run: set by the first process
# (pytest's, which loads this file before it starts the xdist workers), inherited by the workers
# and every script subprocess, so that each loads the programs another compiled.
XLA_CACHE = Path(tempfile.gettempdir()) / f"dual-layer-go1-tests-{os.getpid()}"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(XLA_CACHE))
REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import dual_layer  # noqa: E402

# evaluate.py adds XLA's deterministic GPU ops to XLA_FLAGS when imported (at collection); added
# here before JAX starts, this process's compiler runs with the flags its script subprocesses
# (`cache_env`) start with, so that they load its compiled programs from the cache.
dual_layer.deterministic_gpu_ops()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import go1_env  # noqa: E402
import terrain as terrain_lib  # noqa: E402

DEVICE = jax.devices("cpu")[0]

# The files whose compiles take longest first: with `-n 2 --dist loadfile` each worker takes the
# next file when it is free, so a long file started last would run on alone.
LONGEST_FIRST = ("test_ddqn.py", "test_ppo.py", "test_evaluate.py", "test_pipeline.py",
                 "test_env.py", "test_play.py", "test_deploy.py", "test_engines.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


def committed(tree):
    """Every array of a pytree placed (committed) on the CPU device.

    jit keys its cache on whether an argument is committed: the outputs of a jitted function are,
    arrays made by jnp.asarray are not. Tests that edit a State (a flipped quaternion, a step count)
    would otherwise recompile env.step for each new mix of the two (about 20 s each)."""
    return jax.tree.map(lambda x: jax.device_put(x, DEVICE) if isinstance(x, (jax.Array, np.ndarray)) else x, tree)


class Jitted:
    """A jitted function that commits its arguments first; `.jitted` is the jax.jit object."""

    def __init__(self, fn):
        self.jitted = jax.jit(fn)

    def __call__(self, *args):
        return self.jitted(*committed(args))


@dataclass
class Compiled:
    """An env, its params and jitted vmapped functions (compiled when first used)."""

    env: go1_env.Go1Env
    params: go1_env.EnvParams
    terrain: terrain_lib.Terrain
    reset: Jitted  # (params, keys [N]) -> State [N]
    reset_to: Jitted  # (params, keys [N], tiles [N, 2], yaws [N], vxs [N]) -> State [N]
    step: Jitted  # (params, State [N], actions [N, 12]) -> State [N]
    set_command: Jitted  # (State [N], vx [N]) -> State [N]
    observe: Jitted  # (params, qpos [19], qvel [18], command [3], last_action [12], key) -> [235], one robot


def _compile(cfg: go1_env.EnvConfig) -> Compiled:
    terrain = terrain_lib.make_terrain(cfg.terrain)
    env = go1_env.Go1Env(cfg, terrain)
    params = committed(env.make_params(terrain))
    return Compiled(
        env=env, params=params, terrain=terrain,
        reset=Jitted(jax.vmap(env.reset, (None, 0))),
        reset_to=Jitted(jax.vmap(env.reset_to, (None, 0, 0, 0, 0))),
        step=Jitted(jax.vmap(env.step, (None, 0, 0))),
        set_command=Jitted(jax.vmap(env.set_command)),
        observe=Jitted(env.observe),
    )


EVAL_CFG = go1_env.EnvConfig(tier=2.5, terrain=terrain_lib.TerrainConfig(layout="eval"), noise_level=0.0,
                             start_speed_max=0.0, randomize="off")
TRAIN_CFG = go1_env.EnvConfig(tier=2.5, start_speed_max=0.0)


@pytest.fixture(scope="package")
def eval_env() -> Compiled:
    return _compile(EVAL_CFG)


@pytest.fixture(scope="package")
def train_env() -> Compiled:
    return _compile(TRAIN_CFG)


@pytest.fixture(scope="package")
def flat_terrain() -> terrain_lib.Terrain:
    return terrain_lib.make_terrain(terrain_lib.TerrainConfig(layout="flat"))


@pytest.fixture(scope="package")
def flat_params(eval_env, flat_terrain) -> go1_env.EnvParams:
    # NB make_params writes the flat heights into eval_env.env.mj_model (shared, in place); tests
    # that need a plain MuJoCo model of a map build their own with go1_env.build_mj_model.
    params = committed(eval_env.env.make_params(flat_terrain))
    assert float(jnp.abs(params.heights).max()) == 0.0
    return params


@pytest.fixture(scope="package")
def eval_terrain() -> terrain_lib.Terrain:
    """The eval layout with every tile at full difficulty, so each tile shows its row's parameters."""
    return terrain_lib.make_terrain(dataclasses.replace(EVAL_CFG.terrain, eval_difficulty=(1.0, 1.0)))


# ----------------------------------------------------------------------------------------------
# numpy references
# ----------------------------------------------------------------------------------------------

def np_height_at(heights: np.ndarray, origin, scale: float, xy: np.ndarray) -> np.ndarray:
    """Height of MuJoCo's heightfield surface under world points xy [..., 2], in float64.

    Each cell (i, j)-(i+1, j+1) (i along x, j along y) is split along its (i, j)-(i+1, j+1)
    diagonal; the height is the plane through the three 3D vertices of the triangle that holds the
    point, solved here as a 3x3 linear system (independent of terrain.height_at's formula)."""
    h = np.asarray(heights, np.float64)
    xy = np.asarray(xy, np.float64)
    flat = xy.reshape(-1, 2)
    out = np.empty(len(flat))
    nx, ny = h.shape
    for k, (x, y) in enumerate(flat):
        u, v = (x - origin[0]) / scale, (y - origin[1]) / scale
        i, j = int(np.clip(np.floor(u), 0, nx - 2)), int(np.clip(np.floor(v), 0, ny - 2))
        fu, fv = np.clip(u - i, 0, 1), np.clip(v - j, 0, 1)
        if fv > fu:  # triangle (0,0) (1,1) (0,1)
            tri = [(0, 0), (1, 1), (0, 1)]
        else:  # triangle (0,0) (1,0) (1,1)
            tri = [(0, 0), (1, 0), (1, 1)]
        a = np.array([[di, dj, 1.0] for di, dj in tri])
        b = np.array([h[i + di, j + dj] for di, dj in tri])
        c = np.linalg.solve(a, b)
        out[k] = c[0] * fu + c[1] * fv + c[2]
    return out.reshape(xy.shape[:-1])


def np_height_scan(heights, origin, scale, qpos) -> np.ndarray:
    """legged_gym's scan, [187]: clip(base_z - 0.5 - h, -1, 1) at the 17 x 11 grid x in -0.8..0.8,
    y in -0.5..0.5 (0.1 m), flattened x-major, rotated by the base yaw only."""
    qpos = np.asarray(qpos, np.float64)
    w, x, y, z = qpos[3:7]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    pts = []
    for px in np.arange(-8, 9) * 0.1:  # x-major: x is the slow index
        for py in np.arange(-5, 6) * 0.1:
            pts.append([qpos[0] + np.cos(yaw) * px - np.sin(yaw) * py,
                        qpos[1] + np.sin(yaw) * px + np.cos(yaw) * py])
    h = np_height_at(heights, origin, scale, np.array(pts))
    return np.clip(qpos[2] - 0.5 - h, -1.0, 1.0)


@pytest.fixture(scope="package")
def np_height() -> Callable:
    return np_height_at


@pytest.fixture(scope="package")
def np_scan() -> Callable:
    return np_height_scan


def tile_block(terrain: terrain_lib.Terrain, i: int, j: int, closed: bool = True) -> np.ndarray:
    """Vertex heights of tile (i, j), [n+1, n+1] with the shared far edge (closed) or [n, n]."""
    n = int(round(terrain.tile_size / terrain.scale))
    b = int(round(-terrain.origin[0] / terrain.scale))
    e = n + 1 if closed else n
    return terrain.heights[b + i * n:b + i * n + e, b + j * n:b + j * n + e]


@pytest.fixture(scope="package")
def tile_heights() -> Callable:
    return tile_block


def pick_tiles(tile_types: np.ndarray, kinds, per_kind: int) -> np.ndarray:
    """The first `per_kind` tiles (i, j) of each kind, [len(kinds) * per_kind, 2]."""
    out = []
    for k in kinds:
        idx = np.argwhere(np.asarray(tile_types) == k)
        assert len(idx) >= per_kind, f"no {per_kind} tiles of type {terrain_lib.TERRAIN_TYPES[k]}"
        out.extend(idx[:per_kind])
    return np.array(out, np.int32)


@pytest.fixture(scope="package")
def choose_tiles() -> Callable:
    return pick_tiles


def take(state, idx: int):
    """Robot `idx` of a batched State (a pytree of arrays with a leading robot axis)."""
    return jax.tree.map(lambda a: a[idx], state)


@pytest.fixture(scope="package")
def unbatch() -> Callable:
    return take


# ----------------------------------------------------------------------------------------------
# persistent compilation cache (training scripts)
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="package")
def compile_cache() -> Path:
    """JAX's persistent compilation cache of this test run (XLA_CACHE, on from the start).

    A training chunk takes ~40 s to compile on CPU and every `train()` call builds (and jits) its
    own closures, so without a cache each run of the same shapes would compile again. Programs of
    identical HLO are loaded from here instead: by later in-process runs, by the other worker, and
    by subprocesses given `JAX_COMPILATION_CACHE_DIR` (see `cache_env`). It only skips XLA
    compilation; tracing, lowering and execution are those of an uncached run."""
    return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])


def pytest_unconfigure():  # each process at its end; the workers end first
    if os.environ["JAX_COMPILATION_CACHE_DIR"] == str(XLA_CACHE):  # the process that made it
        shutil.rmtree(XLA_CACHE, ignore_errors=True)


@pytest.fixture(scope="package")
def cache_env(compile_cache) -> Callable[..., dict]:
    """Environment for a script subprocess: CPU, the test run's compilation cache and this
    process's XLA_FLAGS (part of a cached program's key: importing evaluate.py at collection adds
    one, so a subprocess without it would compile everything again), wide rich/tyro output;
    `cache_env(XLA_FLAGS=...)` for other flags (a device count)."""
    def make(**extra) -> dict:
        env = dict(os.environ)
        env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(compile_cache), COLUMNS="200")
        env.update(extra)
        return env
    return make


def train_in_process(module, args, record: Optional[list] = None) -> str:
    """`module.train(args)` in this process; returns what it printed.

    record: a list that gets the TrainState (copied to numpy) of every checkpoint the run writes.
    The signal handlers that `train` installs (SIGINT/SIGTERM -> stop after the chunk) are put back
    afterwards, so that pytest's own Ctrl-C handling survives."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    out = io.StringIO()
    try:
        with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
            if record is not None:
                save = module.save_checkpoint

                def recording_save(path, args, ts, *rest):
                    record.append(jax.device_get(ts))
                    return save(path, args, ts, *rest)

                mp.setattr(module, "save_checkpoint", recording_save)
            module.train(args)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return out.getvalue()


@pytest.fixture(scope="package")
def run_train() -> Callable[..., str]:
    return train_in_process


def check_tier_error(result, out_dir: Path) -> None:
    """A script given an unknown speed tier: non-zero exit, no traceback, one line that names the
    bad value and every tier, and nothing written."""
    assert result.returncode != 0
    text = result.stdout + result.stderr
    assert "Traceback" not in text
    lines = [line for line in text.splitlines() if "unknown speed tier 2.0" in line]
    assert len(lines) == 1 and all(str(t) in lines[0] for t in terrain_lib.TIERS), text
    assert not out_dir.exists()


# EnvConfig fields that the shipped policy files (assets/) predate, each with the value that the
# code which trained them behaved as. A saved config without such a field loads with its default
# (dual_layer.routes.env_config_from_dict), so that default must still be this value; retraining the
# shipped policies empties this table.
PREDATED_ENV_FIELDS = {"edges_share": 0.0}


def with_predated_fields(saved_env: dict, recipe_env) -> dict:
    """A shipped file's saved EnvConfig dict with the PREDATED_ENV_FIELDS it lacks, after checking
    that the recipe's value of each is the one the file trained with."""
    out = dict(saved_env)
    for name, value in PREDATED_ENV_FIELDS.items():
        assert getattr(recipe_env, name) == value, name
        out.setdefault(name, value)
    return out
