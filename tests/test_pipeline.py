"""scripts/train_all.sh: what it refuses before anything starts, the caller's XLA flags reaching
the trainers, and a failing trainer failing the call (each test a few seconds: no training step
runs); scripts/make_results.sh: its commands are ones evaluate.py accepts, and a failing part
stops it.

A whole pipeline from nothing to installed files takes minutes even at toy sizes on a CPU (four
PPO iterations and two selector iterations to compile), so it is a manual check, in docs/training.md:
`RUNS=/tmp/t/runs INSTALL=/tmp/t/assets EXPERT_ARGS=... SELECTOR_ARGS=... scripts/train_all.sh`.
"""

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

import evaluate
from dual_layer import run as run_lib
from dual_layer.policy import SELECTOR_VARIANTS
from dual_layer.routes import installed_variants


def load_script(path: str):
    """A script of scripts/ (not a package) as a module."""
    name = "script_" + Path(path).stem
    spec = importlib.util.spec_from_file_location(name, REPO / path)
    module = sys.modules[name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "train_all.sh"
RESULTS_SCRIPT = REPO / "scripts" / "make_results.sh"


def train_all(tmp_path: Path, *argv: str, timeout: float = 120, **variables: str):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHON": sys.executable,
           "RUNS": str(tmp_path / "runs"), "INSTALL": str(tmp_path / "assets"), **variables}
    env.pop("CHUNK_S", None)
    return subprocess.run(["bash", str(SCRIPT), *argv], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=tmp_path)


@pytest.mark.parametrize("chunk", ["0", "9", "541", "600", "1e3", "abc"])
def test_a_chunk_out_of_range_is_refused(tmp_path, chunk):
    r = train_all(tmp_path, chunk)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [f"error: CHUNK_S {chunk} must be a whole number of seconds in "
                                     "[10, 540] (a call must stay under 10 minutes)"]
    assert list(tmp_path.iterdir()) == []


def test_a_half_written_compile_cache_is_refused(tmp_path):
    """A cache unpacked from another machine's jax_cache.tar whose files differ from its manifest
    (a truncated unpack): one line, exit 2, nothing started."""
    cache = tmp_path / "runs" / "jax_cache"
    cache.mkdir(parents=True)
    (cache / "program").write_bytes(b"compiled")
    (cache / "MANIFEST").write_text(hashlib.sha256(b"compiled!").hexdigest() + "  ./program\n")
    r = train_all(tmp_path, "60")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [f"error: {tmp_path / 'runs' / 'jax_cache'} is half-written "
                                     "(its files differ from its MANIFEST): delete it, or unpack "
                                     f"jax_cache.tar into {tmp_path / 'runs'} again"]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["jax_cache"]
    (cache / "MANIFEST").write_text(hashlib.sha256(b"compiled").hexdigest() + "  ./program\n")
    r = train_all(tmp_path, "60", EXPERT_ARGS="--num-envs 0 --allow-cpu")  # a whole cache passes
    assert r.stderr.splitlines() == ["error: --num-envs 0 must lie in [1, 1048576]"]


def test_a_flag_a_trainer_refuses_stops_the_call_before_anything_starts(tmp_path):
    r = train_all(tmp_path, "60", EXPERT_ARGS="--num-envs 0 --allow-cpu")
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.splitlines() == ["error: --num-envs 0 must lie in [1, 1048576]"]
    assert "Traceback" not in r.stdout + r.stderr and "experts:" not in r.stdout
    assert list(tmp_path.iterdir()) == []  # no run folder, no log


def test_the_callers_xla_flags_reach_the_trainers(tmp_path):
    """train_all.sh adds its GPU flag to XLA_FLAGS and keeps the caller's: an interpreter that
    notes its XLA_FLAGS sees both (here the trainers' flag check, which refuses at once)."""
    seen = tmp_path / "xla_flags.txt"
    python = tmp_path / "python"
    python.write_text(f'#!/bin/sh\necho "$XLA_FLAGS" >> {seen}\nexec {sys.executable} "$@"\n')
    python.chmod(0o755)
    r = train_all(tmp_path, "60", EXPERT_ARGS="--num-envs 0 --allow-cpu", PYTHON=str(python),
                  XLA_FLAGS="--xla_cpu_enable_fast_math=false")
    assert r.returncode == 2, r.stdout + r.stderr
    lines = seen.read_text().splitlines()
    want = "--xla_cpu_enable_fast_math=false --xla_gpu_triton_gemm_any=true"
    assert lines and set(lines) == {want}


