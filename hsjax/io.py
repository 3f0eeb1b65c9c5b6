"""Output files, written atomically (write to a temporary file in the same folder, then rename).

A run killed while writing therefore leaves the previous complete file in place, never a torn one.
"""

from __future__ import annotations

import csv
import errno
import io as _io
import json
import math
import os
import tempfile
import threading

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_with", "write_json", "write_npz", "write_csv", "ensure_writable_dir",
           "OutputError", "file_mode", "json_ready", "dumps"]

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (read without leaving it changed; threads serialised)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """The permission mode of every output file: read-write for its owner, readable as the
    process's umask allows (0o644 under the usual umask 022), whichever library wrote it."""
    return 0o666 & ~current_umask()


class OutputError(OSError):
    """The output folder cannot be used."""


def ensure_writable_dir(path, option: str = "--out") -> str:
    """Create ``path`` if needed and prove it is writable now (not after an hour of running);
    ``option`` names the folder's parameter in the error."""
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
        raise OutputError(f"{option}: cannot write to {path!r} ({exc.strerror or exc})") from None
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
        os.chmod(tmp, file_mode())  # mkstemp made it 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def json_ready(value):
    """``value`` with NumPy types made plain and every NaN or infinity made None, so that it
    serialises as strict JSON (which has no NaN token)."""
    if isinstance(value, dict):
        return {str(key): json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def dumps(obj, **kwargs) -> str:
    """Strict JSON text of ``obj`` (see :func:`json_ready`)."""
    return json.dumps(json_ready(obj), allow_nan=False, default=_json_default, **kwargs)


def atomic_write_with(path, write) -> None:
    """Atomically write ``path`` with ``write(temporary_path)`` (a library that writes files by
    name itself, like gsd): the temporary file in the same folder is renamed over ``path`` once
    complete, and removed on failure."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".tmp-{os.getpid()}-{threading.get_ident()}-{os.path.basename(path)}")
    try:
        write(tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path, obj) -> None:
    """Write ``obj`` as strict JSON (undefined numbers as null), atomically."""
    atomic_write_bytes(path, (dumps(obj, indent=2) + "\n").encode())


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
