"""Output files, written atomically (write to a temporary file in the same folder, then rename).

A run killed while writing therefore leaves the previous complete file in place, never a torn one.
"""

from __future__ import annotations

import csv
import io as _io
import errno
import json
import os
import tempfile

import numpy as np

__all__ = ["atomic_write_bytes", "write_json", "write_npz", "write_csv", "ensure_writable_dir",
           "OutputError"]


class OutputError(OSError):
    """The output folder cannot be used."""


def ensure_writable_dir(path) -> str:
    """Create ``path`` if needed and prove it is writable now (not after an hour of running)."""
    path = os.fspath(path)
    try:
        os.makedirs(path, exist_ok=True)
        # Unbuffered writes on a raw descriptor: a failed probe leaves no buffered bytes behind for
        # a file object's finaliser to flush (and fail on, with a traceback) at interpreter exit.
        fd, probe = tempfile.mkstemp(dir=path, prefix=".hsjax-probe-")
        try:
            left = memoryview(b"x" * 4096)
            while left:  # a short write is retried, so that the OS reports why (EFBIG, ENOSPC)
                written = os.write(fd, left)
                if written == 0:
                    raise OSError(errno.ENOSPC, "no space left for a 4 KiB probe file")
                left = left[written:]
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"--out: cannot write to {path!r} ({exc.strerror or exc})") from None
    return path


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=_json_default) + "\n").encode())


def write_npz(path, **arrays) -> None:
    buffer = _io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def write_csv(path, header, rows) -> None:
    buffer = _io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_bytes(path, buffer.getvalue().encode())


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
