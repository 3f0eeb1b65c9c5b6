"""No flag or scene-file key is accepted and then ignored or mishandled.

Every bad value, on the command line or in a scene file, must end the command with exit status 2
and one line ``hsjax: error: ...`` naming the flag or key, with no traceback and with the
``--out`` folder untouched. The flags are enumerated from :func:`hsjax.cli.build_parser` and the
keys from :mod:`hsjax.config`, so a new flag or key without bad values here fails the test instead
of going unchecked. Every case fails before any sweep is compiled (a guard on the sweep driver
turns a case that gets that far into a failure), so the file runs in seconds.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from hsjax import cli, config, run
from hsjax.cli import build_parser, main

COMMANDS = ("pour", "shake", "anneal", "scan", "run")
# Flags that take no value: there is no bad value to give them (their combinations with other
# flags are tested below).
VALUELESS = (argparse._HelpAction, argparse._StoreTrueAction)
# Small valid arguments per command, so that the bad flag (given last; argparse keeps the last
# occurrence) is the only thing wrong.
BASE = {
    "pour": ["--n", "8", "--max-sweeps", "10"],
    "shake": ["--n", "8", "--max-sweeps", "10", "--cycles", "1"],
    "anneal": ["--n", "8"],
    "scan": ["--systems", "8:0.3", "--replicas", "1", "--max-sweeps", "10"],
}
GOOD_TOML = {"n": 8, "box": [3.0, 3.0, 5.0], "diameter": 0.3, "protocol": [{"kind": "pour", "max_sweeps": 10}]}
NOT_NUMBERS = ("abc", "", "1,5", "0x", "one", "--")


class ReachedTheSweeps(BaseException):
    """Raised by the guard: a case got past validation (BaseException, so main cannot map it to
    exit status 2)."""


@pytest.fixture(autouse=True)
def no_sweeps(monkeypatch):
    def refuse(*args, **kwargs):
        raise ReachedTheSweeps("a bad value was accepted and the run started")

    monkeypatch.setattr(run, "run_sweeps", refuse)


@pytest.fixture(scope="module", autouse=True)
def backend_ready():
    """Start JAX before capturing, so its one-time backend notice is not on a case's stderr."""
    import jax

    jax.devices()


