"""The ``uwbench`` commands of scenes, methods and the user's rig.

presets, render, detect, import, show, compare, calibrate, measure, methods. Each takes the parsed arguments and returns the exit code; an
expected error is raised (uwbench.core.errors) and reported by bench.cli.main in one line.
"""

from __future__ import annotations

import fnmatch
import os
import sys
import time
from pathlib import Path

from uwbench.core.errors import DataError, UsageError
from uwbench.core.locks import command_line, entry_lock, output_lock

# Files that belong to a capture (or are its inputs): a calibration written over one loses data.
_PROTECTED_NAMES = ("truth.json", "capture.json", ".uwbench-cache.json", "observations*.json")
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".pgm", ".ppm", ".webp"}


def cmd_presets(args) -> int:
    from uwbench.scenes.spec import load_spec, preset_names, preset_summary

    for name in preset_names():
        spec = load_spec(name)
        n = len(spec.cameras)
        kind = "mono" if n == 1 else "stereo" if n == 2 else f"{n} cams"
        print(f"{name:16s} {kind:6s} {preset_summary(name)}")
    return 0


def cmd_render(args) -> int:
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
    with output_lock(out, command_line("render")):
        summary = render_capture(spec, out, force=args.force, progress=not args.quiet)
    if summary["cached"]:
        print(f"{out}: cache hit ({summary['wall_s']:.2f} s, verified)")
    else:
        print(
            f"{out}: rendered {summary['images']} images in {summary['wall_s']:.1f} s "
            f"({summary['variant']}; {summary['reason']})"
        )
    return 0


def cmd_detect(args) -> int:
    from uwbench.bench.rig.detect import detect_capture, load_capture_meta

    if not Path(args.capture).is_dir():
        raise UsageError(f"{args.capture}: no such capture folder; give the folder `uwbench render` or `uwbench import` wrote")
    if args.detector != "auto" and load_capture_meta(args.capture)["board"].get("type") == "charuco":
        raise UsageError(f"--detector {args.detector}: finds chessboards, but {args.capture} has a ChArUco board, found by its "
                         "markers; leave --detector out (or give --detector auto)")
    with output_lock(args.capture, command_line("detect"), flag=None):
        obs = detect_capture(args.capture, progress=not args.quiet, detector=args.detector)
    n = sum(1 for views in obs["sets"].values() for v in views for c in v["corners"].values() if c is not None)
    board = obs["board"]
    how = f"ChArUco {board['dictionary']}" if board.get("type") == "charuco" else f"square (0, 0) {board['first_square']}"
    print(f"{Path(args.capture) / 'observations.json'}: {n} images detected, {len(obs['failures'])} failed "
          f"(detector {args.detector}; {how})")
    for f in obs["failures"]:
        print(f"  {f['image']}: {f['reason']}")
    return 0


def cmd_import(args) -> int:
    from uwbench.bench.rig.importer import import_photos, parse_board, parse_priors

    try:
        board = parse_board(args.board)
        priors = parse_priors(args.prior)
    except ValueError as exc:  # flag values: a usage error
        raise UsageError(str(exc)) from None
    if not Path(args.folder).is_dir():
        raise UsageError(f"{args.folder}: no such folder; give the folder that holds water/<camera>/ (and air/<camera>/)")
    with output_lock(args.folder, command_line("import"), flag=None):
        result = import_photos(args.folder, board, priors, first_square=args.first_square, force=args.force,
                               progress=not args.quiet)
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


def cmd_show(args) -> int:
    from uwbench.bench.rig.show import check_observations_match, check_plot_path, default_observations, residual_plot, show_text
    from uwbench.methods.observations import load_observations

    (calib,) = _load_calibrations([args.calibration])
    if args.plot:
        check_plot_path(Path(args.plot))  # before printing: a refused flag is the whole answer
    print(show_text(calib, f"{args.calibration}:"))
    if args.plot:
        out = Path(args.plot)
        obs_path = Path(args.observations) if args.observations else default_observations(Path(args.calibration), calib)
        if not obs_path.is_file():
            raise UsageError(f"{obs_path}: no observations to plot the residuals of; pass --observations OBS.json "
                             "(the file the calibration was made from)")
        if not calib.cameras:
            raise DataError(f"{args.calibration}: has no cameras to plot ({calib.method} did not converge: {calib.reason})")
        obs = load_observations(obs_path)
        check_observations_match(calib, obs, obs_path, args.calibration)
        print(f"{residual_plot(calib, obs, out, f'{Path(args.calibration).name}: {calib.method} residuals')}: residual plot written")
    return 0


