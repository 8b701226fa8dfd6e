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

A cache entry shared by concurrent runs (a capture folder under ``--captures``, rendered or detected
by whichever run needs it first) takes :func:`entry_lock` instead: the same lock file, but a second
process waits for the first, then finds its work done (the caller re-checks the cache). It is
re-entrant within a thread, so a command that holds its folder's ``output_lock`` (``uwbench render
--out X``) still renders into X.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shlex
import sys
import threading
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
# (lock file, thread) -> how many locks of that thread hold it: entry_lock's re-entrance.
_HELD_BY_THREAD: dict[tuple[str, int], int] = {}


def _close_held_in_child() -> None:
    for fd in list(_HELD):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()
    _HELD_BY_THREAD.clear()


@contextlib.contextmanager
def _mark_held(path: Path) -> Iterator[None]:
    key = (str(path.resolve()), threading.get_ident())
    _HELD_BY_THREAD[key] = _HELD_BY_THREAD.get(key, 0) + 1
    try:
        yield
    finally:
        _HELD_BY_THREAD[key] -= 1
        if not _HELD_BY_THREAD[key]:
            del _HELD_BY_THREAD[key]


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
            with _mark_held(path):
                yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # no holder now; the file stays, so every writer locks the same inode
            _HELD.discard(fd)
            with contextlib.suppress(OSError):  # closing the descriptor below releases it in any case
                fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextlib.contextmanager
def entry_lock(folder: str | Path, what: str) -> Iterator[Path]:
    """Hold ``folder``'s write lock for the ``with`` block, waiting (not refusing) while another process holds it.

    For a cache entry several runs may fill (a capture under --captures): the waiter logs who it
    waits for (``what``: the work, e.g. "render sun2024"), and on its turn must re-check whether the
    holder already did the work. Re-entrant in a thread that holds the folder's output_lock or
    entry_lock already. Where flock is unavailable the block runs unlocked.
    """
    folder = Path(folder)
    path = folder / LOCK_NAME
    if fcntl is None or (folder.exists() and (str(path.resolve()), threading.get_ident()) in _HELD_BY_THREAD):
        yield path
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:  # a read-only folder (a shared or archived capture): nothing will be written there to guard
        log.debug("%s: no lock (%s)", path, exc.strerror or exc)
        yield path
        return
    try:
        if not _try_lock(fd, path):
            log.warning("%s: waiting for another uwbench using %s (%s)", what, folder, _holder_text(_read_all(fd)))
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError as exc:  # interrupted or unsupported: run unlocked rather than not at all
                log.warning("%s: cannot wait for the lock (%s); writing without the one-writer check", path, exc.strerror or exc)
        _HELD.add(fd)
        try:
            _write_holder(fd, f"{what}, for {shlex.join([Path(sys.argv[0]).name if sys.argv else 'python', *sys.argv[1:]])}")
            with _mark_held(path):
                yield path
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            _HELD.discard(fd)
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