# ----------------------------------------------------------------------------- the parser's flags
def subcommand_flags():
    """{command: {flag: action}} for every flag that takes a value, walked from the parser."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for command in COMMANDS:
        flags = {}
        for action in sub.choices[command]._actions:
            if isinstance(action, VALUELESS) or not action.option_strings:
                continue
            flags[max(action.option_strings, key=len)] = action
        out[command] = flags
    return out


def _accepts(action, text) -> bool:
    try:
        action.type(text)
    except (argparse.ArgumentTypeError, ValueError, TypeError):  # what argparse treats as invalid
        return False
    return True


def _bad_numbers(action, rng) -> list:
    """Bad values for a numeric flag, chosen by what its type accepts (integer or not, 0 or not)."""
    integer = not _accepts(action, "1.5")
    values = [str(rng.choice(NOT_NUMBERS)), "nan", "inf", "-inf", str(-int(rng.integers(1, 10**6)))]
    if integer:
        values += ["1.5", f"{rng.uniform(1, 9):.3f}e{int(rng.integers(20, 40))}", str(10 ** int(rng.integers(19, 40)))]
    else:
        values += [f"1e{int(rng.integers(309, 400))}", f"-{rng.uniform(0, 1):.4f}"]
    if not _accepts(action, "0"):
        values.append("0")
    return values


# Flags whose values are not plain numbers, or numbers the type accepts but the command refuses.
def _special_values(command, flag, tmp_path, rng):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    table = {
        "--out": [str(blocker / "sub")],
        "--systems": ["64-0.75", "0:0.3", "8:nan", "8:-1", "8:", ":0.3", "8:0.3,", "x:y"],
        "--from": [str(tmp_path / "no-such-packing.npz")],
        "--schedules": ["warm", "thesis:scale=-1", "constant:value=nan,sweeps=5", "linear:start=1,end=0",
                        "constant:value=1,sweeps=1.5", "stages:temperatures=1;2,lengths=1.5;3",
                        '{"kind": "constant"', "[1, 2]", f"constant:value=1,sweeps={10 ** 12}"],
        "--resume": [str(tmp_path / "no-such-run")],
        "--diameter": ["0"], "--max-move": ["0", "1e30"], "--box": ["0"],
        "--max-move-fraction": ["0.6", "1e30"], "--scale": ["1e30"],
    }
    values = list(table.get(flag, []))
    if flag == "--schedules":  # two of unequal lengths
        values.append(["constant:value=1,sweeps=10", f"constant:value=1,sweeps={int(rng.integers(11, 99))}"])
    return values


def cli_cases(tmp_path, rng) -> list:
    """(argv, flag) for every flag of every command; argv has ``--out OUT`` placeholders."""
    scene = tmp_path / "scene.toml"
    scene.write_text(_toml(GOOD_TOML))
    cases = []
    for command, flags in subcommand_flags().items():
        base = [command] + (BASE.get(command) or [str(scene)])
        for flag, action in flags.items():
            if action.choices is not None:
                bad = ["bogus", str(action.choices[0]).upper(), ""]
            elif action.type is None or action.type is str:
                bad = _special_values(command, flag, tmp_path, rng)
                assert bad, f"{command} {flag}: a new text flag; add its bad values to _special_values"
            else:
                bad = _bad_numbers(action, rng) + _special_values(command, flag, tmp_path, rng)
            for value in bad:
                values = value if isinstance(value, list) else [value]
                if action.nargs == 3:
                    # a bad value in a random slot, and a wrong count
                    slot = int(rng.integers(3))
                    values = ["3.0"] * 3
                    values[slot] = value
                    cases.append((base + [flag, "3.0", "3.0"], flag))
                if command == "run" and flag == "--resume":
                    cases.append((["run", flag] + values + ["--out", "OUT"], flag))
                    continue
                argv = base + ["--out", "OUT"] if flag != "--out" else base
                cases.append((argv + [flag] + values, flag))
            if action.nargs in ("+", 3):
                cases.append((base + ["--out", "OUT", flag], flag))  # no value at all
    return cases


# ----------------------------------------------------------------------------- scene-file keys
def _toml(data: dict) -> str:
    """A TOML document of scalars, arrays, tables and arrays of tables (enough for scene files)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        return str(v)

    lines, tables = [], []
    for key, v in data.items():
        if isinstance(v, dict) and key == "init":
            tables.append(f"[{key}]\n" + "".join(f"{k} = {value(x)}\n" for k, x in v.items()))
        elif key == "protocol" and isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables += ["[[protocol]]\n" + "".join(f"{k} = {value(x)}\n" for k, x in p.items()) for p in v]
        else:
            lines.append(f"{key} = {value(v)}")
    return "\n".join(lines) + "\n\n" + "\n".join(tables)


