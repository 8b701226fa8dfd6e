"""The ``uwbench`` command line."""

from __future__ import annotations

import argparse
import fnmatch
import logging
import math
import os
import sys
import time
from pathlib import Path

from uwbench.core.errors import DataError, UsageError, UwbenchError

log = logging.getLogger("uwbench.cli")

# Files that belong to a capture (or are its inputs): a calibration written over one loses data.
_PROTECTED_NAMES = ("truth.json", "capture.json", ".uwbench-cache.json", "observations*.json")
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".pgm", ".ppm", ".webp"}


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (no usage dump), exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; give a positive factor such as 0.25") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number such as 0.25 or 2 (got {text})")
    return v


def _non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (got {text})")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1 (got {text})")
    return v


def _cmd_presets(args) -> int:
    from uwbench.scenes.spec import load_spec, preset_names, preset_summary

    for name in preset_names():
        spec = load_spec(name)
        n = len(spec.cameras)
        kind = "mono" if n == 1 else "stereo" if n == 2 else f"{n} cams"
        print(f"{name:16s} {kind:6s} {preset_summary(name)}")
    return 0


def _cmd_render(args) -> int:
    from uwbench.scenes.capture import render_capture
    from uwbench.scenes.spec import load_spec, preset_names, scaled

    if not Path(args.spec).is_file() and args.spec not in preset_names():
        raise UsageError(f"{args.spec!r} is neither a spec file nor a preset; presets: {', '.join(preset_names())}")
    spec = load_spec(args.spec)
    if args.scale != 1.0:
        spec = scaled(spec, args.scale)
    out = Path(args.out) if args.out else Path("captures") / spec.name
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is an existing file; give a folder (new, or a capture to update)")
    summary = render_capture(spec, out, force=args.force, progress=not args.quiet)
    if summary["cached"]:
        print(f"{out}: cache hit ({summary['wall_s']:.2f} s, verified)")
    else:
        print(
            f"{out}: rendered {summary['images']} images in {summary['wall_s']:.1f} s "
            f"({summary['variant']}; {summary['reason']})"
        )
    return 0


def _cmd_detect(args) -> int:
    from uwbench.bench.rig.detect import detect_capture, load_capture_meta

    if not Path(args.capture).is_dir():
        raise UsageError(f"{args.capture}: no such capture folder; give the folder `uwbench render` or `uwbench import` wrote")
    if args.detector != "auto" and load_capture_meta(args.capture)["board"].get("type") == "charuco":
        raise UsageError(f"--detector {args.detector}: finds chessboards, but {args.capture} has a ChArUco board, found by its "
                         "markers; leave --detector out (or give --detector auto)")
    obs = detect_capture(args.capture, progress=not args.quiet, detector=args.detector)
    n = sum(1 for views in obs["sets"].values() for v in views for c in v["corners"].values() if c is not None)
    board = obs["board"]
    how = f"ChArUco {board['dictionary']}" if board.get("type") == "charuco" else f"square (0, 0) {board['first_square']}"
    print(f"{Path(args.capture) / 'observations.json'}: {n} images detected, {len(obs['failures'])} failed "
          f"(detector {args.detector}; {how})")
    for f in obs["failures"]:
        print(f"  {f['image']}: {f['reason']}")
    return 0


def _cmd_import(args) -> int:
    from uwbench.bench.rig.importer import import_photos, parse_board, parse_priors

    try:
        board = parse_board(args.board)
        priors = parse_priors(args.prior)
    except ValueError as exc:  # flag values: a usage error
        raise UsageError(str(exc)) from None
    if not Path(args.folder).is_dir():
        raise UsageError(f"{args.folder}: no such folder; give the folder that holds water/<camera>/ (and air/<camera>/)")
    result = import_photos(args.folder, board, priors, first_square=args.first_square, force=args.force, progress=not args.quiet)
    cap = result["capture"]
    cams = ", ".join(f"{c['name']} {c['image_size'][0]} x {c['image_size'][1]}" for c in cap["cameras"])
    sets = ", ".join(f"{s} {len(v)} views" for s, v in cap["sets"].items())
    state = "written" if result["written"] else "unchanged"
    print(f"{result['path']}: {state}; cameras {cams}; {sets}; board {board['cols']} x {board['rows']} inner corners, "
          f"{board['square_mm']:g} mm squares")
    for note in result["notes"]:
        print(f"  note: {note}")
    print(f"  next: uwbench detect {args.folder}")
    return 0


