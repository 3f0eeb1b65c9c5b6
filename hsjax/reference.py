"""Reference pages generated from the code: the command line and the scene file.

``docs/cli.md`` is built from :func:`hsjax.cli.build_parser` (every subcommand and every option,
with its value rule, default and help) and ``docs/scene-file.md`` from the scene-file reader
(:mod:`hsjax.config`: its key tables, the defaults it fills in, and the rules its validators
state) together with the functions the keys are handed to (:meth:`hsjax.scene.Scene.create`, the
``hsjax.initial`` builders, the ``hsjax.protocols`` functions and the ``hsjax.schedules``
builders: their signatures give the defaults, their ``Args`` sections the descriptions).

Value rules are not copied by hand: each option's parser and each scene-file key is *asked*, by
feeding it a few values it must refuse (``-1``, ``0``, a huge number, ``nan``, text), and the
refusal messages are reported in the validator's own words. A rule the code changes therefore
changes the page, and ``tests/test_docs.py`` fails until the pages are regenerated::

    python3 -m hsjax.reference --write docs/    # rewrite docs/cli.md and docs/scene-file.md
    python3 -m hsjax.reference --check docs/    # exit 1 when either page is stale
"""

from __future__ import annotations

import argparse
import inspect
import os
import re
import sys
import textwrap
from typing import Callable, Dict, Iterable, List, Optional

__all__ = ["cli_reference", "scene_file_reference", "pages", "write_pages", "stale_pages", "main"]

REGENERATE = "python3 -m hsjax.reference --write docs/"
CLI_PAGE = "cli.md"
SCENE_FILE_PAGE = "scene-file.md"
USAGE_WIDTH = 100  # fixed, so that the page does not depend on the terminal it was built in

# Values every validator is shown; the ones it refuses, with its messages, are its rules.
# The type probes come first, so that a rule list starts with what kind of value is expected.
TEXT_PROBES = ("x", "nan", "-1", "0", "99999999999999999999")
VALUE_PROBES = ("x", True, [], float("nan"), -1, 0, 0.5, 2**63)


# ----------------------------------------------------------------------------- small helpers
def _cell(text) -> str:
    """Text for one Markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(text) -> str:
    return f"`{text}`" if text not in ("", None) else ""


def _value(value) -> str:
    """A default as it would be written on the command line or in TOML."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _powers_of_two(text: str) -> str:
    """Spell the integer limits 2^k - 1 (k >= 31) the way the code writes them."""
    def spell(match):
        value = int(match.group(0))
        k = (value + 1).bit_length() - 1
        return f"2^{k} - 1" if k >= 31 and value + 1 == 1 << k else match.group(0)

    return re.sub(r"\d{10,}", spell, text)


def _rule(message: str, prefix: str = "") -> str:
    """A refusal message reduced to its rule: the key prefix and the ``, got ...`` echo dropped."""
    text = " ".join(str(message).split())
    if prefix and text.startswith(prefix):
        text = text[len(prefix):].lstrip(": ").strip()
    text = re.split(r",? got ", text, maxsplit=1)[0].rstrip(" ,;")
    return _powers_of_two(text)


def _md(text: str) -> str:
    """Docstring markup as Markdown: ``code`` -> `code`, :func:`~a.b` -> `b`."""
    text = re.sub(r":(?:func|class|meth|mod|data|attr):`~?([^`]+)`",
                  lambda m: "`" + (m.group(1).split(".")[-1] if "~" in m.group(0) else m.group(1)) + "`", text)
    return text.replace("``", "`")


def _unique(items: Iterable[str]) -> List[str]:
    return list(dict.fromkeys(item for item in items if item))


def _rst_to_markdown(text: str) -> str:
    """Docstring text as Markdown: ``::`` literal blocks become fenced blocks."""
    lines = textwrap.dedent(text).strip("\n").splitlines()
    out, i = [], 0
    while i < len(lines):
        line = lines[i]
        if line.rstrip().endswith("::"):
            out.append(line.rstrip()[:-1])
            i += 1
            while i < len(lines) and not lines[i].strip():
                i += 1
            block = []
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith((" ", "\t"))):
                block.append(lines[i])
                i += 1
            while block and not block[-1].strip():
                block.pop()
            out += ["", "```toml" if "=" in "".join(block) else "```"]
            out += textwrap.dedent("\n".join(block)).splitlines() + ["```", ""]
            continue
        out.append(line)
        i += 1
    return "\n".join(out).strip() + "\n"