def test_an_unknown_variant_is_refused_before_anything_starts(tmp_path):
    r = train_all(tmp_path, "60", VARIANTS="look slow")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == ["error: VARIANTS names 'slow'; the variants are: "
                                     + " ".join(SELECTOR_VARIANTS)]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("value", ["2", "yes"])
def test_shipped_experts_takes_0_or_1(tmp_path, value):
    r = train_all(tmp_path, "60", SHIPPED_EXPERTS=value)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [f"error: SHIPPED_EXPERTS {value} must be 0 or 1"]
    assert list(tmp_path.iterdir()) == []


def test_shipped_experts_needs_the_four_installed_experts(tmp_path):
    for speed in ("0.5", "1.5", "3.5"):  # the 2.5 m/s one is missing
        (tmp_path / "assets" / "experts" / speed).mkdir(parents=True)
        (tmp_path / "assets" / "experts" / speed / "policy.msgpack").write_bytes(b"x")
    r = train_all(tmp_path, "60", SHIPPED_EXPERTS="1")
    missing = tmp_path / "assets" / "experts" / "2.5" / "policy.msgpack"
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [
        f"error: SHIPPED_EXPERTS=1 trains the variants over {tmp_path / 'assets'}/experts/<S>/"
        f"policy.msgpack, and {missing} is missing"]
    assert not (tmp_path / "runs").exists()


def test_shipped_experts_trains_the_variants_over_the_installed_experts(tmp_path):
    """Stage 3 alone: the variants start at once over copies of the installed experts (no expert
    or selector run), and here each refuses the CPU, so the call fails naming them."""
    experts = tmp_path / "assets" / "experts"
    shutil.copytree(REPO / "assets" / "experts", experts)
    r = train_all(tmp_path, "60", SHIPPED_EXPERTS="1", VARIANTS="look fall")
    assert r.returncode == 1, r.stdout + r.stderr
    runs = tmp_path / "runs"
    assert sorted(p.name for p in runs.iterdir() if p.name != "jax_cache") == [
        "ddqn_fall", "ddqn_look", "experts", "train_all.csv"]
    for speed in ("0.5", "1.5", "2.5", "3.5"):
        copy = runs / "experts" / speed / "policy.msgpack"
        assert copy.read_bytes() == (experts / speed / "policy.msgpack").read_bytes()
    for name in ("look", "fall"):
        log = runs / f"ddqn_{name}" / "train.log"
        assert f"error: ddqn_{name} exited with status 2: see {log}" in r.stderr
        flags = " ".join(SELECTOR_VARIANTS[name])
        assert (f"python ddqn_speed.py {flags} --out-dir {runs / f'ddqn_{name}'} --expert-dir "
                f"{runs / 'experts'}") in log.read_text()
    (chunk,) = (runs / "train_all.csv").read_text().splitlines()
    date, stage, seconds, card, names = chunk.split(",")
    assert (stage, card, names) == ("variants", "cpu", "ddqn_look ddqn_fall")
    assert [p.name for p in (tmp_path / "assets").iterdir()] == ["experts"]  # nothing installed


def light_experts(runs: Path) -> None:
    """runs/ppo_<S>/ with the shipped experts' light files only, as unpacked on another machine
    without their checkpoints."""
    for speed in ("0.5", "1.5", "2.5", "3.5"):
        (runs / f"ppo_{speed}").mkdir(parents=True)
        for name in ("policy.msgpack", "log.csv", "curve.png"):
            shutil.copy(REPO / "assets" / "experts" / speed / name, runs / f"ppo_{speed}" / name)


def test_finished_experts_need_only_their_light_files(tmp_path):
    """Experts without checkpoints whose policy files have reached their end count as done: the
    call goes on to the selectors over copies of them (which here refuse the CPU)."""
    runs = tmp_path / "runs"
    light_experts(runs)
    r = train_all(tmp_path, "60")
    assert r.returncode == 1, r.stdout + r.stderr
    for name in ("four", "single"):
        assert f"error: ddqn_{name} exited with status 2" in r.stderr
    for speed in ("0.5", "1.5", "2.5", "3.5"):
        assert not (runs / f"ppo_{speed}" / "train.log").exists()  # no expert trained
        assert ((runs / "experts" / speed / "policy.msgpack").read_bytes()
                == (runs / f"ppo_{speed}" / "policy.msgpack").read_bytes())
    (chunk,) = (runs / "train_all.csv").read_text().splitlines()
    assert chunk.split(",")[1] == "selectors"


