"""provenance.json's git record: the commit, and whether the code differs from it."""

import subprocess

from uwbench.bench.harness.provenance import git_state


def _git(repo, *args):
    subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True)


def test_a_run_rewriting_its_reports_is_not_dirty_but_a_code_change_is(tmp_path):
    repo = tmp_path / "repo"
    (repo / "reports").mkdir(parents=True)
    (repo / "pkg").mkdir()
    (repo / "reports" / "table.md").write_text("old\n")
    (repo / "pkg" / "code.py").write_text("X = 1\n")
    _git(repo, "init", "-q")
    _git(repo, "add", "-A")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    assert git_state(repo / "pkg")[1] is False
    (repo / "reports" / "table.md").write_text("new\n")  # what a run writes
    assert git_state(repo / "pkg")[1] is False
    (repo / "pkg" / "code.py").write_text("X = 2\n")  # what produced it
    assert git_state(repo / "pkg")[1] is True
