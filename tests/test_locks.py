"""One writer per output folder: a second uwbench writing a folder another is writing is refused at once."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uwbench.bench.cli import main
from uwbench.core import locks
from uwbench.core.errors import UsageError
from uwbench.core.locks import LOCK_NAME, output_lock

from .synth import write_tiny_spec

ROOT = Path(__file__).resolve().parents[1]

TINY_SWEEP = """
scene = "sun2024"
source = "synthetic"
methods = ["truth"]
seeds = 1
[axes]
"views.water" = [6]
"views.air" = [4]
"""

HOLDER = """
import sys, time
from uwbench.core.locks import output_lock
with output_lock(sys.argv[1], sys.argv[2]):
    print("held", flush=True)
    time.sleep(120)
"""

REFUSAL = re.compile(r'another uwbench is writing this folder \(pid (\d+), "([^"]*)", since \d\d:\d\d:\d\d\); '
                     r"wait for it to finish or write elsewhere$")


def _start(code: str, *args: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = proc.stdout.readline()
    assert line.strip().startswith("held"), f"the holder did not take the lock: {line!r}"
    return proc


@contextlib.contextmanager
def held(folder: Path, command: str = "uwbench render tiny --out somewhere"):
    """Another process holding FOLDER's write lock for the block; SIGKILLed after it."""
    proc = _start(HOLDER, str(folder), command)
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != LOCK_NAME}


def _refusal(err: str, command: str, folder_named: str) -> re.Match:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and "Traceback" not in err, err
    prefix = f"uwbench {command}: error: {folder_named}: "
    assert lines[-1].startswith(prefix), lines[-1]
    m = REFUSAL.match(lines[-1][len(prefix):])
    assert m, lines[-1]
    return m


@pytest.fixture(scope="module")
def capture(tmp_path_factory, variant):
    """A rendered 2-view 160 x 90 capture (not detected)."""
    folder = tmp_path_factory.mktemp("locks")
    spec = Path(write_tiny_spec(folder, seed=3, water=2))
    assert main(["render", str(spec), "--out", str(folder / "cap"), "--quiet"]) == 0
    return spec, folder / "cap"


# --------------------------------------------------------------------------- the lock itself


def test_a_second_writer_is_refused_and_the_lock_file_names_the_holder(tmp_path):
    folder = tmp_path / "new" / "out"
    with held(folder, "uwbench render sun2024 --out captures/x") as proc:
        record = json.loads((folder / LOCK_NAME).read_text())
        assert record["pid"] == proc.pid and record["command"] == "uwbench render sun2024 --out captures/x"
        assert abs(record["since"] - time.time()) < 60
        with pytest.raises(UsageError) as exc, output_lock(folder, "uwbench sweep x"):
            pytest.fail("the second writer ran")
        text = str(exc.value)
        assert text.startswith(f"--out {folder}: ") and "\n" not in text
        m = REFUSAL.match(text[len(f"--out {folder}: "):])
        assert m and int(m.group(1)) == proc.pid and m.group(2) == "uwbench render sun2024 --out captures/x"


def test_in_one_process_the_second_lock_is_refused_and_the_first_released(tmp_path):
    with output_lock(tmp_path, "uwbench run ci") as path:
        inode = path.stat().st_ino
        with pytest.raises(UsageError, match="another uwbench is writing"), output_lock(tmp_path, "uwbench run ci"):
            pass
    # Released: the next writer takes it, on the same file (never deleted, so every writer locks one inode).
    with output_lock(tmp_path, "uwbench run ci") as path:
        assert path.stat().st_ino == inode


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    with held(tmp_path) as proc:
        with pytest.raises(UsageError):
            with output_lock(tmp_path, "uwbench render"):
                pass
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        with output_lock(tmp_path, "uwbench render") as path:
            assert json.loads(path.read_text())["pid"] == os.getpid()


