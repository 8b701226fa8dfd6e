"""One writer per output folder: an exclusive lock on FOLDER/.uwbench.lock while a command writes there.

Two commands writing one folder at once (two sweeps into one --out, two renders of different specs
into one capture) would each finish with exit 0 while one silently wins or moves the other's results
aside. :func:`output_lock` refuses the second at once with a :class:`~uwbench.core.errors.UsageError`
naming the first (its pid, command line and start time, which the holder writes into the lock file).

The lock is a non-blocking ``fcntl.flock``: the kernel drops it when its process ends, however it
ends (SIGKILL included), so a dead run never leaves a stale lock behind. The lock file itself is
never deleted: deleting it would let a later process lock a new file (a new inode) while an older one
still holds the old, and both would write. Where ``fcntl`` does not exist (Windows) the lock does
nothing. Readers take no lock.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shlex
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from uwbench.core.errors import UsageError

try:
    import fcntl
except ImportError:  # Windows: no flock; the lock does nothing there
    fcntl = None

LOCK_NAME = ".uwbench.lock"
log = logging.getLogger("uwbench.locks")

# The descriptors this process holds locks through. A forked child (a worker, a fork server) closes
# its copies, so that a child outliving a killed parent does not keep the folder locked.
_HELD: set[int] = set()


def _close_held_in_child() -> None:
    for fd in list(_HELD):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_held_in_child)


def command_line(command: str) -> str:
    """This process's command line as the user typed it, for the lock's message (``uwbench render ...``).

    ``command`` names it where the process is not the ``uwbench`` program (``main([...])`` called from
    Python, a test): then the interpreter's own argv would name pytest or the script, not the command.
    """
    prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    if prog in ("uwbench", "uwbench.exe", "__main__.py") and command in sys.argv[1:]:
        return shlex.join(["uwbench", *sys.argv[1:]])
    return f"uwbench {command} (in {prog or 'python'})"


def _holder_text(raw: str) -> str:
    """The holder the lock file names, for the refusal: ``pid 1234, "uwbench render ...", since 10:41:07``."""
    try:
        info = json.loads(raw)
        pid, command, since = int(info["pid"]), str(info["command"]), float(info["since"])
    except (ValueError, TypeError, KeyError):  # the holder has not written it yet (it does at once)
        return "its pid not written yet"
    fmt = "%H:%M:%S" if time.strftime("%Y-%m-%d", time.localtime(since)) == time.strftime("%Y-%m-%d") else "%Y-%m-%d %H:%M:%S"
    return f"pid {pid}, {json.dumps(command)}, since {time.strftime(fmt, time.localtime(since))}"


def _read_all(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    return b"".join(chunks).decode("utf-8", "replace")


def _write_holder(fd: int, command: str) -> None:
    data = (json.dumps({"pid": os.getpid(), "command": command, "since": time.time()}) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)


def _try_lock(fd: int, path: Path) -> bool:
    """Take the exclusive lock without waiting: False where another process holds it. A file system
    without locks (some network mounts) is warned about and taken as unlocked: True."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return False
        log.warning("%s: cannot lock (%s); writing without the one-writer check", path, exc.strerror or exc)
    return True


@contextlib.contextmanager
def output_lock(folder: str | Path, command: str, *, flag: str | None = "--out") -> Iterator[Path]:
    """Hold the exclusive write lock of ``folder`` (created if missing) for the ``with`` block.

    ``command``: the holder's command line, written into the lock file for a refused second writer's
    message. ``flag``: how the message names the folder (``--out DIR``; None for a positional folder).
    Raises UsageError (exit 2) at once, without waiting, where another process holds the lock.
    Yields the lock file's path. Where flock is unavailable (Windows, or a file system without locks)
    the block runs unlocked.
    """
    folder = Path(folder)
    if fcntl is None:
        yield folder / LOCK_NAME
        return
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)  # never O_TRUNC: the holder's record stays readable
    try:
        if not _try_lock(fd, path):
            named = f"{flag} {folder}" if flag else str(folder)
            raise UsageError(f"{named}: another uwbench is writing this folder ({_holder_text(_read_all(fd))}); "
                             "wait for it to finish or write elsewhere")
        _HELD.add(fd)
        try:
            _write_holder(fd, command)
            yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # no holder now; the file stays, so every writer locks the same inode
            _HELD.discard(fd)
            with contextlib.suppress(OSError):  # closing the descriptor below releases it in any case
                fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