def docstring_args(function) -> Dict[str, str]:
    """The ``Args:`` section of a Google-style docstring as ``{name: description}``.

    An entry naming several parameters (``window, tolerance: ...``) describes each of them.
    """
    doc = inspect.getdoc(function) or ""
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Args:")
    except StopIteration:
        return {}
    entries: Dict[str, str] = {}
    current: List[str] = []
    names: List[str] = []
    indent = None
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        width = len(line) - len(line.lstrip())
        if indent is None:
            indent = width
        if width < indent:
            break
        match = re.match(r"^\s*([A-Za-z_][\w]*(?:\s*,\s*[A-Za-z_][\w]*)*)\s*(?:\([^)]*\))?:\s*(.*)$", line)
        if width == indent and match:
            for name in names:
                entries[name] = " ".join(current)
            names = [n.strip() for n in match.group(1).split(",")]
            current = [match.group(2).strip()]
        elif width == indent:
            break
        else:
            current.append(line.strip())
    for name in names:
        entries[name] = " ".join(current)
    return entries



def _signature_defaults(function) -> Dict[str, object]:
    return {name: p.default for name, p in inspect.signature(function).parameters.items()
            if p.default is not inspect.Parameter.empty}


def _paragraph(function, index: int = 0) -> str:
    """Paragraph ``index`` of a docstring, on one line, as Markdown."""
    paragraphs = (inspect.getdoc(function) or "").split("\n\n")
    return _md(" ".join(paragraphs[index].split())) if index < len(paragraphs) else ""


def _first_paragraph(function) -> str:
    return _paragraph(function, 0)


def _meaning(key: str, functions) -> str:
    """The ``Args`` description of ``key`` in the first of ``functions`` that documents it."""
    for function in functions:
        if function is not None:
            text = docstring_args(function).get(key)
            if text:
                return _md(text)
    return ""


# ----------------------------------------------------------------------------- the command line
def _subcommands(parser: argparse.ArgumentParser):
    """``[(name, help, subparser)]`` of a parser's subcommands, in the order they were added."""
    for action in parser._actions:  # argparse keeps no public list of subcommands
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help for choice in action._choices_actions}
            return [(name, helps.get(name, ""), sub) for name, sub in action.choices.items()]
    return []


def _usage(parser: argparse.ArgumentParser) -> str:
    formatter = parser.formatter_class(prog=parser.prog, width=USAGE_WIDTH)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    return formatter.format_help().strip()


def _metavar(parser, action) -> str:
    if action.nargs == 0:
        return ""
    formatter = parser.formatter_class(prog=parser.prog, width=USAGE_WIDTH)
    default = action.dest.upper() if action.option_strings else action.dest
    return formatter._format_args(action, default)


def value_rules(parse: Callable) -> List[str]:
    """What an argparse ``type`` refuses, in its own words (it is shown :data:`TEXT_PROBES`)."""
    rules = []
    for text in TEXT_PROBES:
        try:
            parse(text)
        except (argparse.ArgumentTypeError, ValueError, TypeError, OverflowError) as exc:
            rules.append(_rule(exc))
    return _unique(rules)


def _value_kind(action) -> str:
    if action.nargs == 0:
        return "flag"
    if action.choices is not None:
        return "one of " + ", ".join(_code(c) for c in action.choices)
    parse = action.type
    if parse is None or parse is str:
        return "text"
    if parse is int:
        return "integer"
    if parse is float:
        return "number"
    rules = value_rules(parse)
    if rules:
        return "; ".join(rules)
    return f"parsed by `{getattr(parse, '__name__', type(parse).__name__)}`"


def _default(action) -> str:
    if action.default is argparse.SUPPRESS:
        return ""
    if action.nargs == 0:
        return "off" if not action.default else "on"
    if action.default is None:
        return "-"
    if isinstance(action.default, (list, tuple)):
        return " ".join(_value(v) for v in action.default)
    if isinstance(action.default, str):
        return action.default
    return _value(action.default)


def _help(parser, action) -> str:
    text = action.help or ""
    if "%" in text:
        formatter = parser.formatter_class(prog=parser.prog, width=USAGE_WIDTH)
        text = formatter._expand_help(action)
    return _md(text)


def _option_table(parser) -> List[str]:
    rows = ["| option | value | default | what it does |", "|---|---|---|---|"]
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)) or action.help == argparse.SUPPRESS:
            continue
        names = ", ".join(action.option_strings) if action.option_strings else action.dest
        metavar = _metavar(parser, action)
        shown = f"{names} {metavar}".strip() if action.option_strings else metavar or names
        rows.append(f"| {_code(_cell(shown))} | {_cell(_value_kind(action))} | {_code(_cell(_default(action)))} "
                    f"| {_cell(_help(parser, action))} |")
    return rows


