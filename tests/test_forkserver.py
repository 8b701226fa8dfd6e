"""uwbench.bench.runtime.forkserver: local workers forked from one warm server that has the jobs' modules loaded."""

import multiprocessing
import os
import sys

import pytest

from uwbench.bench.runtime import forkserver
from uwbench.bench.runtime.executor import JobPool

pytestmark = pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods()
                                or not os.path.isdir("/proc/self/task"), reason="needs a fork server and /proc")


def _origin():
    return os.getppid(), "uwbench.methods.sun_ga" in sys.modules, "pandas" in sys.modules


def test_local_workers_are_forks_of_a_one_thread_server_that_has_the_jobs_modules(monkeypatch):
    monkeypatch.delenv(forkserver.ENV, raising=False)
    with JobPool(workers=2) as pool:
        origins = list(pool.client().run(_origin).values())
    parents = {parent for parent, _, _ in origins}
    assert len(origins) == 2 and len(parents) == 1  # both forks of one process...
    (server,) = parents
    with open(f"/proc/{server}/cmdline") as f:
        assert "multiprocessing.forkserver" in f.read()  # ...the fork server, not this process
    # Forking is safe from a process with one thread: no preloaded module may start one.
    assert os.listdir(f"/proc/{server}/task") == [str(server)]
    # Loaded before the worker ran anything (this test module imports no calibrator); pandas
    # (whose pyarrow starts a thread) is not preloaded.
    assert all(loaded for _, loaded, _ in origins)
    assert not any(pandas for _, _, pandas in origins)


def test_uwbench_worker_start_spawn_spawns_the_workers_from_this_process(monkeypatch):
    monkeypatch.setenv(forkserver.ENV, "spawn")
    with JobPool(workers=2) as pool:
        origins = list(pool.client().run(_origin).values())
    assert [parent for parent, _, _ in origins] == [os.getpid()] * 2
    assert not any(loaded for _, loaded, _ in origins)  # a fresh interpreter: the job imports what it uses
    monkeypatch.setenv(forkserver.ENV, "fork")
    with pytest.raises(ValueError, match=r"\$UWBENCH_WORKER_START='fork'.*'spawn'"):
        forkserver.start_method()


def _cwd_and_mark():
    return os.path.realpath(os.getcwd()), os.environ.get("UWBENCH_TEST_MARK")


def test_a_forked_worker_runs_in_the_working_directory_and_environment_its_cluster_started_in(tmp_path, monkeypatch):
    monkeypatch.delenv(forkserver.ENV, raising=False)
    with JobPool(workers=2):  # the fork server runs before the directory and the variable change
        pass
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("UWBENCH_TEST_MARK", "set after the server started")
    with JobPool(workers=2) as pool:
        seen = list(pool.client().run(_cwd_and_mark).values())
    assert seen == [(os.path.realpath(tmp_path), "set after the server started")] * 2


def test_client_state_puts_back_the_clients_directory_path_and_environment_but_the_nannys_variables(tmp_path, monkeypatch):
    monkeypatch.setenv("UWBENCH_TEST_MARK", "client")
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    monkeypatch.delenv("UWBENCH_TEST_SERVER_ONLY", raising=False)
    state = forkserver.ClientState(keep={"OMP_NUM_THREADS"})
    # What a fork of the server starts with: another directory, sys.path and environment.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", ["/the/server/path"])
    monkeypatch.setenv("UWBENCH_TEST_MARK", "server")
    monkeypatch.setenv("UWBENCH_TEST_SERVER_ONLY", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # set by the nanny for its worker
    state.setup(worker=None)
    assert os.getcwd() == state.cwd != str(tmp_path)
    assert sys.path == state.sys_path != ["/the/server/path"]
    assert os.environ["UWBENCH_TEST_MARK"] == "client"
    assert "UWBENCH_TEST_SERVER_ONLY" not in os.environ
    assert os.environ["OMP_NUM_THREADS"] == "1"


def test_a_changed_source_file_makes_the_next_cluster_spawn_its_workers(monkeypatch):
    monkeypatch.delenv(forkserver.ENV, raising=False)
    assert forkserver.start_method() == "forkserver"
    stamp = forkserver.source_stamp()
    assert {os.path.join(pkg, "__init__.py") for pkg in ("bench", "methods", "scenes")} <= \
        {os.path.join(*p.split(os.sep)[-2:]) for p, _, _ in stamp}
    (path, mtime, size), rest = stamp[0], stamp[1:]
    monkeypatch.setattr(forkserver, "source_stamp", lambda: ((path, mtime + 1, size),) + rest)
    assert forkserver.start_method() == "spawn"


def test_a_module_that_fails_to_import_is_left_to_its_job_and_the_rest_load(tmp_path, monkeypatch):
    (tmp_path / "uwbench_test_broken.py").write_text("raise RuntimeError('broken on import')\n")
    (tmp_path / "uwbench_test_fine.py").write_text("VALUE = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    failed = forkserver.load_modules(["uwbench_test_broken", "uwbench_test_missing_x", "uwbench_test_fine"])
    assert failed == {"uwbench_test_broken": "RuntimeError: broken on import",
                      "uwbench_test_missing_x": "ModuleNotFoundError: No module named 'uwbench_test_missing_x'"}
    assert sys.modules["uwbench_test_fine"].VALUE == 1 and "uwbench_test_broken" not in sys.modules
