"""Calibrators from outside uwbench: entry-point plugins, ``--method package.module:callable``, the public
API, and a user's CI gate (``uwbench regress --method``).

The plugin package is written into a temporary folder with a ``.dist-info`` beside it, as
``pip install --target`` would leave it, and put on the PYTHONPATH of the subprocesses that run the
command line only: the test process never imports it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from uwbench import methods

from .conftest import slow_reduced
from .synth import observations, spec_with, write_tiny_spec

DIST = "theirpkg"
VERSION = "0.1.0"
# name -> value: the good plugin, one shadowing a built-in, and three broken ones.
ENTRY_POINTS = {
    "theirs": "theirpkg.calib",
    "zhang": "theirpkg.calib",
    "theirs_raising": "theirpkg.raising",
    "broken_import": "theirpkg.broken_import",
    "broken_attr": "theirpkg.lacks_calibrate",
}

CALIB = '''\
"""zhang under water with its focal length scaled by FX_SCALE: a calibrator outside uwbench."""

from uwbench import methods
from uwbench.api import Calibration, Option, method_entry

NAME = "theirs"
SUMMARY = "their calibrator: a pinhole fitted under water"
ASSUMPTIONS = "a pinhole camera"
OPTIONS = {"dist_terms": Option(5, "distortion terms", choices=(0, 1, 2, 4, 5))}
FX_SCALE = 1.0


@method_entry(NAME, OPTIONS)
def calibrate(obs, *, dist_terms=5):
    fit = methods.get("zhang").calibrate(obs, set="water", dist_terms=dist_terms)
    if not fit.converged:
        return fit
    for cam in fit.cameras:
        cam.K[0, 0] *= FX_SCALE
    return Calibration(NAME, {}, fit.cameras, fit.views)


def plain(obs, **options):
    """A bare function: zhang's cameras and poses, nothing else."""
    fit = methods.get("zhang").calibrate(obs, set="water")
    return Calibration("plain", {}, fit.cameras, fit.views)


def returns_none(obs, **options):
    return None
'''

RAISING = '''\
from uwbench.api import Option, method_entry

NAME, SUMMARY, ASSUMPTIONS = "theirs_raising", "raises", "none"
OPTIONS = {}


@method_entry(NAME, OPTIONS)
def calibrate(obs):
    raise RuntimeError("their solver blew up")