def test_an_unfinished_run_without_its_checkpoint_is_refused(tmp_path):
    runs = tmp_path / "runs"
    light_experts(runs)
    r = train_all(tmp_path, "60", EXPERT_ARGS="--total-timesteps 300000000")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [
        f"error: {runs / 'ppo_0.5' / 'policy.msgpack'} is at iteration 509 of 1526, and there is "
        "no checkpoint.msgpack beside it to go on from"]
    assert sorted(p.name for p in runs.iterdir()) == [f"ppo_{s}" for s in ("0.5", "1.5", "2.5", "3.5")]


def test_a_failing_trainer_fails_the_call(tmp_path):
    """Without --allow-cpu each expert refuses the CPU and exits 2 at once: the call exits 1 and
    names every failed run and its log, and still packs what there is."""
    out = tmp_path / "out"
    r = train_all(tmp_path, "60", EXPERT_ARGS="--num-envs 16", OUT=str(out))
    assert r.returncode == 1, r.stdout + r.stderr
    runs = tmp_path / "runs"
    for speed in (0.5, 1.5, 2.5, 3.5):
        log = runs / f"ppo_{speed}" / "train.log"
        assert f"error: ppo_{speed} exited with status 2: see {log}" in r.stderr
        text = log.read_text()
        assert text.startswith("=== ") and f"python ppo_expert.py --speed {speed} --out-dir " in text
        assert "error: no GPU or TPU found" in text
        with tarfile.open(out / f"ppo_{speed}.tar") as tar:
            assert tar.getnames() == [f"ppo_{speed}/train.log"]
    (chunk,) = (runs / "train_all.csv").read_text().splitlines()
    date, stage, seconds, card, names = chunk.split(",")
    assert (stage, card, names) == ("experts", "cpu", "ppo_0.5 ppo_1.5 ppo_2.5 ppo_3.5")
    assert (out / "train_all.csv").read_text() == chunk + "\n"
    assert not (tmp_path / "assets").exists() and not (runs / "experts").exists()


def make_results(*argv: str, python: str = sys.executable):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHON": python}
    return subprocess.run(["bash", str(RESULTS_SCRIPT), *argv], capture_output=True, text=True,
                          timeout=120, env=env)


def test_make_results_lists_commands_evaluate_accepts():
    r = make_results("--list")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    lines = r.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == [
        "table4", "mujoco", "variants", "variants_mujoco", "noise0", "full", "seeds", "ablation",
        "crossing", "crossing_mujoco", "rules"]
    installed = installed_variants(REPO / "assets" / "selectors")
    assert installed  # the shipped look/ and all/
    outs = set()
    ablation = load_script("scripts/ablation.py")
    rules = load_script("scripts/rule_commands.py")
    for line in lines:
        part = line.split(":")[0]
        script, *flags = line.split(": python ")[1].split()
        if script == "scripts/rule_commands.py":  # the experts alone, into its --out
            outs.add((Path(rules.parse_args(flags).out), False))
            continue
        module = {"evaluate.py": evaluate, "scripts/ablation.py": ablation}[script]
        args = module.parse_args(flags)
        crossing = getattr(args, "crossing", False)  # the experts alone: no selector rows
        # the README's two Table 4 commands run methods 1-6; every other part gives each
        # installed variant its row
        plain = crossing or part in ("table4", "mujoco")
        assert args.variants == (() if plain else installed), part
        outs.add((module.out_dir(args), crossing))  # crossing.md beside table4.md
    assert len(outs) == 11  # no two parts write the same files
    assert make_results("--list", "mujoco").stdout.splitlines() == [lines[1]]