NAN, INF = float("nan"), float("inf")
# Bad values every key refuses, whatever its type.
GENERIC = ("bogus", -1, NAN, INF, -INF, [])
# Bad values particular to a key (out of range, wrong shape), beyond GENERIC.
TOP_BAD = {
    "n": [0, 1.5, 2**40, True], "box": [[3.0, 3.0], [3.0, 3.0, "x"], [3.0, 3.0, 0.0], 5.0],
    "diameter": [0, True], "diameters": [[0.3] * 7, [0.3] * 7 + [0.0], 0.3],
    "periodic": [[True, True], [1, 1, 0], [True, True, True]], "ceiling": [0.01, {"x": 1}],
    "gravity": [1, "yes"], "gravity_strength": [{"x": 1}], "temperature": [1.0, {"x": 1}],
    "thermal": [1, "no"], "max_move": [0, 1.0, 1e30], "masses": [[1.0] * 7, [1.0] * 7 + [0.0], 1.0],
    "reference_diameter": [0, {"x": 1}], "dtype": ["float16", 64], "strategy": ["random", 1],
    "neighbour_skin": [0, 1e-9], "neighbour_list": ["cells", 1], "seed": [1.5, True, {"x": 1}],
    "replicas": [0, 1.5, 2**40], "init": [{"method": "teleport"}, {"method": "random", "warp": 1},
                                          {"method": "file"}, {"method": "file", "path": "nope.npz"},
                                          {"method": "random", "max_attempts": 0},
                                          {"method": "lattice", "spacing": 0},
                                          {"method": "layered", "layers": [1, 2]}],
    "protocol": [{"kind": "pour"}, [1], [{"kind": "teleport"}], [{"max_sweeps": 10}]],
    # a size scan's table (its own keys included: systems, layout, workers, max_move_fraction)
    "scan": [{}, {"systems": []}, {"systems": [[0, 0.5]]}, {"systems": [[10]]}, {"systems": [[10, -0.5]]},
             {"systems": [[10, 0.5]], "layout": "tiled"}, {"systems": [[10, 0.5]], "workers": 0},
             {"systems": [[10, 0.5]], "max_move_fraction": 0.7}, {"systems": [[10, 0.5]], "warp": 1},
             {"systems": [[10, 0.5]], "layout": "padded", "workers": 2}],
}
# Per protocol key: bad values (GENERIC is added to each).
PROTOCOL_BAD = {
    "criterion": ["vibes", 1], "window": [0, 1.5, 2**40], "tolerance": [{"x": 1}], "eps": [{"x": 1}],
    "max_sweeps": [0, 1.5, 2**40], "fortran_mean": [1, "yes"], "chunk": [0, 1.5, 2**40],
    "amplitude": [0], "cycles": [0, 2**40], "passes": [0, 1.5, 2**40], "stop_when_stalled": [1, "yes"],
    "min_rise": [{"x": 1}], "patience": [0, 2**40], "schedule": ["cold", {"kind": "warm"}, 1],
    "schedules": [["cold"], "thesis", [{"kind": "constant", "value": 1, "sweeps": 0}]],
    "sweeps": [0, 1.5, 2**40], "equilibrate": [1.5, 2**40], "every": [0, 2**40],
}
# Keys whose value needs a companion to be read at all (they are refused without it, which the
# combination tests below cover); their bad values are given with the companion.
COMPANIONS = {"eps": {"criterion": "thesis"}, "fortran_mean": {"criterion": "thesis"},
              "patience": {"stop_when_stalled": True}, "min_rise": {"stop_when_stalled": True}}


def toml_cases(rng) -> list:
    """(document, key) for every scene-file key and protocol key."""
    missing = (config.TOP_KEYS - set(TOP_BAD)) | (set().union(*config.PROTOCOL_KINDS.values()) - set(PROTOCOL_BAD))
    assert not missing, f"new scene-file keys without bad values here: {sorted(missing)}"
    cases = []
    for key in sorted(config.TOP_KEYS):
        for bad in list(GENERIC) + TOP_BAD[key]:
            if key == "init" and bad == []:
                bad = [{"method": "random"}]  # an array where a table belongs
            data = dict(GOOD_TOML, **{key: bad})
            if key == "diameters":
                data.pop("diameter")
            if key == "temperature" and bad == 1.0:
                data["thermal"] = False
            cases.append((data, key))
    cases.append((dict(GOOD_TOML, warp=9), "warp"))
    for kind, keys in sorted(config.PROTOCOL_KINDS.items()):
        for key in sorted(keys):
            for bad in list(GENERIC) + PROTOCOL_BAD[key]:
                protocol = dict({"kind": kind}, **COMPANIONS.get(key, {}), **{key: bad})
                data = dict(GOOD_TOML, thermal=True, protocol=[protocol])
                cases.append((data, key))
        cases.append((dict(GOOD_TOML, thermal=True, protocol=[{"kind": kind, "warp": 1}]), "warp"))
    order = rng.permutation(len(cases))
    return [cases[i] for i in order]


# ----------------------------------------------------------------------------- the assertions
def _out_folder(tmp_path, index, rng):
    """A fresh output folder path: absent, or present with one marker file (chosen at random)."""
    out = tmp_path / f"out{index}"
    if rng.random() < 0.5:
        out.mkdir()
        (out / "marker.txt").write_text("mine")
    return out


