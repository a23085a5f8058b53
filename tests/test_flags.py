"""Every numeric flag of every script, tried with 0, -1, a huge value and NaN.

Each value is either accepted (parse_args returns its Args) or refused the way tyro refuses its
own errors: exit code 2 and one line on stderr that names the flag, never a traceback, and
nothing written. The flags are read from the Args dataclasses themselves (nested configs such as
`--env.terrain.seed` included), so a flag added later is walked too; a numeric field without a
declared range is refused by `go1_env.check_ranges`, so it shows up here as a failure.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ("ppo_expert.py", "ddqn_speed.py", "evaluate.py", "play.py", "terrain.py",
           "scripts/rule_commands.py", "scripts/ablation.py", "bench/bench_env.py",
           "bench/bench_train.py", "bench/contact_slots.py")
INT_VALUES = ("0", "-1", str(10**15))
FLOAT_VALUES = ("0", "-1", "1e30", "nan")


def load(script: str):
    """The script as a module (scripts/ and bench/ are not packages)."""
    name = "flagwalk_" + script.replace("/", "_").removesuffix(".py")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / script)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _suppressed(hint) -> bool:
    return typing.get_origin(hint) is typing.Annotated and any(
        "Suppress" in repr(m) for m in hint.__metadata__)


def _strip(hint):
    """Optional[X] -> X, Annotated[X, ...] -> X."""
    while True:
        if typing.get_origin(hint) is typing.Annotated:
            hint = typing.get_args(hint)[0]
        elif typing.get_origin(hint) is typing.Union:
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            if len(args) != 1:
                return hint
            hint = args[0]
        else:
            return hint


def numeric_flags(cls, prefix: str = "--"):
    """(flag, scalar type, number of values) for every numeric command-line flag of `cls`."""
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if _suppressed(hint):
            continue
        flag = prefix + f.name.replace("_", "-")
        base = _strip(hint)
        if dataclasses.is_dataclass(base):
            yield from numeric_flags(base, flag + ".")
            continue
        if typing.get_origin(base) is tuple:
            args = typing.get_args(base)
            scalar = args[0]
            count = 1 if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        else:
            scalar, count = base, 1
        if scalar in (int, float):
            yield flag, scalar, count


def walk_cases(script: str):
    module = load(script)
    prefix = "--"
    cases = []
    for flag, scalar, count in numeric_flags(module.Args, prefix):
        if script == "terrain.py":  # terrain.py omits the `terrain.` prefix of its one config
            flag = flag.replace("--terrain.", "--", 1)
        for value in (INT_VALUES if scalar is int else FLOAT_VALUES):
            cases.append((flag, [flag, *([value] * count)]))
    return module, cases


def _names_flag(line: str, flag: str) -> bool:
    leaf = flag.rsplit(".", 1)[-1].lstrip("-")
    text = line.replace("_", "-")
    return leaf in text


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_numeric_flag_is_checked(script, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # anything a parse wrote would land here
    module, cases = walk_cases(script)
    assert len(cases) >= 4, f"{script}: found no numeric flags to walk"
    refused = 0
    for flag, argv in cases:
        try:
            args = module.parse_args(argv)
        except SystemExit as e:
            err = capsys.readouterr().err
            lines = [line for line in err.splitlines() if line.strip()]
            assert e.code == 2, f"{script} {argv}: exit {e.code}, stderr {err!r}"
            assert len(lines) == 1, f"{script} {argv}: {len(lines)} lines on stderr: {err!r}"
            assert lines[0].startswith("error: ") and "Traceback" not in err, (script, argv, err)
            assert _names_flag(lines[0], flag), f"{script} {argv}: message does not name {flag}: {err!r}"
            refused += 1
        else:
            assert isinstance(args, module.Args), (script, argv)
            capsys.readouterr()
    assert not list(tmp_path.iterdir()), f"{script}: parsing wrote {list(tmp_path.iterdir())}"
    # NaN is never valid, and every script has flags that 0 or -1 cannot be
    nan_cases = sum(1 for _, argv in cases if argv[-1] == "nan")
    assert refused >= nan_cases + 1, f"{script}: only {refused} of {len(cases)} cases refused"
    print(f"{script}: {len(cases)} cases, {refused} refused")


def test_walk_reaches_nested_flags():
    """The walk sees nested configs and tuple flags, and skips flags tyro suppresses."""
    flags = {flag: count for flag, _, count in numeric_flags(load("ppo_expert.py").Args)}
    assert "--env.kp" in flags and "--env.terrain.seed" in flags
    assert flags["--env.command-range"] == 2
    assert "--env.tier" not in flags  # set from --speed, not a flag


@pytest.mark.parametrize("script,argv", [
    ("ppo_expert.py", ["--num-envs", "0"]),
    ("ddqn_speed.py", ["--num-envs", "0"]),
    ("ddqn_speed.py", ["--iterations", "-5"]),
    ("evaluate.py", ["--noise-level", "nan"]),
    ("terrain.py", ["--seed", "-1"]),
])
def test_refusal_in_a_real_process(script, argv, tmp_path):
    """The same refusal from the command line: exit 2, one line, nothing written."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, str(ROOT / script), *argv], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    assert argv[0].lstrip("-") in lines[0].replace("_", "-"), out.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("script", SCRIPTS)
def test_tyros_own_refusals_are_one_line(script, tmp_path, monkeypatch, capsys):
    """An unknown flag and a value outside a flag's choices (or of the wrong type) are refused
    like a range: exit 2, one `error: ...` line that names the flag, nothing written."""
    monkeypatch.chdir(tmp_path)
    module = load(script)
    cases = [(["--no-such-flag", "1"], "no-such-flag")]
    if script == "terrain.py":
        cases.append((["--layout", "bogus"], "layout"))
    elif script == "evaluate.py":
        cases += [(["--engine", "bogus"], "engine"), (["--env-bogus"], "env-bogus")]
    elif script in ("ppo_expert.py", "ddqn_speed.py"):
        cases += [(["--env.randomize", "sometimes"], "randomize"), (["--env.contacts", "all"], "contacts"),
                  (["--seed", "one"], "seed")]
    for argv, name in cases:
        with pytest.raises(SystemExit) as e:
            module.parse_args(argv)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert e.value.code == 2 and len(lines) == 1, (script, argv, err)
        assert lines[0].startswith("error: ") and name in lines[0], (script, argv, err)
    assert not list(tmp_path.iterdir())