def test_make_results_skips_the_variants_parts_without_variants(tmp_path):
    """A checkout whose assets/selectors holds no variant: the variants parts name themselves
    skipped, the others list as before."""
    root = tmp_path / "repo"
    for part in ("scripts", "dual_layer", "go1_env.py", "terrain.py"):
        (shutil.copytree if (REPO / part).is_dir() else shutil.copy)(REPO / part, root / part)
    (root / "assets" / "selectors" / "four").mkdir(parents=True)
    r = subprocess.run(["bash", str(root / "scripts" / "make_results.sh"), "--list", "table4",
                        "variants", "variants_mujoco", "full"], capture_output=True, text=True,
                       env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHON": sys.executable},
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        "table4: python evaluate.py --track-speed",
        "variants: skipped (no variant installed)",
        "variants_mujoco: skipped (no variant installed)",
        "full: python evaluate.py --difficulty 1 1 --out results/full_difficulty --no-figure4"]


def test_make_results_refuses_an_unknown_part():
    r = make_results("table", "mujoco")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == ["error: unknown part 'table'; the parts are: table4 mujoco "
                                     "variants variants_mujoco noise0 full seeds ablation "
                                     "crossing crossing_mujoco rules (and --list)"]


def test_make_results_stops_at_a_failing_part(tmp_path):
    """An interpreter that fails evaluate.py: the first part fails, nothing after it runs."""
    fake = tmp_path / "python"
    fake.write_text(f'#!/usr/bin/env bash\n[ "$1" = evaluate.py ] && {{ echo "ran $*" >> '
                    f'{tmp_path}/calls; exit 3; }}\nexec {sys.executable} "$@"\n')
    fake.chmod(0o755)
    r = make_results("noise0", "full", python=str(fake))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "error: part noise0 failed (exit 3)" in r.stderr
    variants = " ".join(installed_variants(REPO / "assets" / "selectors"))
    assert (tmp_path / "calls").read_text().splitlines() == [
        "ran evaluate.py --noise-level 0 --out results/noise0 --no-figure4"
        + (f" --variants {variants}" if variants else "")]


def test_a_chunk_shorter_than_the_compile_is_named(tmp_path):
    """Ten seconds are too few to compile even a tiny expert's iteration on 2 cores: every run is
    stopped before its first iteration ends, the call asks for another (exit 3) and warns that
    the chunk is too short."""
    tiny = ("--num-envs 16 --num-steps 8 --num-minibatches 2 --actor-hidden 32 32 "
            "--critic-hidden 32 32 --total-timesteps 51200 --allow-cpu")
    r = train_all(tmp_path, "10", EXPERT_ARGS=tiny, timeout=300)
    assert r.returncode == 3, r.stdout + r.stderr
    assert r.stderr.splitlines() == [
        "warning: no iteration ended in this chunk of 10 s for ppo_0.5 ppo_1.5 ppo_2.5 ppo_3.5: "
        "the first compile took longer, and a compile stopped midway is not cached; call again "
        "with a longer chunk"]
    for speed in (0.5, 1.5, 2.5, 3.5):
        log = (tmp_path / "runs" / f"ppo_{speed}" / "train.log").read_text()
        assert "\nit " not in log and "\nstopped " in log
    # the stage table: one chunk of the experts, no env steps yet, on this machine's card
    table = (tmp_path / "runs" / "train_all.md").read_text()
    (row,) = [line for line in table.splitlines() if line.startswith("| experts |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "ppo_0.5 ppo_1.5 ppo_2.5 ppo_3.5" and cells[2] == "1" and cells[4] == "0"
    assert 10 <= int(cells[3]) < 90 and cells[-1] == "cpu"
    assert table in r.stdout


def test_commit_is_dirty_for_changed_code_not_for_changed_results(tmp_path, monkeypatch):
    """A result's provenance: the commit, '-dirty' once a tracked file outside results/ differs
    from it (results written before and not committed yet change no result)."""
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True,  # noqa: E731
                                    capture_output=True, text=True).stdout.strip()
    monkeypatch.setattr(run_lib, "REPO", tmp_path)
    assert run_lib.git_commit() == "unknown"  # not a repository (tmp_path is outside any)
    git("init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "table.json").write_text("1")
    (tmp_path / "code.py").write_text("x = 1")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = git("rev-parse", "HEAD")
    assert run_lib.git_commit() == head
    (tmp_path / "results" / "table.json").write_text("2")
    (tmp_path / "notes.txt").write_text("untracked")
    assert run_lib.git_commit() == head
    (tmp_path / "code.py").write_text("x = 2")
    assert run_lib.git_commit() == head + "-dirty"