def cli_reference(parser: Optional[argparse.ArgumentParser] = None) -> str:
    """The Markdown reference of the ``hsjax`` command line (``docs/cli.md``)."""
    if parser is None:
        from .cli import build_parser

        parser = build_parser()
    subcommands = _subcommands(parser)
    lines = ["# Command-line reference", "",
             f"<!-- Generated from hsjax.cli.build_parser() by `{REGENERATE}`; do not edit by hand. -->", "",
             _md((parser.description or "").strip()), "",
             "Every input error is one line `hsjax: error: ...` naming the option and its valid values, with "
             "exit status 2, before anything is compiled. The *value* column gives each option's rules in the "
             "words of its own validator. See [the scene file](scene-file.md) for `hsjax run` and "
             "[the run folder](run-folder.md) for what `--out` holds. A default of `-` means the option is "
             "unset unless given; its help says what happens then.", "",
             "| command | what it does |", "|---|---|"]
    lines += [f"| [`hsjax {name}`](#hsjax-{name}) | {_cell(text)} |" for name, text, _ in subcommands]
    lines.append("")
    for name, text, sub in subcommands:
        lines += [f"## hsjax {name}", ""]
        description = (sub.description or text or "").strip()
        if description:
            lines += [_md(" ".join(description.split())), ""]
        lines += ["```text", _usage(sub), "```", ""]
        lines += _option_table(sub) + [""]
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------- the scene file
def _base_document() -> dict:
    """The smallest scene file the reader accepts, thermal so that every protocol kind is allowed."""
    return {"n": 1, "box": [1.0, 1.0, 1.0], "diameter": 0.5, "thermal": True}


def _parse(document: dict):
    from .config import parse_config

    return parse_config(document)


def _refusals(make_document: Callable[[object], dict], prefix: str) -> List[str]:
    """The reader's rules for one key: its messages for the :data:`VALUE_PROBES` it refuses."""
    from .config import ConfigError

    rules = []
    for probe in VALUE_PROBES:
        try:
            _parse(make_document(probe))
        except ConfigError as exc:
            message = " ".join(str(exc).split())
            if message.startswith(prefix + ":"):
                rules.append(_rule(message, prefix).replace(repr(probe), "VALUE"))
    return _unique(rules)


def _key_table(rows, rules_column: bool = True) -> List[str]:
    """A Markdown table of ``(key, default, rules, meaning)`` rows."""
    if not rules_column:
        out = ["| key | default | meaning and valid values |", "|---|---|---|"]
        return out + [f"| {_code(key)} | {_cell(default)} | {_cell(meaning)} |" for key, default, _, meaning in rows]
    out = ["| key | default | rules (the reader's words) | meaning |", "|---|---|---|---|"]
    for key, default, rules, meaning in rows:
        out.append(f"| {_code(key)} | {_cell(default)} | {_cell('; '.join(rules)) or '-'} | {_cell(meaning)} |")
    return out


def _scene_rows():
    from .config import SCENE_KEYS
    from .scene import Scene

    defaults = _signature_defaults(Scene.create)
    parameters = list(inspect.signature(Scene.create).parameters)
    order = [p for p in parameters if p in SCENE_KEYS] + sorted(set(SCENE_KEYS) - set(parameters))
    rows = []
    for key in order:
        if key not in defaults:
            default = "required"
        else:
            default = "see meaning" if defaults[key] is None else _code(_value(defaults[key]))
        rows.append((key, default, [], _meaning(key, [Scene.create])))
    return rows


def _reader_rows(keys, meanings):
    """Top-level keys the reader itself handles (not scene parameters): defaults and rules by probing."""
    spec = _parse(_base_document())
    filled = {"seed": spec.seed, "replicas": spec.replicas,
              "init": {"method": spec.init.method, **spec.init.options},
              "protocol": [dict(kind=p.kind, **p.options) for p in spec.protocols]}
    rows = []
    for key in keys:
        def document(probe, key=key):
            return dict(_base_document(), **{key: probe})

        default = _code(_value(filled[key])) if key in filled else "-"
        rows.append((key, default, _refusals(document, key) if key in ("seed", "replicas") else [],
                     meanings.get(key, "")))
    return rows


INIT_BUILDERS = {"random": "random_insertion", "lattice": "lattice", "layered": "layered", "file": "load_positions"}
"""The ``hsjax.initial`` function each ``[init]`` method's options are handed to (as in ``hsjax.jobs``)."""


