"""The benchmark suite and its leaderboard: the frozen task list, built-in runs scored as submissions
are, a submission beside them in one table."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from uwbench.bench.cli import main
from uwbench.bench.harness import suite
from uwbench.bench.harness.leaderboard import headline_value, load_scores, write_leaderboard
from uwbench.bench.harness.submission import score_submission
from uwbench.core.errors import DataError, UsageError

from .bundle_scenes import mono_spec, stereo_spec

# The digest of uwbench-suite/1's task list. A suite version is frozen: scores on it compare across
# uwbench versions only while its tasks stay what they were. Changing a task means a new version.
SUITE_V1_DIGEST = "f5e109c131406f8e54d439ff20aa28bf8e57bf26a961a551830daab6d5798ffd"


def _digest(tasks) -> str:
    return hashlib.sha256(repr(tuple(tasks)).encode()).hexdigest()


def test_suite_v1_is_frozen():
    assert _digest(suite.SUITE_V1) == SUITE_V1_DIGEST, (
        "uwbench-suite/1's tasks changed: a frozen suite's scores would no longer compare; add uwbench-suite/2 instead")
    kinds = {(t.kind, "tilt" in t.port) for t in suite.SUITE_V1}
    assert {("mono", False), ("mono", True), ("stereo", True), ("stereo", False)} <= kinds
    assert {t.condition for t in suite.SUITE_V1} == {"clean", "tank"}
    assert len({t.name for t in suite.SUITE_V1}) == len(suite.SUITE_V1)
    for t in suite.SUITE_V1:  # a task's name never names its preset (a preset file holds the answer)
        assert t.preset not in t.name


def test_unknown_suite_tasks_and_methods_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="--suite uwbench-suite/9"):
        suite.suite_tasks("uwbench-suite/9")
    with pytest.raises(UsageError, match="--tasks: nope not in uwbench-suite/1"):
        suite.suite_tasks(only=["nope"])
    with pytest.raises(UsageError, match="--methods: nope"):
        suite.run_suite(tmp_path, tasks=["mono-axial"], method_names=["nope"])


@pytest.fixture(scope="module")
def results(tmp_path_factory, mono_bundle, stereo_bundle):
    """A two-task suite of the bundle tests' small scenes (their renders cached), scored for zhang, sun_ga and refractive_ba."""
    root = tmp_path_factory.mktemp("suite")
    tasks = [suite.SuiteTask("small-mono", mono_spec(), "clean", 1.0, None, "mono", "tilted port"),
             suite.SuiteTask("small-stereo", stereo_spec(), "clean", 1.0, None, "stereo", "tilted ports")]
    captures = mono_bundle["captures"]
    timings = suite.run_suite(root / "results", tasks=tasks, method_names=["zhang", "sun_ga", "refractive_ba"],
                              captures=captures, progress=False,
                              method_options={"sun_ga": {"generations": 5, "population": 8}})  # the GA short: seconds, not minutes
    return root, timings, captures


def test_builtin_runs_are_scored_as_submissions_are(results):
    root, timings, captures = results
    res = root / "results"
    assert set(timings["export_s"]) == {"small-mono", "small-stereo"}
    rec = json.loads((res / "small-stereo" / "refractive_ba.score.json").read_text())
    assert rec["schema"] == suite.SCORE_SCHEMA and rec["kind"] == "stereo" and rec["converged"] is True
    # The same file through `uwbench score`'s own path gives the same rows.
    again = score_submission(res / "bundles" / "small-stereo", res / "small-stereo" / "refractive_ba.calibration.json",
                             fmt="uwbench", captures=captures, label="refractive_ba")
    assert again == rec["rows"]
    # sun_ga (one camera only) declines the rig, with its reason, for each of its GA seeds.
    declined = [json.loads(p.read_text()) for p in (res / "small-stereo").glob("sun_ga-seed*.score.json")]
    assert len(declined) == len(suite.GA_SEEDS) and all(not d["converged"] and d["reason"].startswith("MethodError") for d in declined)


def test_the_leaderboard_puts_a_submission_beside_the_builtins(results, tmp_path, capsys):
    root, _, captures = results
    res = root / "results"
    # A submission: zhang's calibration of the mono task, written by cv2.FileStorage as an OpenCV script would.
    cal = json.loads((res / "small-mono" / "zhang.calibration.json").read_text())
    yml = tmp_path / "mine.yml"
    fs = cv2.FileStorage(str(yml), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.asarray(cal["cameras"][0]["K"], float))
    fs.write("distortion_coefficients", np.asarray(cal["cameras"][0]["dist"], float).reshape(1, -1))
    fs.write("image_width", int(cal["cameras"][0]["image_size"][0]))
    fs.write("image_height", int(cal["cameras"][0]["image_size"][1]))
    fs.release()
    assert main(["score", str(res / "bundles" / "small-mono"), str(yml), "--label", "my-opencv", "--captures", str(captures),
                 "--out", str(tmp_path / "mine.csv"), "--results", str(res)]) == 0
    out = tmp_path / "board"
    assert main(["leaderboard", str(res), "--out", str(out)]) == 0
    text = (out / "leaderboard.md").read_text()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| method")}
    assert set(rows) == {"zhang", "sun_ga", "refractive_ba", "my-opencv (submitted)"}
    # The submission is zhang's own cameras: its cell equals zhang's.
    assert rows["my-opencv (submitted)"][0] == rows["zhang"][0] and rows["my-opencv (submitted)"][1] == "—"
    assert rows["sun_ga"][1] == "declined" and "sun_ga on small-stereo: MethodError" in text
    records = load_scores(res)
    ba = next(r for r in records if r["method"] == "refractive_ba" and r["task"] == "small-stereo")
    assert rows["refractive_ba"][1] != "—" and float(rows["refractive_ba"][1]) == pytest.approx(headline_value(ba["rows"], "stereo"), rel=0.05)
    assert (out / "leaderboard.csv").read_text().count("\n") > 10 and json.loads((out / "provenance.json").read_text())["scores"]


def test_a_foreign_score_file_is_an_error_naming_it(tmp_path):
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "x.score.json").write_text(json.dumps({"schema": "other/1"}))
    with pytest.raises(DataError, match=r"x.score.json: schema"):
        write_leaderboard(tmp_path, tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"no \*.score.json here"):
        load_scores(tmp_path / "empty")


def test_calibrating_a_bundle_uses_its_train_views_and_leaves_it_intact(results, tmp_path, capsys):
    root, _, captures = results
    bundle = root / "results" / "bundles" / "small-mono"
    meta = json.loads((bundle / "bundle.json").read_text())
    out = tmp_path / "z.json"
    assert main(["calibrate", str(bundle), "--method", "zhang", "--set", "water", "--out", str(out), "--quiet"]) == 0
    assert "a task bundle; calibrating on its train views" in capsys.readouterr().err
    cal = json.loads(out.read_text())
    assert len(cal["views"]["water"]) == len(meta["train"]["water"])  # the held-out views were not calibrated on
    rows = score_submission(bundle, out, captures=captures)  # the bundle still verifies: nothing re-detected
    assert any(r["split"] == "held_out" and r["metric"] == "reprojection_px" for r in rows)