def _load_calibrations(paths: list[str]) -> list:
    from uwbench.methods.calibration import Calibration

    out = []
    for p in paths:
        if not Path(p).is_file():
            raise UsageError(f"{p}: no such calibration file; give a calibration.json written by `uwbench calibrate`")
        out.append(Calibration.load(p))
    return out


def _cmd_show(args) -> int:
    from uwbench.bench.rig.show import default_observations, residual_plot, show_text
    from uwbench.methods.observations import load_observations

    (calib,) = _load_calibrations([args.calibration])
    print(show_text(calib, f"{args.calibration}:"))
    if args.plot:
        out = Path(args.plot)
        if out.suffix.lower() != ".png" or out.is_dir():
            raise UsageError(f"--plot {out}: give a .png file path, e.g. --plot residuals.png")
        obs_path = Path(args.observations) if args.observations else default_observations(Path(args.calibration), calib)
        if not obs_path.is_file():
            raise UsageError(f"{obs_path}: no observations to plot the residuals of; pass --observations OBS.json "
                             "(the file the calibration was made from)")
        obs = load_observations(obs_path)
        missing = [c.name for c in calib.cameras if c.name not in obs.camera_names]
        if missing:
            raise DataError(f"{obs_path}: has no camera {missing[0]!r} of {args.calibration}; pass the observations it was made from")
        print(f"{residual_plot(calib, obs, out, f'{Path(args.calibration).name}: {calib.method} residuals')}: residual plot written")
    return 0


def _cmd_compare(args) -> int:
    from uwbench.bench.rig.show import compare_text

    if len(args.calibrations) < 2:
        raise UsageError("compare needs at least two calibration files; for one, use `uwbench show CAL.json`")
    calibs = _load_calibrations(args.calibrations)
    names = [Path(p).stem for p in args.calibrations]
    if len(set(names)) < len(names):
        names = [str(p) for p in args.calibrations]
    print(compare_text(calibs, names))
    return 0


def _parse_opts(pairs: list[str]) -> dict:
    opts = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise UsageError(f"--opt {pair!r}: expected key=value, e.g. --opt free=normal,d0")
        k, v = (x.strip() for x in pair.split("=", 1))
        if not k:
            raise UsageError(f"--opt {pair!r}: the key is empty; expected key=value")
        if k in opts:
            raise UsageError(f"--opt {k}: given twice ({k}={opts[k]} and {k}={v}); give each option once")
        opts[k] = v
    return opts


def _check_calibration_out(out: Path, inputs: list[Path], method: str):
    """Refuse an --out that would overwrite an input or a capture's own files."""
    suggestion = f"calibration_{method}.json"
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a file path such as {out / suggestion}")
    name = out.name
    if any(fnmatch.fnmatch(name, pat) for pat in _PROTECTED_NAMES) or out.suffix.lower() in _IMAGE_SUFFIXES:
        raise UsageError(f"--out {out}: would overwrite a capture's {name}; write the calibration to a new file such as {out.with_name(suggestion)}")
    for p in inputs:
        if out.resolve() == p.resolve() or (out.exists() and p.exists() and os.path.samefile(out, p)):
            raise UsageError(f"--out {out}: is the input {p}; give another file such as {out.with_name(suggestion)}")


