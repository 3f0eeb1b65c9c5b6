"""Nothing lost (issue 5): outputs are written atomically, and an unusable output folder is an error
at start.

* A writer process is killed with SIGKILL while it rewrites a 40 MB ``.npz`` through
  :func:`hsjax.io.write_npz`, at several points inside the write: the file left behind is always a
  complete earlier (or the just-finished) generation. The same kill against a plain ``np.savez`` to
  the path tears the file, which shows the test can fail.
* ``--out`` that cannot be used (a path under /proc, an existing regular file, a read-only folder,
  a full disk simulated with RLIMIT_FSIZE) gives ``hsjax: error: --out: cannot write ...`` with exit
  status 2, before anything is compiled, with no traceback.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE = 5_000_000  # float64 entries: a 40 MB file, ~0.15 s per write with fsync on this machine

WRITER = r"""
import sys, numpy as np
sys.path.insert(0, {root!r})
from hsjax import io
path, naive = sys.argv[1], sys.argv[2] == "naive"
data = np.empty({size}, np.float64)
k = 0
while True:
    k += 1
    data.fill(k)
    print("start", k, flush=True)
    if naive:
        np.savez(path, data=data, generation=np.int64(k))
    else:
        io.write_npz(path, data=data, generation=np.int64(k))
    print("done", k, flush=True)
"""


def _kill_during_write(tmp_path, naive, fraction, name):
    """Start the writer, let two generations complete, kill it ``fraction`` of the way into the
    third write. Returns (path, last generation reported done, generation being written)."""
    path = tmp_path / name
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(root=ROOT, size=SIZE))
    proc = subprocess.Popen([sys.executable, str(script), str(path), "naive" if naive else "atomic"],
                            stdout=subprocess.PIPE, text=True)
    try:
        durations, started, done = [], None, 0
        while True:
            line = proc.stdout.readline()
            assert line, "writer exited early"
            word, k = line.split()
            k = int(k)
            if word == "start":
                started = time.perf_counter()
                if k == 3:
                    time.sleep(fraction * float(np.mean(durations)))
                    proc.send_signal(signal.SIGKILL)
                    proc.wait(timeout=30)
                    return path, done, k
            else:
                durations.append(time.perf_counter() - started)
                done = k
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def _load(path):
    """(generation, intact) of the file at path; intact means every array entry is right."""
    with np.load(path) as data:
        generation = int(data["generation"])
        values = data["data"]
        return generation, values.shape == (SIZE,) and bool(np.all(values == generation))


@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.95])
def test_sigkill_during_atomic_write_leaves_a_complete_file(tmp_path, fraction):
    path, done, writing = _kill_during_write(tmp_path, False, fraction, "final.npz")
    generation, intact = _load(path)
    assert intact and generation in (done, writing), (generation, done, writing)
    # only the complete file and possibly the killed writer's temporary file remain
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("final.npz", "writer.py"))
    assert all(name.startswith(".tmp-") for name in leftovers), leftovers


def test_sigkill_tears_a_plain_savez(tmp_path):
    """Control: the same kills against a non-atomic writer do tear the file (so the test above
    would catch a non-atomic write_npz)."""
    torn = 0
    for fraction in (0.3, 0.5, 0.7):
        path, done, writing = _kill_during_write(tmp_path, True, fraction, f"naive-{fraction}.npz")
        try:
            generation, intact = _load(path)
        except (zipfile.BadZipFile, ValueError, OSError, KeyError, EOFError):
            intact = False
        torn += not intact
    assert torn >= 1


# ----------------------------------------------------------------------------- unusable --out
GOOD_SCENE = "n = 10\nbox = [3.0, 3.0, 5.0]\ndiameter = 0.3\n[[protocol]]\nkind = \"sample\"\nsweeps = 10\n"


def _cli(argv):
    from hsjax import run
    from hsjax.cli import main

    err = io.StringIO()
    traced = run.TRACE_COUNTER["chunk"]
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue(), run.TRACE_COUNTER["chunk"] - traced


def _unusable_folders(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    folders = {"under /proc": "/proc/hsjax-no-such-folder/out", "an existing file": str(a_file),
               "below a file": str(a_file / "sub")}
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "read-only"
        ro.mkdir()
        ro.chmod(0o500)
        folders["read-only"] = str(ro / "out")
    return folders


def test_unusable_out_folder_is_an_error_at_start(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(GOOD_SCENE)
    for label, folder in _unusable_folders(tmp_path).items():
        for argv in (["run", str(scene), "--out", folder, "--no-progress"],
                     ["pour", "--n", "10", "--out", folder, "--no-progress"]):
            code, err, traced = _cli(argv)
            assert code == 2 and "--out: cannot write" in err, (label, argv[0], err)
            assert "Traceback" not in err and traced == 0, (label, argv[0])


FULL_DISK = r"""
import resource, signal, sys
sys.path.insert(0, {root!r})
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))
{body}
"""


def test_full_disk_is_an_error_at_start(tmp_path):
    """A disk that takes no more than 1 kB (RLIMIT_FSIZE): the 4 kB probe of ensure_writable_dir
    fails at once with a clear OutputError."""
    body = ("from hsjax import io\n"
            "try:\n    io.ensure_writable_dir(sys.argv[1])\n"
            "except io.OutputError as exc:\n    print(exc); sys.exit(2)\n")
    script = tmp_path / "full.py"
    script.write_text(FULL_DISK.format(root=ROOT, body=body))
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "out")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "--out: cannot write" in proc.stdout, (proc.stdout, proc.stderr)
    assert "File too large" in proc.stdout


@pytest.mark.slow
def test_full_disk_through_the_cli(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(GOOD_SCENE)
    body = "from hsjax.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    script = tmp_path / "full_cli.py"
    script.write_text(FULL_DISK.format(root=ROOT, body=body))
    proc = subprocess.run([sys.executable, str(script), "run", str(scene), "--out", str(tmp_path / "out"),
                           "--no-progress"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "--out: cannot write" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
