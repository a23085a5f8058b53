"""A training run's plumbing, shared by ppo_expert.py and ddqn_speed.py.

  - `parse_flags`: tyro's parse, every numeric flag against its declared range, the script's own
    checks; a bad flag is one line `error: ...` and exit 2, before any work or file.
  - `write_blob` / `read_blob`: msgpack files behind a magic and a sha256, written atomically.
  - `Run`: the run folder (an occupied one refused), SIGINT / SIGTERM (the first checkpoints and
    stops, a second exits at once), long jitted calls in a worker thread so that a signal is heard,
    log.csv and curve.png, and the provenance every file carries (`meta`).
  - `command_line`, `git_commit`, `machine`: what made a file, and on what.
  - `main`, `check_run`, `read_checkpoint`: a trainer's entry point (--dry-run, the accelerator
    check, one-line refusals), its run-folder check and its checkpoint's reader.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import platform
import shlex
import signal
import subprocess
import sys
import threading
import time
import typing
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import numpy as np
from flax import serialization

import go1_env
import terrain as terrain_lib
from go1_env import EnvError
from terrain import TerrainError

REPO = Path(__file__).resolve().parents[1]


class CheckpointError(Exception):
    """A run folder, checkpoint, policy or selector file that cannot be used; one line."""


# ----------------------------------------------------------------------------------------------
# Command lines
# ----------------------------------------------------------------------------------------------

def parse_flags(cls, argv: Optional[Sequence[str]] = None, check: Optional[Callable] = None,
                default=None):
    """tyro's parse of `cls` (from `default` if given), then every numeric flag against its
    class's RANGES and `check(args)`, the script's relational checks. A bad flag prints one line
    `error: ...` to stderr and exits 2 (tyro's own code), before any work or file."""
    try:
        args = terrain_lib.parse_cli(cls, argv, **({} if default is None else {"default": default}))
        go1_env.check_ranges(args)
        if check is not None:
            check(args)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return args


def last_value(argv: Sequence[str], flag: str, default: str) -> str:
    """The value of the last `flag VALUE` or `flag=VALUE` in argv, else `default`."""
    value = default
    for arg, after in zip(argv, list(argv[1:]) + [default]):
        value = arg.split("=", 1)[1] if arg.startswith(flag + "=") else (
            after if arg == flag else value)
    return value


def _suppressed(cls, name: str) -> bool:
    hint = typing.get_type_hints(cls, include_extras=True)[name]
    return typing.get_origin(hint) is typing.Annotated and any(
        "Suppress" in repr(m) for m in hint.__metadata__)


def changed_flags(obj, default, prefix: str = "--") -> list[str]:
    """The flags, in tyro's spelling, that turn config `default` into `obj` (fields that are not
    flags, and settings that are code rather than flags, are left out)."""
    flags = []
    for f in dataclasses.fields(obj):
        value, base = getattr(obj, f.name), getattr(default, f.name)
        if value == base or _suppressed(type(obj), f.name):
            continue
        name = prefix + f.name.replace("_", "-")
        if dataclasses.is_dataclass(value) and dataclasses.is_dataclass(base):
            flags += changed_flags(value, base, name + ".")
        elif dataclasses.is_dataclass(value):
            continue  # a config object set in code (the reward scales)
        elif isinstance(value, bool):
            flags.append(name if value else f"{prefix}no-{f.name.replace('_', '-')}")
        elif isinstance(value, tuple):
            flags += [name, *(str(v) for v in value)]
        else:
            flags += [name, str(value)]
    return flags


def command_line(script: str, args, default, first: Sequence[str] = ()) -> str:
    """`python <script> <first> <the flags that turn default into args>`: a command that makes
    `args` again (it round-trips through the script's parse_args)."""
    return shlex.join(["python", script, *first, *changed_flags(args, default)])


# ----------------------------------------------------------------------------------------------
# Provenance
# ----------------------------------------------------------------------------------------------

def git_commit() -> str:
    """The checkout's commit, with '-dirty' when tracked files outside results/ differ from it
    (results written earlier and not yet committed change no result); 'unknown' outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=10)
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                  ".", ":(exclude)results"], cwd=REPO, capture_output=True,
                                 text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    if head.returncode or changed.returncode or not head.stdout.strip():
        return "unknown"
    return head.stdout.strip() + ("-dirty" if changed.stdout.strip() else "")


def machine() -> str:
    """The accelerator JAX runs on ('NVIDIA H100 80GB HBM3', '2 x ...'), or the CPU's model and
    core count on a CPU ('AMD EPYC 7R13 Processor, 2 cores')."""
    devices = jax.devices()
    if devices[0].platform != "cpu":
        kind = devices[0].device_kind
        return kind if len(devices) == 1 else f"{len(devices)} x {kind}"
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def fmt_duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


# ----------------------------------------------------------------------------------------------
# Files: self-describing, atomic, checksummed
# ----------------------------------------------------------------------------------------------

MAGIC = b"GO1CKPT1"


def write_blob(path, payload: dict) -> None:
    """msgpack(payload) behind MAGIC and its sha256, written to a temp file and renamed."""
    body = serialization.msgpack_serialize(payload)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + hashlib.sha256(body).digest() + body)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_blob(path) -> dict:
    """The payload of a write_blob file; a missing, foreign, truncated or corrupt one is refused."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no file at {path}")
    raw = path.read_bytes()
    if raw[:len(MAGIC)] != MAGIC:
        raise CheckpointError(f"{path} is not a file of this project (bad header)")
    digest, body = raw[len(MAGIC):len(MAGIC) + 32], raw[len(MAGIC) + 32:]
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is truncated or corrupt (checksum mismatch, "
                              f"{len(raw)} bytes)")
    return serialization.msgpack_restore(body)


