"""Atomic file writes and JSON: a crash never leaves a half-written file under its real name.

One implementation for every room. The umask is read without changing it (from /proc where the OS
allows): setting it, even briefly, would give a file created by another thread in that window (the
renderer's background thread writes captures) the wrong mode.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path

from .errors import DataError


def umask() -> int:
    """The process umask, read without changing it where the OS allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync, then rename.

    mkstemp creates its file 0600 whatever the umask; the result gets the mode a plain open() would
    give (0666 less the umask). An OSError names ``path`` (not the temp file), the file the user
    asked to write.
    """
    path = Path(path)
    # A rename over a device, pipe or socket would replace it by a regular file (as root, /dev/null
    # or /dev/full itself): only a regular file (or a link, which the rename replaces) is written over.
    if path.exists() and not path.is_symlink() and not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file (a device, pipe or socket)"
        raise DataError(f"cannot write {path}: it is {kind}; give the path of a new or regular file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        blocker = next((a for a in path.parents if a.exists() and not a.is_dir()), None)
        why = f"{blocker} is a file, not a folder" if blocker is not None else (exc.strerror or str(exc))
        raise type(exc)(exc.errno, f"cannot write {path}: {why}", str(path)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~umask())
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            raise type(exc)(exc.errno, f"cannot write {path}: {exc.strerror or exc}", str(path)) from None
        raise


def json_text(obj) -> str:
    """The project's JSON file text: indent 1, keys in the order given, a final newline."""
    return json.dumps(obj, indent=1, sort_keys=False) + "\n"


def atomic_write_json(path: str | Path, obj) -> None:
    atomic_write_bytes(path, json_text(obj).encode())


def read_json(path: str | Path):
    """Parsed JSON from ``path``; a DataError naming the file when it is not UTF-8 JSON.

    (json.JSONDecodeError and UnicodeDecodeError are both ValueErrors, but neither names the file.)
    """
    path = Path(path)
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a UTF-8 text file (corrupt or not JSON)") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


def jsonable(obj):
    """``obj`` with numpy types turned into JSON ones; non-finite floats become null."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