def _observations_for(src: Path, quiet: bool) -> Path:
    """The observations file to calibrate from: detected (again) when a capture's are missing or stale."""
    from uwbench.bench.rig.detect import detect_capture, stale_reason
    from uwbench.core.files import read_json

    if src.is_dir():
        obs_path = src / "observations.json"
        if not (src / "capture.json").is_file():
            if obs_path.is_file():
                return obs_path
            raise UsageError(f"{src}: neither observations.json nor capture.json here; give a capture folder or an observations.json")
        if not obs_path.is_file():
            print(f"{src}: no observations.json yet; detecting corners first", file=sys.stderr)
            detect_capture(src, progress=not quiet)
        elif why := stale_reason(src, obs_path):
            print(f"{why}; detecting corners again", file=sys.stderr)
            detect_capture(src, progress=not quiet)
        return obs_path
    if not src.is_file():
        raise UsageError(f"{src}: no such file or folder; give a capture folder or an observations.json")
    data = read_json(src)  # a ValueError naming the file, where json's own would not
    source = data.get("source") if isinstance(data, dict) else None
    if isinstance(source, dict) and source.get("capture_key") is not None:
        if why := stale_reason(src.parent, src):
            raise DataError(f"{why}; detect again with `uwbench detect {src.parent}` (or `uwbench calibrate {src.parent}`)")
    return src


def _views_summary(obs) -> str:
    sets = ", ".join(f"{len(obs.views(s))} {s}" for s in obs.sets)
    return f"{sets} views, {len(obs.camera_names)} camera{'s' if len(obs.camera_names) > 1 else ''}"


class _elapsed_ticker:
    """Progress for a long call that reports none itself: after a few seconds, the elapsed time on stderr."""

    def __init__(self, label: str, quiet: bool, first_s: float = 3.0, every_s: float = 10.0):
        import threading

        self.label, self.quiet, self.first_s, self.every_s = label, quiet, first_s, every_s
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        start = time.perf_counter()
        wait = self.first_s
        while not self.done.wait(wait):
            print(f"{self.label}: {time.perf_counter() - start:.0f} s ...", file=sys.stderr, flush=True)
            wait = self.every_s

    def __enter__(self):
        if not self.quiet:
            self.thread.start()
        return self

    def __exit__(self, *exc):
        self.done.set()
        if self.thread.is_alive():
            self.thread.join()
        return False


def _cmd_calibrate(args) -> int:
    from uwbench import methods
    from uwbench.methods.base import load_observations

    src = Path(args.input)
    try:
        mod = methods.get(args.method)
    except KeyError as exc:
        raise UsageError(f"--method: {exc.args[0]}") from None
    opts = _parse_opts(args.opt)
    if args.set is not None:
        if "set" not in mod.OPTIONS:
            raise UsageError(f"--set: {args.method} always uses both sets (the in-air views are its prior); --set applies to zhang")
        opts["set"] = args.set
    base = src if src.is_dir() else src.parent
    out = Path(args.out) if args.out else base / f"calibration_{args.method}.json"
    _check_calibration_out(out, [src, src / "observations.json"] if src.is_dir() else [src], args.method)
    obs = load_observations(_observations_for(src, args.quiet))
    with _elapsed_ticker(f"{args.method}: calibrating on {_views_summary(obs)}", quiet=args.quiet):
        calib = mod.calibrate(obs, **opts)
    try:
        calib.save(out)
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot write {out}: {exc.strerror or exc}", str(out)) from None
    if not calib.converged:
        print(f"{out}: {args.method} did not converge: {calib.reason}", file=sys.stderr)
        return 1
    r = calib.residuals
    held = r.get("held_out", {})
    msg = f"{out}: {args.method} in {calib.runtime_s:.2f} s; train reprojection {r['reprojection_px']:.4f} px, rmse {r['rmse_px']:.4f} px"
    if held.get("n_corners"):
        msg += f"; held-out reprojection {held['reprojection_px']:.4f} px"
    print(msg)
    for w in calib.extra.get("warnings", []):
        print(f"  warning: {w}", file=sys.stderr)
    return 0