def _folder_state(out):
    return sorted(p.name for p in out.iterdir()) if out.exists() else None


def _names(err, flag) -> bool:
    spellings = {flag, flag.lstrip("-"), flag.lstrip("-").replace("-", "_")}
    return any(s in err for s in spellings)


def _refused(argv, flag, out, capsys) -> list:
    """The problems with how ``main(argv)`` refused a bad value (empty if it refused properly)."""
    before = _folder_state(out)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's errors exit through SystemExit
        code = exc.code
    except ReachedTheSweeps:
        code = "ran"
    except Exception as exc:  # noqa: BLE001 - any escaped exception is a traceback for the user
        code = f"uncaught {type(exc).__name__}: {str(exc)[:120]}"
    captured = capsys.readouterr()
    err = captured.err.strip()
    problems = []
    if code != 2:
        problems.append(f"exit {code!r}")
    if len(err.splitlines()) != 1 or not err.startswith("hsjax: error:"):
        problems.append(f"stderr is not one 'hsjax: error:' line: {err[:300]!r}")
    elif not _names(err, flag):
        problems.append(f"message does not name {flag}: {err!r}")
    if "Traceback" in captured.err + captured.out:
        problems.append("traceback")
    if _folder_state(out) != before:
        problems.append(f"--out folder changed: {before} -> {_folder_state(out)}")
    return problems


def test_every_bad_flag_value_is_refused_in_one_line(tmp_path, capsys):
    rng = np.random.default_rng(14)
    cases = cli_cases(tmp_path, rng)
    failures = []
    for i, (argv, flag) in enumerate(cases):
        out = _out_folder(tmp_path, i, rng)
        argv = [str(out) if a == "OUT" else a for a in argv]
        problems = _refused(argv, flag, out, capsys)
        if problems:
            failures.append(f"{' '.join(argv)}: {'; '.join(problems)}")
    assert len(cases) > 300
    assert not failures, f"{len(failures)} of {len(cases)} cases:\n" + "\n".join(failures)


def test_every_bad_scene_file_value_is_refused_in_one_line(tmp_path, capsys):
    rng = np.random.default_rng(15)
    cases = toml_cases(rng)
    failures = []
    for i, (data, key) in enumerate(cases):
        scene = tmp_path / f"scene{i}.toml"
        scene.write_text(_toml(data))
        out = _out_folder(tmp_path, i, rng)
        problems = _refused(["run", str(scene), "--out", str(out)], key, out, capsys)
        if problems:
            failures.append(f"{key} = {data.get(key, data.get('protocol'))!r}: {'; '.join(problems)}")
    assert len(cases) > 200
    assert not failures, f"{len(failures)} of {len(cases)} cases:\n" + "\n".join(failures)