def file_sha256(path) -> str:
    """Hex sha256 of a whole file: names the exact file a selector or a table came from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_checkpoint(path: Path, fmt: str, args, meta: dict, state: dict, robots: dict,
                    **info) -> None:
    """A trainer's checkpoint.msgpack (what --resume needs): `state`, {name: pytree} of its train
    state, with the Args (JSON), `meta` and `info`; and envstate.msgpack beside it, `robots` (the
    robots' episodes, large, so a file of their own) with the iteration they belong to."""
    write_blob(path.with_name("envstate.msgpack"), {"format": fmt + "/envstate",
                                                   "iteration": int(state["iteration"]), **robots})
    write_blob(path, {"format": fmt, "args": json.dumps(dataclasses.asdict(args)),
                      "meta": json.dumps(meta), **info,
                      **{k: state_dict(v) for k, v in state.items()}})


def read_robots(envstate_path: Path, iteration: int, robots: int) -> Optional[dict]:
    """envstate.msgpack's payload if it holds the robots of `iteration`, `robots` of them (their
    obs [robots, ...] or [maps, robots / maps, ...]), else None (they start fresh episodes)."""
    if not envstate_path.is_file():
        return None
    blob = read_blob(envstate_path)
    obs = blob.get("state", {}).get("obs")
    same = obs is not None and int(np.prod(np.shape(obs)[:-1])) == robots
    return blob if blob.get("iteration") == iteration and same else None


def restore(init_ts, payload: dict, names: Sequence[str], envstate_path: Path,
            expand: Callable[[dict], object]):
    """A trainer's train state from its checkpoint: init_ts (a fresh one of the same run) with
    those of the checkpoint's fields `names` that it holds put in, and, if envstate_path holds
    the robots of this iteration, `expand(envstate["state"])` and envstate's other arrays in the
    fields of their names (else the robots start init_ts's fresh episodes); every leaf typed and
    placed as init_ts's, so that the compiled iteration takes it as it takes a fresh state.
    Returns the state and the envstate payload (None without one)."""
    robots = read_robots(envstate_path, int(payload["iteration"]),
                         int(np.prod(init_ts.env_state.obs.shape[:-1])))
    ts = init_ts
    if robots is None:
        print(f"note: no envstate.msgpack of this iteration and robot count beside the checkpoint "
              f"({envstate_path}); the robots start fresh episodes")
    else:
        extra = {k: v for k, v in robots.items() if k not in ("format", "iteration", "state")}
        ts = ts.replace(env_state=expand(robots["state"]), **extra)
    fs = serialization.from_state_dict
    ts = ts.replace(**{n: fs(getattr(ts, n), payload[n]) for n in names if n in payload})
    return jax.tree.map(lambda x, ref: jax.device_put(np.asarray(x, ref.dtype), ref.sharding),
                        ts, init_ts), robots


def changed_settings(saved_args: dict, args, section: Optional[str] = None) -> list[str]:
    """The settings (of `section`, e.g. "env") in which Args `args` differ from a checkpoint's
    saved Args (its JSON), as 'flag: saved -> now'."""
    saved, now = saved_args, as_json(args)
    if section:
        saved, now = saved.get(section, {}), now[section]
    saved, now = flat_settings(saved, ""), flat_settings(now, "")
    return [f"{k.replace('-', '_')}: {saved.get(k)} -> {v}" for k, v in now.items()
            if saved.get(k) != v]


def flat_settings(d: dict, prefix: str = "--") -> dict:
    """A nested Args dict (its JSON) as {flag: value}: {"--env.kp": 20.0, ...}."""
    out = {}
    for k, v in d.items():
        flag = prefix + k.replace("_", "-")
        out.update(flat_settings(v, flag + ".") if isinstance(v, dict) else {flag: v})
    return out


def refuse_other_settings(path, payload: dict, args, host: Sequence[str]) -> None:
    """Refuse to resume a checkpoint whose saved Args differ from `args` in any setting but the
    `host` fields (where to write, how long to run...), naming each difference."""
    host = {"--" + f.replace("_", "-") for f in host}
    saved, now = flat_settings(json.loads(payload["args"])), flat_settings(as_json(args))
    diff = [f"{k} {saved.get(k)} (this run: {v})" for k, v in now.items()
            if k not in host and saved.get(k) != v]
    diff += [f"{k} {v} (this run has no such flag)" for k, v in saved.items()
             if k not in now and k not in host]
    if diff:
        raise CheckpointError(f"cannot resume {path}: it was trained with " + ", ".join(diff))


def read_checkpoint(path, fmt: str) -> dict:
    """The payload of a trainer's checkpoint.msgpack of format `fmt`; anything else is refused in
    one line (a policy or selector file by name: it holds no training state to go on from)."""
    from dual_layer.policy import POLICY_FORMAT, SELECTOR_FORMAT  # policy imports this module

    payload = read_blob(path)
    found = payload.get("format")
    if found != fmt:
        what = {POLICY_FORMAT: "an expert policy file, which holds no critic or optimiser",
                SELECTOR_FORMAT: "a selector file, which holds no replay or optimiser"}.get(
                    found, f"of format {found!r}, not {fmt!r}")
        raise CheckpointError(f"cannot resume {path}: it is {what}; resume from the "
                              "checkpoint.msgpack of its run")
    return payload


def check_run(light: Path, resume: Optional[str], end: int, overwrite: bool, dry_run: bool,
              extra_due: bool = False) -> None:
    """A trainer's run-folder check: with --dry-run, that `dry_run_state` can tell what the
    command would do; else that the run writes over nothing (`check_run_folder`)."""
    if dry_run:
        dry_run_state(light, resume, end, extra_due)
    else:
        check_run_folder(light.parent, resume, overwrite)


def main(args, train: Callable, light: Path, end: int, small: str,
         extra_due: bool = False) -> None:
    """A trainer's `main`: with --dry-run print 'start', 'resume' or 'done' (`dry_run_state`);
    else `train(args)` on an accelerator (`check_accelerator`: `small` are the flags of a run that
    fits a CPU). A refusal is one line `error: ...` and exit 2."""
    try:
        if args.dry_run:
            print(dry_run_state(light, args.resume, end, extra_due))
            return
        check_accelerator(args.allow_cpu, small)
        train(args)
    except (EnvError, TerrainError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


def check_accelerator(allow_cpu: bool, small: str) -> None:
    """Refuse to train on a CPU unless --allow-cpu: a default run takes days there (`small`: the
    flags of a run that fits)."""
    if jax.default_backend() == "cpu" and not allow_cpu:
        raise CheckpointError("no GPU or TPU found: a default run would take days on this CPU; "
                              f"to try it here anyway pass --allow-cpu with small sizes, e.g. "
                              f"{small}")


def as_json(args) -> dict:
    """Args as the JSON-like dict a checkpoint stores."""
    return json.loads(json.dumps(dataclasses.asdict(args)))


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def state_dict(tree) -> dict:
    """A pytree as the nested dict of numpy arrays that a blob stores."""
    return serialization.to_state_dict(to_numpy(tree))


def write_csv(path: Path, rows: list[dict]) -> None:
    """All rows so far, written to a temp file and renamed (a crash never leaves half a log)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[-1].keys()))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def read_column(csv_path, column: str = "charts/episodic_return") -> tuple[np.ndarray, ...]:
    """(iteration, value) of a log.csv column, rows without a value left out."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    x = np.array([float(r["iteration"]) for r in rows])
    y = np.array([float(r[column]) if r.get(column) not in (None, "", "nan") else np.nan
                  for r in rows])
    ok = np.isfinite(y)
    return x[ok], y[ok]


def running_mean(x: np.ndarray, y: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of each `window` consecutive values, placed at the window's last x (window 1: y)."""
    w = max(1, min(window, len(y)))
    return x[w - 1:], np.convolve(y, np.ones(w) / w, mode="valid")


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curve(csv_path: Path, png_path: Path, title: str, window: int,
               column: str = "charts/episodic_return") -> None:
    """The paper's Figure 4 style: one log column per iteration (light) and its moving average
    (dark), as a PNG written atomically."""
    plt = pyplot()
    x, y = read_column(csv_path, column)
    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    ax.plot(x, y, color="tab:blue", alpha=0.3, lw=1, label="per iteration")
    if len(y) >= 2:
        xs, ys = running_mean(x, y, window)
        ax.plot(xs, ys, color="tab:blue", lw=2, label=f"{min(window, len(y))}-iteration moving "
                                                      "average")
    ax.grid(alpha=0.3)
    ax.set(xlabel="iteration", ylabel=column.split("/")[-1].replace("_", " "), title=title)
    ax.legend()
    fig.tight_layout()
    tmp = png_path.with_name(png_path.name + ".tmp")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, png_path)


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------

RUN_MARKERS = ("checkpoint.msgpack", "envstate.msgpack", "policy.msgpack", "selector.msgpack",
               "log.csv")
"""Any of these in a folder means that it holds a run (of either trainer)."""

STOP_GRACE_S = 5.0
"""After a first signal, how long (s) a run waits for the running call before it writes the last
completed state instead."""
LOG_EVERY_S = 10.0
"""Wall-clock seconds between progress lines (the first and last iterations always print)."""


class Stopped(Exception):
    """A stop was asked STOP_GRACE_S ago and the call in the worker thread still runs."""


def check_run_folder(out: Path, resume: Optional[str], overwrite: bool) -> None:
    """Refuse a run that would write over another: a fresh run into a folder that holds one, or
    --overwrite of the folder whose checkpoint --resume continues."""
    held = [n for n in RUN_MARKERS if (out / n).exists()]
    resumes_here = resume is not None and Path(resume).resolve().parent == out.resolve()
    if overwrite and resumes_here:
        raise CheckpointError(f"--overwrite would delete {resume}, which --resume continues; "
                              "pass one of them")
    if held and not overwrite and not resumes_here:
        ckpt = out / "checkpoint.msgpack"
        how = (f"continue it with --resume {ckpt}" if ckpt.exists() else
               "it has no checkpoint.msgpack to resume, so choose another --out-dir")
        raise CheckpointError(f"{out} already holds a run ({', '.join(held)}): {how}, or replace "
                              "it with --overwrite")


def dry_run_state(light: Path, resume: Optional[str], end: int, extra_due: bool = False) -> str:
    """What a command would do (`--dry-run`): 'done' if its light file (policy.msgpack or
    selector.msgpack) has reached iteration `end` and nothing else is due (`extra_due`: a report
    still to write), 'resume' with a checkpoint to go on from, else 'start'. An unfinished light
    file without a checkpoint is refused: nothing could go on from it."""
    if not light.is_file():
        return "resume" if resume else "start"
    iteration = int(json.loads(read_blob(light)["meta"])["iteration"])
    if iteration >= end and not extra_due:
        return "done"
    if resume is None:
        raise CheckpointError(f"{light} is at iteration {iteration} of {end}, and there is no "
                              "checkpoint.msgpack beside it to go on from")
    return "resume"


class Run:
    """One training run's host side, around the trainer's jitted iteration:

        with Run(out, command, outputs, save, ...) as run:
            ts = run.call(init, key)                 # a jitted call, in a worker thread
            ... resume: run.resume(checkpoint, meta, iteration) ...
            run.begin(ts, iteration)
            step = run.compile(train_step, ts)
            while run.iteration < end and not run.stopping:
                ts, metrics = run.call(step, ts)
                run.step(ts, {"env_steps": ..., **metrics})   # log, progress, checkpoints

    `step` logs each iteration's row (log.csv and curve.png follow every checkpoint), prints a
    progress line every LOG_EVERY_S and checkpoints every `checkpoint_every_s` through
    `save(ts, meta)`. Leaving the block checkpoints the last iteration (unless it is on disk) and
    prints how the run ended, what it wrote and how to go on. A first SIGINT / SIGTERM ends the
    loop; if the running call does not return within STOP_GRACE_S, the last completed state is
    written and the process exits 0. A second signal exits at once with 128 + the signal, leaving
    only whole files: each is renamed into place, temp files are removed, and a folder this run
    made and left empty too."""

    def __init__(self, out: Path, command: str, outputs: Sequence[str], save: Callable,
                 end: int, checkpoint_every_s: float, progress: dict, curve: tuple[str, int],
                 resume: str, then: str = ""):
        self.out, self.command, self.outputs, self.save = Path(out), command, tuple(outputs), save
        self.end, self.every_s, self.columns = end, checkpoint_every_s, progress
        self.curve_title, self.curve_window = curve
        self.resume_command, self.then = resume, then
        self.rows: list[dict] = []
        self.before = {"runs": [], "wall_time_s": 0.0, "env_steps": 0}  # earlier runs' meta
        self.record = {"command": command, "commit": git_commit(), "device": machine(),
                       "date": utc_now()}
        self.t0 = self.last_checkpoint = self.last_progress = time.monotonic()
        self.ts, self.iteration, self.start_iteration, self.env_steps = None, 0, 0, 0
        self.call_s = 0.0  # wall clock of the last `call`
        self.signum: Optional[int] = None
        self.signal_at = 0.0
        self.saved_at: Optional[int] = None  # the iteration of the checkpoint in the folder
        self.wrote = False  # whether this run wrote one
        self._previous = {}

    def __enter__(self) -> "Run":
        self.out_existed = self.out.exists()
        for s in (signal.SIGINT, signal.SIGTERM):
            self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, kind, error, tb) -> bool:
        try:
            self._close(kind)
        finally:  # the handlers stay until the last file is written: a second signal still exits
            for s, handler in self._previous.items():
                signal.signal(s, handler)
        return False

    def _close(self, kind) -> None:
        if kind is not None and kind is not Stopped:
            return  # a crash, a NaN stop: the files on disk stay as the last checkpoint
        if self.ts is None:
            print("stopped before the initial state existed: nothing written", flush=True)
        else:
            self.checkpoint()
            how = f"stopped by signal {self.signum}" if self.stopping else "done"
            print(f"{how} at iteration {self.iteration}/{self.end}: {self.env_steps:,} env steps, "
                  f"{self.before['wall_time_s'] + self.wall_time_s:.0f} s of wall clock over all "
                  f"its runs (this one: {self.wall_time_s:.0f} s); "
                  + (f"wrote {self.written()} in {self.out}" if self.wrote
                     else f"the checkpoint in {self.out} is current"))
            further = "" if self.iteration < self.end else " (with more iterations)"
            print(f"resume{further}: {self.resume_command}" + (f"\n{self.then}" if self.then
                                                                else ""), flush=True)
        if kind is Stopped:  # the running call is still inside XLA in its worker thread
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)

    def _handle(self, signum, frame) -> None:
        # os.write, not print: the handler may run inside a print of the main thread
        if self.signum is None:
            self.signum, self.signal_at = signum, time.monotonic()
            os.write(1, f"signal {signum}: checkpointing and stopping (a second signal exits at "
                        "once)\n".encode())
            return
        if self.out.is_dir():
            for tmp in self.out.glob("*.tmp"):
                tmp.unlink(missing_ok=True)
            if not self.out_existed and not any(self.out.iterdir()):
                self.out.rmdir()
        os.write(1, f"signal {signum} again: exiting now; the last complete checkpoint "
                    "stays\n".encode())
        os._exit(128 + signum)

    @property
    def stopping(self) -> bool:
        return self.signum is not None

    @property
    def wall_time_s(self) -> float:
        return time.monotonic() - self.t0

    def call(self, fn: Callable, *args):
        """fn(*args), its result made ready and fetched, in a worker thread, the main thread
        waiting in short slices so that the signal handlers run meanwhile (a jitted call holds
        the thread that makes it until it returns, for minutes on a CPU). Raises Stopped once a
        stop was asked STOP_GRACE_S ago and fn still runs; fn's own exception is raised here."""
        box, t = {}, time.monotonic()

        def work():
            try:
                box["out"] = jax.block_until_ready(fn(*args))
            except BaseException as e:  # noqa: BLE001 -- handed to the main thread
                box["error"] = e

        worker = threading.Thread(target=work, daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(0.05)
            if self.stopping and time.monotonic() - self.signal_at > STOP_GRACE_S \
                    and worker.is_alive():
                raise Stopped
        if "error" in box:
            raise box["error"]
        self.call_s = time.monotonic() - t
        return box["out"]

    def compile(self, jitted: Callable, *args):
        """The compiled program of jitted(*args), its compile time printed."""
        t = time.monotonic()
        compiled = self.call(lambda: jitted.lower(*args).compile())
        print(f"compiled one iteration in {time.monotonic() - t:.1f} s", flush=True)
        return compiled

    def clear(self) -> None:
        """--overwrite: delete the outputs the folder holds."""
        for name in self.outputs:
            (self.out / name).unlink(missing_ok=True)

    def resume(self, checkpoint: Path, meta: dict, iteration: int) -> None:
        """Continue a checkpoint's provenance (`meta`) and the rows of the log.csv beside it
        before `iteration` (rows a crash wrote after the checkpoint are dropped)."""
        self.before = meta
        if Path(checkpoint).resolve().parent == self.out.resolve():
            self.saved_at = iteration
        log_csv = Path(checkpoint).with_name("log.csv")
        if Path(log_csv).is_file():
            with open(log_csv) as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["iteration"]) < iteration]

    def begin(self, ts, iteration: int) -> None:
        """The state the loop starts from (fresh or resumed)."""
        self.ts, self.iteration, self.start_iteration = ts, iteration, iteration
        self.env_steps = self.before["env_steps"]
        print(f"initial state ready: iteration {iteration}, {self.env_steps:,} env steps "
              f"({self.wall_time_s:.1f} s)", flush=True)

    def step(self, ts, row: dict) -> None:
        """One more iteration done: its state `ts` and log row (env_steps and the metrics; the
        iteration and charts/SPS are added), then a progress line and a checkpoint when due."""
        self.ts, self.iteration, self.env_steps = ts, self.iteration + 1, row["env_steps"]
        self.rows.append(row := {"iteration": self.iteration - 1, **row})
        now = time.monotonic()
        if (now - self.last_progress >= LOG_EVERY_S
                or self.iteration in (self.end, self.start_iteration + 1)):
            fields = [f"{label} {format(row[k], spec)}"
                      for label, (k, spec) in self.columns.items()]
            eta = fmt_duration((self.end - self.iteration) * self.call_s)
            print(" | ".join([f"it {self.iteration:5d}/{self.end}", *fields, f"ETA {eta}"]),
                  flush=True)
            self.last_progress = now
        if self.iteration < self.end and now - self.last_checkpoint >= self.every_s:
            self.checkpoint()

    def checkpoint(self) -> None:
        """The state of the last iteration to disk, unless it is there already: the trainer's
        files (`save`), then log.csv and curve.png."""
        if self.saved_at == self.iteration:
            return
        self.save(self.ts, self.meta())
        self.saved_at, self.wrote, self.last_checkpoint = self.iteration, True, time.monotonic()
        if self.rows:
            write_csv(self.out / "log.csv", self.rows)
            plot_curve(self.out / "log.csv", self.out / "curve.png", self.curve_title,
                       self.curve_window)

    def meta(self) -> dict:
        """Provenance: every run that trained the file (a resume appends one: its command, commit,
        device, start date and wall time), the wall time of all, env steps and iteration."""
        wall = self.wall_time_s
        return {"runs": self.before["runs"] + [{**self.record, "wall_time_s": round(wall, 1)}],
                "wall_time_s": round(self.before["wall_time_s"] + wall, 1),
                "env_steps": self.env_steps, "iteration": self.iteration, "date": utc_now()}

    def nan_stop(self, what: str) -> None:
        """Stop the run on a NaN (exit 1, one line); the files on disk stay those of the last
        good checkpoint."""
        ckpt = self.out / "checkpoint.msgpack"
        last = f"{ckpt} (iteration {self.saved_at})" if self.saved_at is not None else \
            "none written yet"
        sys.exit(f"error: NaN in {what} during iteration {self.iteration}; training stopped, "
                 f"last good checkpoint: {last}")

    def written(self) -> str:
        return ", ".join(n for n in self.outputs if (self.out / n).is_file()) or "nothing"