def _cmd_measure(args) -> int:
    from uwbench.bench.rig import spherebar
    from uwbench.methods.calibration import Calibration

    cap = Path(args.capture)
    if not cap.is_dir():
        raise UsageError(f"{args.capture}: no such capture folder; give the folder `uwbench render` wrote for a spec with [sphere_bar]")
    oracle = args.calibration == "truth"
    if not oracle and not Path(args.calibration).is_file():
        raise UsageError(f"--calibration {args.calibration}: no such file; give a calibration.json (`uwbench calibrate`) or 'truth'")
    name = "truth" if oracle else Path(args.calibration).stem
    out = Path(args.out) if args.out else cap / f"spherebar_{name}.json"
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a file path such as {out / f'spherebar_{name}.json'}")
    if any(fnmatch.fnmatch(out.name, pat) for pat in _PROTECTED_NAMES) or out.suffix.lower() in _IMAGE_SUFFIXES or (
        not oracle and out.resolve() == Path(args.calibration).resolve()
    ):
        raise UsageError(f"--out {out}: would overwrite an input; write the measurement to a new file such as {out.with_name(f'spherebar_{name}.json')}")
    if oracle:
        from uwbench.bench.harness.oracle import truth_calibration
        from uwbench.scenes.capture import load_truth

        calib = truth_calibration(load_truth(cap))
    else:
        calib = Calibration.load(args.calibration)
        if not calib.converged:
            raise DataError(f"{args.calibration}: the calibration did not converge ({calib.reason}); nothing to measure with")
    outlines = spherebar.detect_capture_outlines(cap)
    result = spherebar.measure(calib, outlines, scene=cap.name, calibration=str(args.calibration))
    from uwbench.core.files import atomic_write_json

    atomic_write_json(out, result)
    print(spherebar.table_text(result), end="")
    print(f"{out}: written")
    return 0


def _cmd_methods(args) -> int:
    from uwbench import methods

    for name in methods.available():
        mod = methods.get(name)
        print(f"{name}: {mod.SUMMARY}")
        print(f"    assumes: {mod.ASSUMPTIONS}")
        for key, opt in mod.calibrate.OPTIONS.items():
            print(f"    --opt {f'{key}={opt.default}':28s} {opt.help}")
    return 0


def _cmd_run(args) -> int:
    from uwbench.bench.harness.experiments import run

    conditions = None if args.condition in (None, "both") else [args.condition]
    if args.condition and args.experiment != "paper":
        raise UsageError(f"--condition: only `uwbench run paper` has imaging conditions (got {args.experiment})")
    ctx, _ = run(args.experiment, args.out, args.captures, args.workers, args.scheduler, progress=not args.quiet,
                 conditions=conditions)
    wall = time.perf_counter() - ctx.started
    print(f"{ctx.out}: {args.experiment} done in {wall:.1f} s")
    for p in sorted(ctx.out.glob("*")) + sorted(ctx.out.glob("*/*")):
        if p.is_file():
            print(f"  {p}")
    return 0


def _cmd_regress(args) -> int:
    from uwbench.bench.harness import regress
    from uwbench.bench.harness.experiments import gate_values, run
    from uwbench.core.files import atomic_write_json

    path = Path(args.baseline) if args.baseline else regress.DEFAULT_BASELINE
    # A missing or malformed baseline is reported before minutes of rendering, not after.
    baseline = None if args.update else regress.load_baseline(path)
    missing = regress.not_installed()
    if args.update and missing and path.exists():
        # Rewriting a baseline here would drop the missing methods' values, and the gate with them; a new
        # baseline (or one that never gated them) loses nothing.
        gated = {v.get("method") for v in regress.load_baseline(path)["values"]}
        if gated & set(missing):
            raise regress.BaselineError(f"{path}: --update needs every method it gates installed; {', '.join(sorted(gated & set(missing)))} "
                                        f"is not (pip install -e '.[peers]'), so the rewritten baseline would stop gating it")
    ctx, df = run("ci", args.out, args.captures, args.workers, args.scheduler, progress=not args.quiet)
    now = gate_values(df)
    if args.update:
        atomic_write_json(path, regress.make_baseline(now, ctx.provenance))
        without = f"; not in it: {', '.join(missing)} (not installed)" if missing else ""
        print(f"{path}: baseline rewritten with {len(now)} values{without} (review the diff before committing)")
        return 0
    checked, skipped = regress.without_methods(baseline, missing)
    code, text = regress.report(*regress.compare(now, checked), checked, path, skipped)
    print(text)
    return code


