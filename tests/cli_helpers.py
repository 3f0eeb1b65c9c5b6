"""Helpers of the command-line tests: run ``hsjax`` in-process and read strict JSON."""

import contextlib
import io
import json

from hsjax.cli import main


def run_cli(argv):
    """``hsjax ARGV`` in this process: ``(exit code, stdout, stderr)``; a traceback on stderr
    fails the calling test (every error must be one line)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    assert "Traceback" not in err.getvalue(), err.getvalue()
    return code, out.getvalue(), err.getvalue()


def read_strict_json(path):
    """``path`` parsed as strict JSON: a NaN or Infinity token fails the calling test."""
    def refuse(token):
        raise AssertionError(f"{path}: non-standard JSON token {token}")

    with open(path) as handle:
        return json.load(handle, parse_constant=refuse)