def _init_section() -> List[str]:
    from . import initial
    from .config import INIT_METHODS

    lines = ["## `[init]`: the starting configuration", "",
             "`method` picks how the spheres are placed before the first protocol; the other keys of the "
             "table are that method's options (a key another method reads is refused).", ""]
    for method in sorted(INIT_METHODS):
        builder = getattr(initial, INIT_BUILDERS.get(method, ""), None)
        lines += [f"### `method = \"{method}\"`", ""]
        if builder is not None:
            lines += [_first_paragraph(builder) + f" (`hsjax.initial.{builder.__name__}`)", ""]
        others = [getattr(initial, name, None) for name in INIT_BUILDERS.values()]
        defaults = _signature_defaults(builder) if builder is not None else {}
        rows = []
        for key in sorted(INIT_METHODS[method]):
            base = {"method": method}
            if method == "layered" and key != "layers":
                base["layers"] = [1, 1, 1]

            def document(probe, key=key, base=base):
                return dict(_base_document(), init=dict(base, **{key: probe}))

            default = defaults.get(key, inspect.Parameter.empty)
            shown = "required" if default is inspect.Parameter.empty or key in ("layers", "path") else _code(
                _value(default))
            if default is None:
                shown = "see meaning"
            rows.append((key, shown, _refusals(document, f"init.{key}"), _meaning(key, [builder] + others)))
        if method == "file":
            rows = [(key, "required", rules, meaning or "the file to read; relative to the scene file")
                    for key, _, rules, meaning in rows]
        lines += _key_table(rows) + [""] if rows else ["No options.", ""]
    return lines


def _protocol_companions(kind: str, key: str) -> dict:
    """Keys a probe of ``key`` needs beside it so that the reader judges its value and not
    whether it would act (from :data:`hsjax.config.CRITERION_KEYS`)."""
    from .config import CRITERION_KEYS

    for criterion, keys in CRITERION_KEYS.items():
        if key in keys:
            return {"criterion": criterion}
    if kind == "shake" and key in ("patience", "min_rise"):
        return {"stop_when_stalled": True}
    return {}


def _protocol_section() -> List[str]:
    from . import config, protocols

    lines = ["## `[[protocol]]`: what runs, in order", "",
             "Each `[[protocol]]` table has a `kind` and that kind's keys; the protocols run one after the "
             "other on the same ensemble. Without any, the file runs one pour. Defaults are those of the "
             "`hsjax.protocols` function the keys are handed to, or the value the reader fills in.", "",
             _paragraph(config.check_settling_keys, 1), ""]
    criterion_notes = ", ".join(f"`{c}` reads {', '.join(_code(k) for k in sorted(keys)) or 'none of them'}"
                                for c, keys in config.CRITERION_KEYS.items())
    lines += [f"Settling keys by `criterion`: {criterion_notes}.", ""]
    for kind in sorted(config.PROTOCOL_KINDS):
        function = getattr(protocols, kind, None)
        defaults = _signature_defaults(function) if function is not None else {}
        filled = _parse(dict(_base_document(), protocol=[{"kind": kind}])).protocols[0].options
        lines += [f"### `kind = \"{kind}\"`", ""]
        if function is not None:
            lines += [_first_paragraph(function) + f" (`hsjax.protocols.{kind}`)", ""]
        rows = []
        for key in sorted(config.PROTOCOL_KINDS[kind]):
            if key in filled:
                default = _code(_value(filled[key]))
            elif key in defaults:
                default = _code(_value(defaults[key]))
                if defaults[key] is None:
                    default = "see meaning"
            else:
                default = "-"

            def document(probe, key=key, kind=kind):
                entry = dict({"kind": kind}, **_protocol_companions(kind, key), **{key: probe})
                return dict(_base_document(), protocol=[entry])

            meaning = _meaning(key, [function, protocols.pour]).replace(
                "see the module docstring", "see the `hsjax.protocols` module docstring")
            if kind == "anneal" and key == "schedule":
                meaning = "one schedule for every member (see Schedules); give `schedule` or `schedules`"
            rows.append((key, default, _refusals(document, f"protocol[0].{key}"), meaning))
        lines += _key_table(rows) + [""]
    return lines