def cmd_compare(args) -> int:
    from uwbench.bench.rig.show import compare_text

    if len(args.calibrations) < 2:
        raise UsageError("compare needs at least two calibration files; for one, use `uwbench show CAL.json`")
    calibs = _load_calibrations(args.calibrations)
    names = [Path(p).stem for p in args.calibrations]
    if len(set(names)) < len(names):
        names = [str(p) for p in args.calibrations]
    print(compare_text(calibs, names))
    return 0


def parse_opts(pairs: list[str]) -> dict:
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


def _is_protected(path: Path) -> bool:
    """A capture's own file or an image, by the name given or the one a link points to."""
    return any(any(fnmatch.fnmatch(p.name, pat) for pat in _PROTECTED_NAMES) or p.suffix.lower() in _IMAGE_SUFFIXES
               for p in (path, path.resolve()))


def _refuse_foreign_output(out: Path, schema: str, suggestion: Path) -> None:
    """An existing --out is written over only when it is a file of ``schema`` (one uwbench wrote): any
    other file there (a spec, notes, a device such as /dev/null) is the user's, and is refused."""
    if not out.exists():
        return
    if not out.is_file():
        raise UsageError(f"--out {out}: is not a regular file; give a file path such as {suggestion}")
    with open(out, "rb") as f:
        head = f.read(4096)
    if f'"schema": "{schema}"'.encode() not in head:
        raise UsageError(f"--out {out}: exists and is not a {schema} file uwbench wrote; give a new file such as {suggestion}")


def _check_calibration_out(out: Path, inputs: list[Path], method: str):
    """Refuse an --out that would overwrite an input, a capture's own files or a file uwbench did not write."""
    from uwbench.methods.calibration import CALIB_SCHEMA

    suggestion = f"calibration_{method}.json"
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a file path such as {out / suggestion}")
    if _is_protected(out):
        raise UsageError(f"--out {out}: would overwrite a capture's {out.resolve().name}; write the calibration to a new file "
                         f"such as {out.with_name(suggestion)}")
    for p in inputs:
        if out.resolve() == p.resolve() or (out.exists() and p.exists() and os.path.samefile(out, p)):
            raise UsageError(f"--out {out}: is the input {p}; give another file such as {out.with_name(suggestion)}")
    _refuse_foreign_output(out, CALIB_SCHEMA, out.with_name(suggestion))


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
        # Another uwbench detecting or importing here: wait for it, then judge its files.
        with entry_lock(src, f"calibrate: detect {src}"):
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
    # A render's observations, or a user's photos' beside their capture.json: stale ones are refused.
    if isinstance(source, dict) and (source.get("capture_key") is not None or (src.parent / "capture.json").is_file()):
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