def _cmd_sweep(args) -> int:
    from uwbench.bench.harness import sweep as sw
    from uwbench.bench.runtime.executor import JobPool

    if args.list:
        for name in sw.builtin_names():
            print(f"{name:16s} {sw.builtin_summary(name)}")
        return 0
    if not args.sweep:
        raise UsageError("give a sweep file or a built-in sweep's name (`uwbench sweep --list` lists them)")
    path = sw.resolve_sweep_path(args.sweep)
    if path is None:
        raise UsageError(f"{args.sweep!r} is neither a sweep file nor a built-in sweep; built-ins: {', '.join(sw.builtin_names())}")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is an existing file; give a folder (new, or the sweep's to resume)")
    # The worker processes start now, before this process imports the methods and plans the sweep, so
    # their start (~1 s) overlaps that instead of following it.
    pool = JobPool(args.workers, args.scheduler).start()
    try:
        r = sw.run_sweep(path, out, captures=args.captures, workers=args.workers, scheduler=args.scheduler,
                         resume=args.resume, progress=not args.quiet, pool=pool, close_pool=True)
    finally:
        pool.close()
    rows = sw.read_results(r.out)
    conv = rows[rows["metric"] == "converged"]
    failed = int((conv["value"] == 0).sum())
    print(f"{r.out}: sweep {r.sweep.name}: {len(r.tasks)} tasks ({r.ran} run, {r.skipped} already finished) in "
          f"{r.wall_s:.1f} s; {failed} did not converge")
    for p in [r.out / "results", r.out / "summary.csv", *r.figures, r.out / "provenance.json"]:
        print(f"  {p}")
    return 0


def _cmd_bench(args) -> int:
    from uwbench.bench.harness import benchmarks

    try:
        return benchmarks.run(args.what, args)
    except ValueError as exc:  # the benchmarks parse their list flags (--views 10,30,60): a usage error
        raise UsageError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="uwbench", description="Rendered benchmark for underwater camera calibration")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("presets", help="list the scene presets")
    s.set_defaults(func=_cmd_presets)

    s = sub.add_parser("render", help="render a capture (images + truth.json) from a spec or preset")
    s.add_argument("spec", help="a preset name (see `uwbench presets`) or a scene spec .toml")
    s.add_argument("--out", help="output folder (default captures/NAME)")
    s.add_argument("--scale", type=_positive_float, default=1.0, help="resolution factor, e.g. 0.25 for quick looks")
    s.add_argument("--force", action="store_true", help="re-render even on a cache hit")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("detect", help="detect corners in a capture -> observations.json")
    s.add_argument("capture", help="a capture folder")
    s.add_argument("--detector", choices=["auto", "classic", "sb"], default="auto",
                   help="classic: findChessboardCorners + cornerSubPix; sb: findChessboardCornersSB; auto: classic, then SB [auto]")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_detect)

    s = sub.add_parser("import", help="write capture.json for your own photos in DIR/water/<camera>/ (and DIR/air/<camera>/)")
    s.add_argument("folder", metavar="DIR", help="the folder holding water/ (and air/)")
    s.add_argument("--board", required=True, metavar="COLSxROWS:SQUARE_MM",
                   help="inner corners and square side in mm of the printed board, e.g. 9x6:25")
    s.add_argument("--prior", action="append", metavar="KEY=VALUE",
                   help="what you know about the housing: n_air, n_glass, n_water, t_mm, d0_mm; repeatable")
    s.add_argument("--first-square", choices=["auto", "black", "white"], default="auto",
                   help="colour of the square diagonally outside corner 0 (auto: corner 0 where the board's top-left "
                        "mostly is) [auto]")
    s.add_argument("--force", action="store_true", help="replace a different capture.json")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_import)

    s = sub.add_parser("show", help="a calibration.json in words: cameras, ports, baseline, residuals, warnings")
    s.add_argument("calibration", metavar="CAL.json")
    s.add_argument("--plot", metavar="FILE.png", help="also draw the residual vectors and per-view residuals here")
    s.add_argument("--observations", metavar="OBS.json", help="the observations for --plot [beside CAL.json]")
    s.set_defaults(func=_cmd_show)

    s = sub.add_parser("compare", help="several calibration.json side by side, with differences from the first")
    s.add_argument("calibrations", nargs="+", metavar="CAL.json")
    s.set_defaults(func=_cmd_compare)

    s = sub.add_parser("calibrate", help="run one calibrator on a capture or observations.json -> calibration.json")
    s.add_argument("input", help="a capture folder (detected if needed) or an observations.json")
    s.add_argument("--method", required=True, help="a method name (see `uwbench methods`)")
    s.add_argument("--set", choices=["water", "air"], help="the set a single-set method (zhang) calibrates on")
    s.add_argument("--opt", action="append", metavar="KEY=VALUE", help="a method option; repeatable")
    s.add_argument("--out", help="calibration.json path (default INPUT/calibration_METHOD.json)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_calibrate)

    s = sub.add_parser("measure", help="measure a capture's sphere bar with a calibration -> uwbench.spherebar/1 JSON")
    s.add_argument("capture", help="a capture folder rendered from a spec with [sphere_bar]")
    s.add_argument("--calibration", required=True, help="a calibration.json, or 'truth' for the true cameras (the floor)")
    s.add_argument("--out", help="output JSON (default CAPTURE/spherebar_NAME.json)")
    s.set_defaults(func=_cmd_measure)

    s = sub.add_parser("methods", help="list the calibrators, their assumptions and options")
    s.set_defaults(func=_cmd_methods)

    def _runner_args(s):
        s.add_argument("--out", help="report folder (default reports/EXPERIMENT)")
        s.add_argument("--captures", default="captures", help="where captures and cached calibrations live")
        s.add_argument("--workers", type=_positive_int, help="Dask worker processes (default: one per core; 1 = no Dask)")
        s.add_argument("--scheduler", help="a Dask scheduler address (tcp://host:8786) instead of a local cluster")
        s.add_argument("--quiet", action="store_true", help="no progress bars")

    s = sub.add_parser("run", help="run an experiment: paper (the seed papers' tables and figures), ci (the gate's) "
                       "realism (each imaging effect's corner bias and spread, both detectors) or peers (AquaCal vs "
                       "refractive_ba vs zhang on the shared-plane rigs)")
    s.add_argument("experiment", choices=["paper", "ci", "realism", "peers"])
    s.add_argument("--condition", choices=["clean", "tank", "both"],
                   help="paper: the imaging condition(s) to regenerate the tables under (default both: clean renders, and "
                        "the same scenes under the tank presets' sensor, lens, water and lamps, in OUT/tank/)")
    _runner_args(s)
    s.set_defaults(func=_cmd_run)

    s = sub.add_parser("regress", help="run ci and compare with the committed baseline; exit 1 on any regression")
    s.add_argument("--baseline", help="baseline file (default reports/baseline/ci.json)")
    s.add_argument("--update", action="store_true", help="rewrite the baseline from this run (deliberately)")
    _runner_args(s)
    s.set_defaults(func=_cmd_regress)

    s = sub.add_parser("sweep", help="run a sweep: every method over scene keys, method options or noise, with figures")
    s.add_argument("sweep", nargs="?", help="a sweep .toml or a built-in sweep's name (see --list)")
    s.add_argument("--list", action="store_true", help="list the built-in sweeps")
    s.add_argument("--out", help="output folder (default sweeps/NAME)")
    s.add_argument("--captures", default="captures", help="where renders (source = \"render\") and synthetic views (source = \"synthetic\") are cached")
    s.add_argument("--workers", type=_positive_int, help="Dask worker processes (default: one per core; 1 = no Dask)")
    s.add_argument("--scheduler", help="a Dask scheduler address (tcp://host:8786) instead of a local cluster")
    s.add_argument("--resume", action="store_true", help="continue the sweep already in --out (it must be the same sweep)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_sweep)

    s = sub.add_parser("bench", help="performance benchmarks")
    s.add_argument("what", choices=["render", "methods", "sweep"], help="render: s/image and corner error of the renderers; "
                   "methods: runtime of every calibrator on one observation set; sweep: a 40-task synthetic sweep "
                   "on 1 worker vs 2")
    s.add_argument("--spp", type=_positive_int, default=64, help="spp of the brute-force and path-traced references")
    s.add_argument("--views", help="render: views to average over [3]; methods: water views per set, "
                   "comma-separated, e.g. 10,30,60,120 [the preset's]")
    s.add_argument("--scale", type=_positive_float, default=1.0, help="resolution factor")
    s.add_argument("--preset", default="sun2024", help="methods: the scene whose synthetic corners are used")
    s.add_argument("--noise", type=_non_negative_float, default=0.2, help="methods: corner noise sigma (px)")
    s.add_argument("--repeats", type=_positive_int, default=3,
                   help="methods: timed runs per method; sweep: runs of each worker count (the speed-up is their median)")
    s.add_argument("--methods", help="methods: comma-separated subset")
    s.add_argument("--air-fraction", type=_non_negative_float, help="methods, with --views: air views per water view [the preset's ratio]")
    s.add_argument("--board", help="methods: another board size, COLSxROWS inner corners (e.g. 9x6)")
    s.add_argument("--processes", action="store_true", help="sweep: time `uwbench sweep` commands, a fresh process "
                   "each (as a user runs them: every run pays its imports), instead of sweeps in this process")
    s.add_argument("--json", help="also write the table as JSON here")
    s.set_defaults(func=_cmd_bench)
    return p


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _os_error_message(exc: OSError) -> str:
    text = exc.strerror or str(exc)
    if exc.filename and str(exc.filename) not in text:
        text = f"{exc.filename}: {text}"
    if isinstance(exc, PermissionError):
        text += " (check the folder's permissions, or write elsewhere with --out)"
    elif getattr(exc, "errno", None) == 28:  # ENOSPC
        text += " (free some disk space, or write elsewhere with --out)"
    return text


def main(argv: list[str] | None = None) -> int:
    """Exit 0 on success, 2 for usage errors (bad flags or values), 1 for data errors (bad files,
    failed runs), 130 when interrupted; every error is one line on stderr, never a traceback."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse's usage errors (2, already printed) and --help (0): returned like any other
        return exc.code if isinstance(exc.code, int) else 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    def fail(code: int, msg: str) -> int:
        print(f"uwbench {args.command}: error: {_one_line(msg)}", file=sys.stderr)
        return code

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        what = "images already rendered are kept" if args.command == "render" else "nothing half-written was kept"
        print(f"uwbench {args.command}: interrupted; rerun to resume ({what})", file=sys.stderr)
        return 130
    except UsageError as exc:  # a bad flag or value: the message names it and the fix
        return fail(2, str(exc))
    except UwbenchError as exc:  # bad input files or data, a run that cannot go on
        return fail(1, str(exc))
    except MemoryError:
        return fail(1, "out of memory; use a smaller --scale or fewer views (or a machine with more memory)")
    except OSError as exc:  # the file system's word: a missing file, a full disk, a permission
        return fail(1, _os_error_message(exc))
    except Exception as exc:  # noqa: BLE001 - anything else is a bug in uwbench, shown as one, in one line
        if args.verbose:
            log.error("traceback", exc_info=True)
        err = getattr(exc, "err", None) or str(exc)  # cv2.error keeps its short reason in .err
        return fail(1, f"internal error (a bug in uwbench, please report it): {type(exc).__module__}.{type(exc).__name__}: "
                       f"{err} (rerun with -v for the traceback)")


if __name__ == "__main__":
    sys.exit(main())