'''


def _write_plugin(site: Path) -> None:
    pkg = site / "theirpkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "calib.py").write_text(CALIB)
    (pkg / "raising.py").write_text(RAISING)
    (pkg / "broken_import.py").write_text("import theirpkg_missing_dependency\n")
    (pkg / "lacks_calibrate.py").write_text('NAME = "broken_attr"\nSUMMARY = ASSUMPTIONS = ""\nOPTIONS = {}\n')
    info = site / f"{DIST}-{VERSION}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {DIST}\nVersion: {VERSION}\n")
    (info / "entry_points.txt").write_text("[uwbench.methods]\n" + "".join(f"{k} = {v}\n" for k, v in ENTRY_POINTS.items()))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("plugins")
    _write_plugin(root / "site")
    _, obs = observations(spec_with("sun2024-tilted", water=8, air=6), noise_px=0.1)
    (root / "observations.json").write_text(json.dumps(obs))
    write_tiny_spec(root, seed=3, water=6)
    return root / "site"


def _uwbench(site: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`uwbench ARGS` in a subprocess that sees the plugin (cwd: the folder above the plugin's site)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    return subprocess.run([sys.executable, "-m", "uwbench.bench.cli", *args], cwd=site.parent, env=env, capture_output=True,
                          text=True, timeout=timeout)


RUN_MANY = """
import contextlib, io, json, sys
from uwbench.bench.cli import main
results = []
for args in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(args)
    results.append([rc, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""


def _uwbench_many(site: Path, *runs: list[str]) -> list[tuple[int, str, str]]:
    """(exit code, stdout, stderr) of each `uwbench ARGS`, run one after the other in one subprocess
    that sees the plugin (one interpreter start for all)."""
    env = {**os.environ, "PYTHONPATH": str(site)}
    done = subprocess.run([sys.executable, "-c", RUN_MANY, json.dumps(list(runs))], cwd=site.parent, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return [tuple(r) for r in json.loads(done.stdout.splitlines()[-1])]


def _python(site: Path, code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=site.parent, env=env, capture_output=True,
                          text=True, timeout=120)


def test_the_public_api_is_the_internal_objects():
    """uwbench.api re-exports, under its own names, exactly the objects the built-in methods use."""
    import uwbench.api as api
    from uwbench.core.errors import UwbenchError
    from uwbench.methods import calibration, camera, entry, errors, flatport, observations, residuals

    internal = {
        "Board": observations.Board, "Observations": observations.Observations, "load_observations": observations.load_observations,
        "Calibration": calibration.Calibration, "CameraModel": camera.CameraModel, "Pose": camera.Pose, "Port": flatport.Port,
        "project": flatport.project, "backproject": flatport.backproject, "Option": entry.Option, "method_entry": entry.method_entry,
        "MethodError": errors.MethodError, "ModelError": errors.ModelError, "OptionError": errors.OptionError,
        "ObservationsError": errors.ObservationsError, "UwbenchError": UwbenchError,
        "estimate_rig_pose": residuals.estimate_rig_pose, "residual_stats": residuals.residual_stats,
    }
    assert sorted(api.__all__) == sorted(internal)
    for name in api.__all__:
        assert getattr(api, name) is internal[name], name


def test_listing_reads_the_metadata_and_get_imports(site):
    """available() lists the plugin after the built-ins without importing it; get() imports it; a plugin
    named like a built-in is refused with one warning line and the built-in kept."""
    done = _python(site, """
        import json, sys
        from uwbench import methods
        names = methods.available()
        before = "theirpkg" in sys.modules
        m = methods.get("theirs")
        z = methods.get("zhang")
        print(json.dumps({"names": names, "imported_by_listing": before, "imported_by_get": "theirpkg.calib" in sys.modules,
                          "NAME": m.NAME, "options": sorted(m.calibrate.OPTIONS), "zhang": z.__name__,
                          "origin": methods.origin("theirs")}))
    """)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    builtins = methods.builtin()
    assert out["names"][:len(builtins)] == builtins
    assert out["names"][len(builtins):] == ["theirs", "theirs_raising", "broken_import", "broken_attr"]
    assert not out["imported_by_listing"] and out["imported_by_get"]
    assert (out["NAME"], out["options"], out["zhang"]) == ("theirs", ["dist_terms", "held_out"], "uwbench.methods.zhang")
    assert out["origin"] == f"entry point theirs = theirpkg.calib of distribution {DIST} {VERSION}"
    warnings = [line for line in done.stderr.splitlines() if "refused" in line]
    assert len(warnings) == 1 and "zhang" in warnings[0] and "built-in" in warnings[0], done.stderr


def test_uwbench_methods_lists_plugins_with_their_origin_and_survives_broken_ones(site):
    done = _uwbench(site, "methods")
    assert done.returncode == 0, done.stderr
    text = done.stdout
    for name in methods.builtin():
        assert f"\n{name}: " in f"\n{text}", name
    assert "theirs: their calibrator: a pinhole fitted under water" in text
    assert f"from: entry point theirs = theirpkg.calib of distribution {DIST} {VERSION} (" in text
    assert str(site / "theirpkg" / "calib.py") in text
    assert "zhang: pinhole" in text and text.count("\nzhang: ") + text.startswith("zhang: ") == 1  # the built-in, once
    for broken, why in (("broken_import", "cannot import theirpkg.broken_import"), ("broken_attr", "lacks calibrate")):
        lines = [line for line in done.stderr.splitlines() if f"method {broken}:" in line]
        assert len(lines) == 1 and why in lines[0], done.stderr
        assert f"\n{broken}: " not in text


def test_calibrate_runs_an_entry_point_plugin_and_a_bare_callable(site, tmp_path):
    obs = site.parent / "observations.json"
    out = tmp_path / "theirs.json"
    (rc, _, err), (rc_plain, _, err_plain) = _uwbench_many(
        site, ["calibrate", str(obs), "--method", "theirs", "--opt", "held_out=last:2", "--out", str(out)],
        ["calibrate", str(obs), "--method", "theirpkg.calib:plain", "--opt", "held_out=last:2"])
    assert rc == 0, err
    theirs = json.loads(out.read_text())
    ours = methods.get("zhang").calibrate(str(obs), set="water", held_out="last:2")
    assert theirs["method"] == "theirs" and theirs["converged"] and theirs["held_out"] == {"water": [6, 7]}
    np.testing.assert_allclose(theirs["cameras"][0]["K"], ours.cameras[0].K, rtol=1e-9)  # FX_SCALE 1: zhang's fit
    assert theirs["residuals"]["held_out"]["n_corners"] == ours.residuals["held_out"]["n_corners"] > 0

    assert rc_plain == 0, err_plain
    plain = json.loads((site.parent / "calibration_theirpkg.calib_plain.json").read_text())  # the spec's ':' made file-safe
    np.testing.assert_allclose(plain["cameras"][0]["K"], ours.cameras[0].K, rtol=1e-9)
    assert plain["held_out"] == {"water": [6, 7]} and plain["residuals"]["held_out"]["n_corners"] > 0  # method_entry held them out

    done = _python(site, """
        from uwbench import methods
        m = methods.get("theirpkg.calib:plain")
        print(m.NAME, "|", m.SUMMARY, "|", sorted(m.OPTIONS), sorted(m.calibrate.OPTIONS))
    """)
    assert done.stdout.strip() == "theirpkg.calib:plain | A bare function: zhang's cameras and poses, nothing else. | [] ['held_out']"


BROKEN = {  # --method -> what its one-line error says
    "broken_import": "method broken_import: cannot import theirpkg.broken_import (ModuleNotFoundError",
    "broken_attr": "method broken_attr: module theirpkg.lacks_calibrate lacks calibrate",
    "theirs_raising": "method theirs_raising: calibrate raised RuntimeError: their solver blew up",
    "theirpkg.calib:nope": "method theirpkg.calib:nope: theirpkg.calib has no attribute 'nope'",
    "theirpkg.calib:returns_none": "method theirpkg.calib:returns_none: calibrate returned a NoneType, not a uwbench.api.Calibration",
    "nosuchpkg.calib": "method nosuchpkg.calib: cannot import nosuchpkg.calib",
}


def test_a_broken_plugin_is_one_line_naming_it_exit_2(site, tmp_path):
    obs = str(site.parent / "observations.json")
    runs = [["calibrate", obs, "--method", m, "--out", str(tmp_path / f"{i}.json")] for i, m in enumerate(BROKEN)]
    runs.append(["regress", "--method", "broken_import", "--baseline", str(tmp_path / "b.json"), "--update",
                 "--captures", str(tmp_path / "captures")])
    results = _uwbench_many(site, *runs)
    for (method, why), (rc, _, err) in zip([*BROKEN.items(), ("broken_import", BROKEN["broken_import"])], results):
        assert rc == 2, (method, err)
        *warnings, error = err.splitlines()  # the shadowing entry point's warning (the first run), then the one-line error
        assert error.startswith(("uwbench calibrate: error: ", "uwbench regress: error: ")) and why in error, err
        assert all("entry point zhang = theirpkg.calib" in w and "refused" in w for w in warnings), err
    assert not list(tmp_path.iterdir())  # nothing written, nothing rendered


def test_the_gate_passes_then_fails_when_the_plugin_gets_worse(site, tmp_path):
    """regress --method writes a baseline, passes against it, and fails (exit 1) once the plugin's code
    makes it worse: the calibration cache key covers the plugin's source, so no stale result is served."""
    spec = str(site.parent / "tiny3.toml")
    common = ["regress", "--method", "theirs", "--spec", spec, "--baseline", str(tmp_path / "ci" / "uwbench.json"),
              "--captures", str(tmp_path / "captures"), "--out", str(tmp_path / "out"), "--workers", "1", "--quiet"]
    (rc, _, err), (rc_again, out, err_again) = _uwbench_many(site, [*common, "--update"], common)
    assert rc == 0, err
    assert rc_again == 0 and "no regression" in out, (out, err_again)
    baseline = json.loads((tmp_path / "ci" / "uwbench.json").read_text())
    assert baseline["gate"] == {"method": "theirs", "options": {}, "scenes": ["tiny"]}
    gated = {v["metric"] for v in baseline["values"]}
    assert {"converged", "fx_error_px", "reprojection_px@held_out"} <= gated and {v["method"] for v in baseline["values"]} == {"theirs"}

    calib = site / "theirpkg" / "calib.py"
    original = calib.read_text()
    try:
        calib.write_text(original.replace("FX_SCALE = 1.0", "FX_SCALE = 1.02"))
        done = _uwbench(site, *common)
    finally:
        calib.write_text(original)
    assert done.returncode == 1, (done.stdout, done.stderr)
    worse = [line for line in done.stdout.splitlines() if line.rstrip().endswith("worse")]
    assert any("fx_error_px" in line for line in worse), done.stdout
    assert len(list((tmp_path / "captures" / ".calibrations").glob("theirs-*.json"))) == 2  # one entry per plugin code


def test_the_gate_refuses_another_methods_baseline_before_rendering(tmp_path, capsys):
    from uwbench.bench.cli import main
    from uwbench.bench.harness import regress

    spec = write_tiny_spec(tmp_path)
    path = tmp_path / "b.json"
    now = [{"scene": "tiny", "method": "zhang", "metric": "converged", "value": 1.0}]
    path.write_text(json.dumps({**regress.make_baseline(now, {}), "gate": {"method": "other", "options": {}, "scenes": ["tiny"]}}))
    captures = str(tmp_path / "captures")
    assert main(["regress", "--method", "zhang", "--spec", spec, "--baseline", str(path), "--captures", captures]) == 1
    assert "gate.method: the baseline gates 'other', this run 'zhang'" in capsys.readouterr().err
    assert main(["regress", "--method", "zhang", "--spec", spec, "--baseline", str(regress.DEFAULT_BASELINE),
                 "--captures", captures]) == 1
    assert "gate: missing; this is the ci experiment's baseline" in capsys.readouterr().err
    assert main(["regress", "--baseline", str(path), "--captures", captures]) == 1
    assert "is the baseline of one method ('other')" in capsys.readouterr().err
    assert main(["regress", "--spec", spec]) == 2 and "give --method too" in capsys.readouterr().err
    assert main(["regress", "--method", "zhang", "--spec", spec]) == 2 and "--baseline FILE" in capsys.readouterr().err
    assert not (tmp_path / "captures").exists()  # every refusal came before anything rendered


def test_a_sweep_takes_a_plugin_in_its_methods(site, tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(f"scene = {json.dumps(str(site.parent / 'tiny3.toml'))}\n" 'source = "synthetic"\nseeds = 1\n'
                     'methods = ["theirpkg.calib:plain", "theirs"]\n[options]\nall = { held_out = "last:2" }\n'
                     '[axes]\n"noise.corner_px" = [0.0, 0.5]\n')
    done = _uwbench(site, "sweep", str(sweep), "--out", str(tmp_path / "out"), "--captures", str(tmp_path / "c"),
                    "--workers", "1", "--quiet")
    assert done.returncode == 0, done.stderr
    from uwbench.bench.harness.sweep import read_results

    rows = read_results(tmp_path / "out")
    conv = rows[rows["metric"] == "converged"]
    assert len(conv) == 4 and set(conv["method"]) == {"theirpkg.calib:plain", "theirs"} and (conv["value"] == 1).all()


def test_the_documented_plugin_package_installs_lists_and_calibrates(tmp_path):
    """docs/plugins.md's package, file by file as printed, with the .dist-info its pyproject.toml gives."""
    import re
    import tomllib

    doc = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    files = dict(re.findall(r"^`([\w/.]+)`:\n\n```\w+\n(.*?)^```", doc, flags=re.M | re.S))
    assert sorted(files) == ["pyproject.toml", "theircalib/calib.py"]
    project = tomllib.loads(files["pyproject.toml"])["project"]
    site = tmp_path / "site"
    (site / "theircalib").mkdir(parents=True)
    (site / "theircalib" / "__init__.py").write_text("")
    (site / "theircalib" / "calib.py").write_text(files["theircalib/calib.py"])
    info = site / f"{project['name']}-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    eps = project["entry-points"]["uwbench.methods"]
    (info / "entry_points.txt").write_text("[uwbench.methods]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()))
    _, mono = observations(spec_with("sun2024-tilted", water=8, air=6), noise_px=0.1)
    _, stereo = observations(spec_with("liu2022-sim", water=4, air=4))
    (tmp_path / "mono.json").write_text(json.dumps(mono))
    (tmp_path / "stereo.json").write_text(json.dumps(stereo))
    (rc, listing, err), (rc_mono, _, err_mono), (rc_stereo, _, err_stereo) = _uwbench_many(
        site, ["methods"], ["calibrate", str(tmp_path / "mono.json"), "--method", "theircalib", "--opt", "held_out=last:2"],
        ["calibrate", str(tmp_path / "stereo.json"), "--method", "theircalib", "--out", str(tmp_path / "stereo_calibration.json")])
    assert rc == 0 and not err, err
    assert "theircalib: pinhole + distortion fitted to the underwater views" in listing
    assert "from: entry point theircalib = theircalib.calib of distribution theircalib 0.1.0" in listing
    assert rc_mono == 0, err_mono
    calib = json.loads((tmp_path / "calibration_theircalib.json").read_text())
    zhang = methods.get("zhang").calibrate(str(tmp_path / "mono.json"), set="water", dist_terms=4, held_out="last:2")
    np.testing.assert_allclose(calib["cameras"][0]["K"], zhang.cameras[0].K, rtol=1e-6)  # k3 fixed: zhang's 4 terms
    assert calib["residuals"]["held_out"]["n_corners"] == 2 * 54
    assert rc_stereo == 1 and "theircalib calibrates one camera" in err_stereo  # MethodError: converged false


@pytest.mark.slow
def test_the_gate_on_the_ci_experiments_scenes(site, tmp_path):
    """The documented recipe as it is: no --spec, the ci experiment's three scenes (about 20 s of renders)."""
    if slow_reduced():  # CI's reduced pass: the default suite gates a plugin through the same code on a 160 x 90 spec
        pytest.skip("reduced: the ci scenes' full gate takes ~90 s; test_the_gate_passes_then_fails_when_the_plugin_gets_worse covers the path")
    common = ["regress", "--method", "theirpkg.calib:plain", "--baseline", str(tmp_path / "uwbench.json"),
              "--captures", str(tmp_path / "captures"), "--out", str(tmp_path / "out"), "--quiet"]
    done = _uwbench(site, *common, "--update", timeout=900)
    assert done.returncode == 0, done.stderr
    from uwbench.bench.harness.ci_gate import ci_specs

    baseline = json.loads((tmp_path / "uwbench.json").read_text())
    assert baseline["gate"]["scenes"] == [s.name for s in ci_specs()]
    assert {v["scene"] for v in baseline["values"] if v["metric"] == "converged" and v["value"] == 1.0} == set(baseline["gate"]["scenes"])
    done = _uwbench(site, *common, timeout=900)
    assert done.returncode == 0 and "no regression" in done.stdout, (done.stdout, done.stderr)
