"""The documentation is generated where it can be, and the repository stands on its own.

* ``docs/cli.md`` and ``docs/scene-file.md`` are what :mod:`hsjax.reference` generates from the
  code now, so they cannot drift from the parser and the scene-file reader.
* The generator covers every subcommand, option and scene-file key the code knows.
* No file of the repository points at documents outside it (the planning notes that hsjax was
  built from); data read from ``../shared/data`` is named only by the tests and experiments that
  read it.
"""

from __future__ import annotations

import os

import pytest

from hsjax import config, reference
from hsjax.cli import build_parser

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(REPO, "docs")
SCANNED = ("hsjax", "tests", "experiments", "notebooks", "docs", "README.md")
TEXT_SUFFIXES = (".py", ".md", ".ipynb", ".toml", ".txt", ".csv", ".json", ".cfg", ".ini", ".yml", ".yaml")
# Spelled in pieces so that this file does not match itself.
OUTSIDE_DOCUMENTS = ("seed" + "-spec", "validation" + ".md", "style" + ".md", "shared" + "/docs")
SHARED_DATA = "shared" + "/data"
SHARED_DATA_READERS = ("tests", "experiments")  # the Baranau packing stays where its README asks


@pytest.fixture(scope="module")
def generated():
    return reference.pages()


@pytest.mark.parametrize("name", [reference.CLI_PAGE, reference.SCENE_FILE_PAGE])
def test_committed_reference_pages_equal_the_generated_ones(generated, name):
    path = os.path.join(DOCS, name)
    assert os.path.isfile(path), f"docs/{name} is missing: run `{reference.REGENERATE}`"
    with open(path, encoding="utf-8") as handle:
        committed = handle.read()
    assert committed == generated[name], (
        f"docs/{name} differs from what the code generates now (an option, key, default or rule "
        f"changed): run `{reference.REGENERATE}` and commit the result")


def test_cli_reference_names_every_subcommand_and_option(generated):
    text = generated[reference.CLI_PAGE]
    subcommands = reference._subcommands(build_parser())
    assert subcommands
    for name, _, sub in subcommands:
        assert f"## hsjax {name}\n" in text
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}" in text or f", {flag}" in text, f"hsjax {name} {flag} is not documented"


def test_scene_file_reference_names_every_key(generated):
    text = generated[reference.SCENE_FILE_PAGE]
    for key in config.TOP_KEYS:
        assert f"| `{key}` |" in text, f"top-level key {key!r} is not documented"
    for method, keys in config.INIT_METHODS.items():
        assert f'### `method = "{method}"`' in text
        for key in keys:
            assert f"| `{key}` |" in text
    for kind, keys in config.PROTOCOL_KINDS.items():
        section = text.split(f'### `kind = "{kind}"`', 1)[1].split("\n## ", 1)[0].split("\n### ", 1)[0]
        for key in keys:
            assert f"| `{key}` |" in section, f"protocol {kind!r} key {key!r} is not documented"


def test_reference_rules_come_from_the_validators():
    # The rules column is what the validator says when refused: a count flag refuses 0 and text.
    parser = build_parser()
    pour = dict((n, s) for n, _, s in reference._subcommands(parser))["pour"]
    replicas = next(a for a in pour._actions if "--replicas" in a.option_strings)
    rules = reference.value_rules(replicas.type)
    assert rules[0] == "expected an integer" and "must be >= 1" in rules


def test_check_command_reports_stale_pages(tmp_path):
    assert reference.main(["--check", str(tmp_path)]) == 1
    assert reference.main(["--write", str(tmp_path)]) == 0
    assert reference.main(["--check", str(tmp_path)]) == 0


def _repository_text_files():
    for entry in SCANNED:
        path = os.path.join(REPO, entry)
        if os.path.isfile(path):
            yield entry, path
            continue
        for root, dirs, files in os.walk(path):
            dirs[:] = [d for d in dirs if not d.startswith(".") and d != "__pycache__"]
            for name in files:
                if name.endswith(TEXT_SUFFIXES):
                    full = os.path.join(root, name)
                    yield os.path.relpath(full, REPO), full


def test_no_file_points_at_documents_outside_the_repository():
    found = []
    for relative, path in _repository_text_files():
        with open(path, encoding="utf-8", errors="replace") as handle:
            for number, line in enumerate(handle, 1):
                lowered = line.lower()
                for needle in OUTSIDE_DOCUMENTS:
                    if needle in lowered:
                        found.append(f"{relative}:{number}: {needle!r}")
                if SHARED_DATA in lowered and relative.split(os.sep)[0] not in SHARED_DATA_READERS:
                    found.append(f"{relative}:{number}: {SHARED_DATA!r} outside the tests and experiments")
    assert not found, ("state the fact here, or cite the thesis (Park 1990, Sec. / Table / Appendix) or a "
                       "docs/ page, instead of:\n" + "\n".join(found))