def cmd_calibrate(args) -> int:
    from uwbench import methods
    from uwbench.methods.base import load_observations

    src = Path(args.input)
    try:
        mod = methods.get(args.method)
    except KeyError as exc:
        raise UsageError(f"--method: {exc.args[0]}") from None
    opts = parse_opts(args.opt)
    if args.set is not None:
        if "set" not in mod.OPTIONS:
            raise UsageError(f"--set: {args.method} always uses both sets (the in-air views are its prior); --set applies to zhang")
        opts["set"] = args.set
    base = src if src.is_dir() else src.parent
    suffix = f"_{args.camera}" if args.camera else ""
    label = methods.file_label(args.method)
    out = Path(args.out) if args.out else base / f"calibration_{label}{suffix}.json"
    _check_calibration_out(out, [src, src / "observations.json"] if src.is_dir() else [src], label)
    if src.is_dir() and (src / "bundle.json").is_file():
        # A task bundle (uwbench export): its corners as shipped (detecting again would change a file its manifest
        # vouches for), and only its train views: the held-out ones are what it is scored on.
        from uwbench.bench.harness.submission import verify_bundle
        from uwbench.bench.harness.suite import train_observations

        verify_bundle(src)
        obs, meta = train_observations(src)
        print(f"{src}: a task bundle; calibrating on its train views (held out: {meta['scored_set']} "
              f"{', '.join(str(k) for k in meta['held_out'][meta['scored_set']])})", file=sys.stderr)
    else:
        obs = load_observations(_observations_for(src, args.quiet))
    if args.camera:
        if args.camera not in obs.camera_names:
            raise UsageError(f"--camera {args.camera}: not a camera of {obs.source} (cameras: {', '.join(obs.camera_names)})")
        obs = obs.of_camera(args.camera)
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


def cmd_measure(args) -> int:
    from uwbench.bench.rig import spherebar
    from uwbench.methods.calibration import Calibration

    cap = Path(args.capture)
    if not cap.is_dir():
        raise UsageError(f"{args.capture}: no such capture folder; give the folder `uwbench render` wrote for a spec with [sphere_bar]")
    oracle = args.calibration == "truth"
    if not oracle and not Path(args.calibration).is_file():
        raise UsageError(f"--calibration {args.calibration}: no such file; give a calibration.json (`uwbench calibrate`) or 'truth'")
    name = "truth" if oracle else Path(args.calibration).stem
    points = getattr(args, "mode", "silhouette") == "point_cloud"
    out = Path(args.out) if args.out else cap / f"spherebar_{'points_' if points else ''}{name}.json"
    if out.is_dir():
        raise UsageError(f"--out {out}: is a folder; give a file path such as {out / f'spherebar_{name}.json'}")
    if _is_protected(out) or (not oracle and out.resolve() == Path(args.calibration).resolve()):
        raise UsageError(f"--out {out}: would overwrite an input; write the measurement to a new file such as {out.with_name(f'spherebar_{name}.json')}")
    _refuse_foreign_output(out, spherebar.SCHEMA, out.with_name(f"spherebar_{name}.json"))
    if oracle:
        from uwbench.bench.harness.oracle import truth_calibration
        from uwbench.scenes.capture import load_truth

        calib = truth_calibration(load_truth(cap))
    else:
        calib = Calibration.load(args.calibration)
        if not calib.converged:
            raise DataError(f"{args.calibration}: the calibration did not converge ({calib.reason}); nothing to measure with")
        spherebar.check_calibration_fits(calib, cap, str(args.calibration))
    outlines = spherebar.detect_capture_outlines(cap)
    if points:
        from uwbench.bench.rig import spherebar_points

        matches = spherebar_points.detect_capture_matches(cap, outlines)
        result = spherebar_points.measure_points(calib, matches, scene=cap.name, calibration=str(args.calibration))
    else:
        result = spherebar.measure(calib, outlines, scene=cap.name, calibration=str(args.calibration))
    spherebar.measured_or_raise(result, str(args.calibration))  # nothing written: a record of failures only
    from uwbench.core.files import atomic_write_json

    atomic_write_json(out, result)
    print(spherebar.table_text(result), end="")
    print(f"{out}: written")
    return 0


def cmd_methods(args) -> int:
    from uwbench import methods
    from uwbench.core.errors import UwbenchError

    for name in methods.available():
        try:
            mod = methods.get(name)
        except UwbenchError as exc:  # a plugin that does not load: said, and the others still listed
            print(f"uwbench methods: warning: {exc}", file=sys.stderr)
            continue
        print(f"{name}: {mod.SUMMARY}")
        print(f"    from: {getattr(mod, 'ORIGIN', methods.origin(name))}")
        print(f"    assumes: {mod.ASSUMPTIONS}")
        for key, opt in mod.calibrate.OPTIONS.items():
            print(f"    --opt {f'{key}={opt.default}':28s} {opt.help}")
    return 0