def _schedule_section() -> List[str]:
    from . import schedules

    lines = ["## Schedules (`schedule` / `schedules` of an anneal)", "",
             "A schedule is a string `KIND[:key=value,...]` (for example `\"thesis:scale=0.01\"`) or a table "
             "`{kind = \"exponential\", start = 15.81, end = 0.002, sweeps = 10000}`. `schedules = [...]` gives "
             "K schedules of equal length; the members are split into K equal groups, one per schedule. "
             "T* = 0 needs no acceptance randomness, T* > 0 needs `thermal = true`.", "",
             "| kind | keys (default) | what it is |", "|---|---|---|"]
    for kind in sorted(schedules.SCHEDULE_KINDS):
        builder = getattr(schedules, kind, None)
        defaults = _signature_defaults(builder) if builder is not None else {}
        keys = ", ".join(f"`{k}`" + (f" ({_value(defaults[k])})" if k in defaults else "")
                         for k in sorted(schedules.SCHEDULE_KINDS[kind]))
        about = _first_paragraph(builder) if builder is not None else ""
        lines.append(f"| `{kind}` | {_cell(keys)} | {_cell(about)} |")
    return lines + [""]


def _scan_section() -> List[str]:
    """``[scan]``: its keys, defaults from :class:`hsjax.config.ScanSpec`, meanings from its
    docstring."""
    import dataclasses

    from . import config

    fields = {f.name: f.default for f in dataclasses.fields(config.ScanSpec)}
    meanings = docstring_args(config.ScanSpec)
    rows = []
    for key in sorted(config.SCAN_KEYS):
        default = "required" if key == "systems" else _code(_value(fields.get(key)))
        rows.append((key, default, [], meanings.get(key, "")))
    return (["## `[scan]`: a size scan", "",
             "With this table the file describes a size scan (`hsjax run` runs it like `hsjax scan`). Its "
             "other keys may only be " + ", ".join(f"`{k}`" for k in sorted(config.SCAN_TOP_KEYS - {"scan"}))
             + ".", ""] + _key_table(rows, rules_column=False) + [""])


def scene_file_reference() -> str:
    """The Markdown reference of the TOML scene file (``docs/scene-file.md``)."""
    from . import config
    from .scene import Scene

    top_meanings = {
        "seed": "the seed of every random draw of the run (same seed, same result)",
        "replicas": "independent packings (ensemble members) run side by side",
        "init": "the starting configuration (below)",
        "protocol": "the list of protocols, run in order (below)",
        "scan": "a size scan instead of one scene (below)",
    }
    reader_keys = sorted(set(config.TOP_KEYS) - set(config.SCENE_KEYS))
    lines = ["# Scene-file reference", "",
             f"<!-- Generated from hsjax.config and the functions it hands keys to, by `{REGENERATE}`; "
             "do not edit by hand. -->", "",
             "A scene file is the TOML input of `hsjax run SCENE.toml --out DIR`. The overview below is "
             "the reader's own (`hsjax.config`):", "",
             _md(_rst_to_markdown(config.__doc__.split("\n\n", 1)[1])),
             "## Top-level keys: the scene", "",
             "These are the parameters of `hsjax.scene.Scene.create`; its checks (ranges that depend on "
             "other keys, such as `max_move <= d_min / 2`) are stated in the meanings. Lengths are in the "
             "units of the diameters; see [conventions](conventions.md).", ""]
    lines += _key_table(_scene_rows(), rules_column=False) + [""]
    lines += ["## Top-level keys: the run", ""]
    lines += _key_table(_reader_rows(reader_keys, top_meanings)) + [""]
    lines += _init_section()
    lines += _scan_section()
    lines += _protocol_section()
    lines += _schedule_section()
    del Scene
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------- writing and checking
def pages() -> Dict[str, str]:
    """``{file name: Markdown}`` of every generated page."""
    return {CLI_PAGE: cli_reference(), SCENE_FILE_PAGE: scene_file_reference()}


def write_pages(folder) -> List[str]:
    """Write the generated pages into ``folder``; returns the paths written."""
    os.makedirs(folder, exist_ok=True)
    written = []
    for name, text in pages().items():
        path = os.path.join(folder, name)
        with open(path, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)
        written.append(path)
    return written


def stale_pages(folder) -> List[str]:
    """The generated pages of ``folder`` that differ from what the code generates now."""
    stale = []
    for name, text in pages().items():
        path = os.path.join(folder, name)
        try:
            with open(path, encoding="utf-8") as handle:
                current = handle.read()
        except OSError:
            current = None
        if current != text:
            stale.append(path)
    return stale


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m hsjax.reference", description=__doc__.split("\n\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", metavar="DIR", help="write cli.md and scene-file.md into DIR")
    group.add_argument("--check", metavar="DIR", help="exit 1 when DIR's pages differ from the code's")
    args = parser.parse_args(argv)
    if args.write:
        for path in write_pages(args.write):
            print(f"wrote {path}")
        return 0
    stale = stale_pages(args.check)
    for path in stale:
        print(f"stale: {path} (run {REGENERATE})", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