def test_a_forked_child_does_not_keep_the_lock_of_a_killed_parent(tmp_path):
    """A worker forked while the lock is held must not keep the folder locked once its parent is killed."""
    code = """
import os, signal, sys, time
from uwbench.core.locks import output_lock
with output_lock(sys.argv[1], "uwbench sweep s"):
    child = os.fork()
    if child == 0:
        time.sleep(60)
        os._exit(0)
    print("held", child, flush=True)
    time.sleep(0.2)
    os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    child = int(proc.stdout.readline().split()[1])
    try:
        proc.wait()
        with output_lock(tmp_path, "uwbench sweep s"):
            pass
    finally:
        os.kill(child, signal.SIGKILL)


def test_a_file_system_without_locks_writes_unlocked_with_a_warning(tmp_path, monkeypatch, caplog):
    import errno
    import types

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(locks, "fcntl", types.SimpleNamespace(flock=no_locks, LOCK_EX=2, LOCK_NB=4, LOCK_UN=8))
    ran = []
    with output_lock(tmp_path, "uwbench render"):
        ran.append(True)
    assert ran and "without the one-writer check" in caplog.text


def test_the_command_line_is_the_users_where_uwbench_is_the_program(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/home/u/.venv/bin/uwbench", "render", "sun2024", "--out", "captures/my x"])
    assert locks.command_line("render") == "uwbench render sun2024 --out 'captures/my x'"
    monkeypatch.setattr(sys, "argv", ["/usr/bin/pytest", "-q"])
    assert locks.command_line("render") == "uwbench render (in pytest)"


# --------------------------------------------------------------------------- the commands that write a folder


def test_render_into_a_folder_another_writes_is_refused_and_runs_once_it_is_killed(capture, tmp_path, capsys):
    spec, _ = capture
    out = tmp_path / "cap"
    with held(out, "uwbench render other.toml --out cap") as proc:
        assert main(["render", str(spec), "--out", str(out), "--quiet"]) == 2
        m = _refusal(capsys.readouterr().err, "render", f"--out {out}")
        assert int(m.group(1)) == proc.pid and m.group(2) == "uwbench render other.toml --out cap"
        assert _snapshot(out) == {}  # nothing rendered
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert main(["render", str(spec), "--out", str(out), "--quiet"]) == 0
    assert (out / "truth.json").is_file()


def test_detect_in_a_capture_another_writes_is_refused_then_runs(capture, capsys):
    _, cap = capture
    before = _snapshot(cap)
    with held(cap, "uwbench render tiny.toml --out cap") as proc:
        assert main(["detect", str(cap), "--quiet"]) == 2
        m = _refusal(capsys.readouterr().err, "detect", str(cap))
        assert int(m.group(1)) == proc.pid
        assert _snapshot(cap) == before  # no observations.json written
    assert main(["detect", str(cap), "--quiet"]) == 0
    assert (cap / "observations.json").is_file()


def test_import_into_a_folder_another_writes_is_refused(tmp_path, capsys):
    (tmp_path / "water" / "cam0").mkdir(parents=True)
    with held(tmp_path, "uwbench import photos --board 9x6:25"):
        assert main(["import", str(tmp_path), "--board", "9x6:25", "--quiet"]) == 2
        _refusal(capsys.readouterr().err, "import", str(tmp_path))
    assert not (tmp_path / "capture.json").exists()


def test_a_sweep_into_a_folder_another_sweep_writes_is_refused_then_runs(tmp_path, capsys):
    sweep = tmp_path / "s.toml"
    sweep.write_text(TINY_SWEEP)
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.json").write_text('{"the other sweep": true}\n')
    before = _snapshot(out)
    with held(out, "uwbench sweep other.toml --out out") as proc:
        assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1", "--quiet"]) == 2
        m = _refusal(capsys.readouterr().err, "sweep", f"--out {out}")
        assert int(m.group(1)) == proc.pid and m.group(2) == "uwbench sweep other.toml --out out"
        assert _snapshot(out) == before  # nothing moved aside, nothing written
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert (out / "summary.csv").is_file()


@pytest.mark.parametrize("argv", [["run", "ci"], ["regress"]])
def test_run_and_regress_into_a_folder_another_writes_are_refused_before_any_work(tmp_path, capsys, monkeypatch, argv):
    from uwbench.bench.harness import experiments

    monkeypatch.setattr(experiments, "run", lambda *a, **k: pytest.fail("the experiment ran"))
    with held(tmp_path / "r"):
        assert main([*argv, "--out", str(tmp_path / "r"), "--captures", str(tmp_path / "c"), "--quiet"]) == 2
        _refusal(capsys.readouterr().err, argv[0], f"--out {tmp_path / 'r'}")


# --------------------------------------------------------------------------- shared cache entries: wait, then reuse

ENTRY_HOLDER = """
import sys, time
from pathlib import Path
from uwbench.core.locks import entry_lock
from uwbench.scenes.spec import load_spec
from uwbench.scenes.capture import render_capture
from uwbench.bench.rig.detect import detect_capture
spec, out, work = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
with entry_lock(out, "the holder's " + work):
    print("held", flush=True)
    if work == "render":
        render_capture(load_spec(spec), out, progress=False)
    else:
        detect_capture(out, progress=False)
    time.sleep(1.0)
"""


def test_a_render_another_run_is_making_is_waited_for_then_found_cached(capture, tmp_path, caplog):
    spec, _ = capture
    out = tmp_path / "captures" / "tiny"
    proc = _start(ENTRY_HOLDER, str(spec), str(out), "render")
    from uwbench.scenes.capture import render_capture
    from uwbench.scenes.spec import load_spec

    with caplog.at_level("WARNING", logger="uwbench.locks"):
        summary = render_capture(load_spec(str(spec)), out, progress=False)
    assert proc.wait(timeout=60) == 0  # it finished its render before this one went on
    assert summary["cached"] is True, summary
    assert any("waiting for another uwbench" in r.getMessage() and "the holder's render" in r.getMessage() for r in caplog.records)


def test_calibrate_waits_for_a_detection_in_progress_and_uses_its_corners(capture, tmp_path, capsys):
    spec, cap = capture
    work = tmp_path / "cap"
    import shutil

    shutil.copytree(cap, work)
    (work / "observations.json").unlink(missing_ok=True)
    proc = _start(ENTRY_HOLDER, str(spec), str(work), "detect")
    assert main(["calibrate", str(work), "--method", "zhang", "--set", "water", "--out", str(tmp_path / "z.json"), "--quiet"]) in (0, 1)
    assert proc.wait(timeout=60) == 0
    err = capsys.readouterr().err
    assert "detecting corners" not in err, err  # the holder's detection was fresh when calibrate's turn came
    assert (tmp_path / "z.json").is_file()


def test_entry_lock_is_reentrant_in_its_thread_and_runs_on_a_read_only_folder(tmp_path, monkeypatch):
    with output_lock(tmp_path, "uwbench render x --out y"), locks.entry_lock(tmp_path, "render x"):
        pass  # the command's own output_lock does not block its render
    ro = tmp_path / "ro"
    ro.mkdir()
    real_open = os.open

    def read_only(path, *args, **kwargs):
        if Path(path).parent == ro:
            raise OSError(30, "Read-only file system", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(locks.os, "open", read_only)
    with locks.entry_lock(ro, "detect ro") as path:  # a read-only capture is still read
        assert not path.exists()