# ----------------------------------------------------------------------------- combinations
@pytest.mark.parametrize("argv, flag", [
    # --scale: only thesis schedules without their own scale take it
    (["anneal", "--schedules", "exponential:start=1,end=0.1,sweeps=10", "--scale", "0.01"], "--scale"),
    (["anneal", "--schedules", "thesis:scale=0.01", "thesis", "--scale", "0.01"], "--scale"),
    # unequal lengths are refused, not padded
    (["anneal", "--schedules", "thesis", "exponential:start=1,end=0.1,sweeps=6800", "--scale", "0.001"],
     "--schedules"),
    (["anneal", "--schedules", "constant:value=1,sweeps=10", "constant:value=1,sweeps=20", "--quench", "10"],
     "--schedules"),
    # settling flags the criterion would not read
    (["pour", "--criterion", "thesis", "--window", "100"], "--window"),
    (["pour", "--criterion", "thesis", "--tolerance", "0.01"], "--tolerance"),
    (["pour", "--eps", "1e-4"], "--eps"),
    (["pour", "--criterion", "passes", "--window", "100"], "--window"),
    (["scan", "--criterion", "thesis", "--window", "100"], "--window"),
    (["shake", "--from", "FILE", "--passes", "10", "--criterion", "thesis"], "--criterion"),
    (["shake", "--passes", "10", "--cycle-max-sweeps", "100"], "--cycle-max-sweeps"),
    (["shake", "--from", "FILE", "--max-sweeps", "100"], "--max-sweeps"),
    (["shake", "--patience", "3"], "--patience"),
    # outputs, resume and layout
    (["pour", "--checkpoint-every", "100"], "--checkpoint-every"),
    (["anneal", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["scan", "--layout", "padded", "--workers", "2"], "--workers"),
    (["run", "--resume", "SOMEWHERE", "--trace-every", "10"], "--trace-every"),
])
def test_flags_that_would_not_act_are_refused(argv, flag, tmp_path, capsys):
    start = tmp_path / "start.npz"
    np.savez(start, positions=np.zeros((8, 3)))
    argv = [str(start) if a == "FILE" else str(tmp_path) if a == "SOMEWHERE" else a for a in argv]
    out = tmp_path / "never"
    assert _refused(argv, flag, out, capsys) == []


def test_defaults_trip_no_refusal():
    """The flags' None defaults resolve to the documented values, and refuse nothing."""
    parser = build_parser()
    args = parser.parse_args(["pour"])
    assert cli._checkpoint_every(args) == 0  # no --out: no checkpoints, and no complaint
    args = parser.parse_args(["pour", "--out", "x"])
    assert cli._checkpoint_every(args) == cli.DEFAULT_CHECKPOINT_EVERY
    shake = cli._shake_protocols(parser.parse_args(["shake"]))
    assert [p.kind for p in shake] == ["pour", "shake"]
    assert shake[0].options == {"max_sweeps": config.POUR_DEFAULTS["max_sweeps"]}
    assert shake[1].options["max_sweeps"] == cli.SHAKE_CYCLE_MAX_SWEEPS
    fixed = cli._shake_protocols(parser.parse_args(["shake", "--passes", "50", "--criterion", "thesis"]))
    assert fixed[0].options["criterion"] == "thesis" and "criterion" not in fixed[1].options
    schedules = cli._anneal_schedules(parser.parse_args(["anneal", "--scale", "0.01"]))
    assert [s.num_sweeps for s in schedules] == [6800]
    both = cli._anneal_schedules(parser.parse_args(
        ["anneal", "--schedules", "thesis", "exponential:start=15.81,end=0.00211,sweeps=6800", "--scale", "0.01"]))
    assert [s.num_sweeps for s in both] == [6800, 6800] and both[0].options["scale"] == 0.01


@pytest.mark.parametrize("seed, ok", [(0, True), (2**63 - 1, True), (-1, False), (2**63, False)])
def test_seed_rule_is_the_scene_files(seed, ok, tmp_path, capsys):
    """--seed of every command and the scene file's seed accept the same integers."""
    parser = build_parser()
    for command in ("pour", "shake", "anneal", "scan"):
        if ok:
            assert parser.parse_args([command, "--seed", str(seed)]).seed == seed
        else:
            with pytest.raises(SystemExit):
                parser.parse_args([command, "--seed", str(seed)])
    if ok:
        assert config.parse_config(dict(GOOD_TOML, seed=seed)).seed == seed
    else:
        with pytest.raises(config.ConfigError, match="^seed"):
            config.parse_config(dict(GOOD_TOML, seed=seed))
    capsys.readouterr()


def test_no_gravity_pour_is_refused_unless_its_passes_are_fixed():
    flat = dict(GOOD_TOML, gravity_strength=0.0)
    for protocol in ({"kind": "pour"}, {"kind": "shake"}, {"kind": "pour", "criterion": "thesis"}):
        with pytest.raises(config.ConfigError, match="gravity_strength = 0.*sample"):
            config.parse_config(dict(flat, protocol=[protocol]))
    config.parse_config(dict(flat, protocol=[{"kind": "pour", "criterion": "passes", "max_sweeps": 10}]))
    config.parse_config(dict(flat, protocol=[{"kind": "sample", "sweeps": 10}]))
