"""The ``uwbench`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path


def _cmd_presets(args) -> int:
    from scenes.spec import load_spec, preset_names, preset_summary

    for name in preset_names():
        spec = load_spec(name)
        kind = "stereo" if spec.is_stereo else "mono"
        print(f"{name:16s} {kind:6s} {preset_summary(name)}")
    return 0


def _cmd_render(args) -> int:
    from scenes.capture import render_capture
    from scenes.spec import load_spec, scaled

    spec = load_spec(args.spec)
    if args.scale != 1.0:
        spec = scaled(spec, args.scale)
    out = Path(args.out) if args.out else Path("captures") / spec.name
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
    from .detect import detect_capture

    obs = detect_capture(args.capture, progress=not args.quiet)
    n = sum(1 for views in obs["sets"].values() for v in views for c in v["corners"].values() if c is not None)
    print(f"{Path(args.capture) / 'observations.json'}: {n} images detected, {len(obs['failures'])} failed")
    for f in obs["failures"]:
        print(f"  {f['image']}: {f['reason']}")
    return 0


def _parse_opts(pairs: list[str]) -> dict:
    opts = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--opt {pair!r}: expected key=value, e.g. --opt free=normal,d0")
        k, v = pair.split("=", 1)
        opts[k.strip()] = v.strip()
    return opts


def _cmd_calibrate(args) -> int:
    import methods
    from methods.base import load_observations

    src = Path(args.input)
    if src.is_dir() and not (src / "observations.json").is_file():
        if not (src / "capture.json").is_file():
            raise FileNotFoundError(f"{src}: neither observations.json nor capture.json here; give a capture folder or an observations.json")
        from .detect import detect_capture

        print(f"{src}: no observations.json yet; detecting corners first", file=sys.stderr)
        detect_capture(src, progress=not args.quiet)
    try:
        mod = methods.get(args.method)
    except KeyError as exc:
        raise ValueError(str(exc.args[0])) from None
    opts = _parse_opts(args.opt)
    if args.set is not None:
        if "set" not in mod.OPTIONS:
            raise ValueError(f"--set: {args.method} always uses both sets (the in-air views are its prior); --set applies to zhang")
        opts["set"] = args.set
    obs = load_observations(src)
    calib = mod.calibrate(obs, **opts)
    base = src if src.is_dir() else src.parent
    out = Path(args.out) if args.out else base / f"calibration_{args.method}.json"
    calib.save(out)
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


def _cmd_methods(args) -> int:
    import methods

    for name in methods.available():
        mod = methods.get(name)
        print(f"{name}: {mod.SUMMARY}")
        print(f"    assumes: {mod.ASSUMPTIONS}")
        for key, opt in mod.calibrate.OPTIONS.items():
            print(f"    --opt {f'{key}={opt.default}':28s} {opt.help}")
    return 0


def _cmd_run(args) -> int:
    from .experiments import run

    ctx, _ = run(args.experiment, args.out, args.captures, args.workers, args.scheduler, progress=not args.quiet)
    wall = time.perf_counter() - ctx.started
    print(f"{ctx.out}: {args.experiment} done in {wall:.1f} s")
    for p in sorted(ctx.out.iterdir()):
        if p.is_file():
            print(f"  {p}")
    return 0


def _cmd_regress(args) -> int:
    from methods.base import atomic_write_json

    from . import regress
    from .experiments import gate_values, provenance, run

    path = Path(args.baseline) if args.baseline else regress.DEFAULT_BASELINE
    # A missing or malformed baseline is reported before minutes of rendering, not after.
    baseline = None if args.update else regress.load_baseline(path)
    ctx, df = run("ci", args.out, args.captures, args.workers, args.scheduler, progress=not args.quiet)
    now = gate_values(df)
    if args.update:
        atomic_write_json(path, regress.make_baseline(now, provenance(ctx, "ci")))
        print(f"{path}: baseline rewritten with {len(now)} values (review the diff before committing)")
        return 0
    code, text = regress.report(*regress.compare(now, baseline), baseline, path)
    print(text)
    return code


def _cmd_bench(args) -> int:
    from . import benchmarks

    return benchmarks.run(args.what, args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uwbench", description="Rendered benchmark for underwater camera calibration")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("presets", help="list the scene presets")
    s.set_defaults(func=_cmd_presets)

    s = sub.add_parser("render", help="render a capture (images + truth.json) from a spec or preset")
    s.add_argument("spec", help="a preset name (see `uwbench presets`) or a scene spec .toml")
    s.add_argument("--out", help="output folder (default captures/NAME)")
    s.add_argument("--scale", type=float, default=1.0, help="resolution factor, e.g. 0.25 for quick looks")
    s.add_argument("--force", action="store_true", help="re-render even on a cache hit")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("detect", help="detect corners in a capture -> observations.json")
    s.add_argument("capture", help="a capture folder")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_detect)

    s = sub.add_parser("calibrate", help="run one calibrator on a capture or observations.json -> calibration.json")
    s.add_argument("input", help="a capture folder (detected if needed) or an observations.json")
    s.add_argument("--method", required=True, help="a method name (see `uwbench methods`)")
    s.add_argument("--set", choices=["water", "air"], help="the set a single-set method (zhang) calibrates on")
    s.add_argument("--opt", action="append", metavar="KEY=VALUE", help="a method option; repeatable")
    s.add_argument("--out", help="calibration.json path (default INPUT/calibration_METHOD.json)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_calibrate)

    s = sub.add_parser("methods", help="list the calibrators, their assumptions and options")
    s.set_defaults(func=_cmd_methods)

    def _runner_args(s):
        s.add_argument("--out", help="report folder (default reports/EXPERIMENT)")
        s.add_argument("--captures", default="captures", help="where captures and cached calibrations live")
        s.add_argument("--workers", type=int, help="Dask worker processes (default: one per core; 1 = no Dask)")
        s.add_argument("--scheduler", help="a Dask scheduler address (tcp://host:8786) instead of a local cluster")
        s.add_argument("--quiet", action="store_true", help="no progress bars")

    s = sub.add_parser("run", help="run an experiment: paper (the seed papers' tables and figures) or ci (the gate's)")
    s.add_argument("experiment", choices=["paper", "ci"])
    _runner_args(s)
    s.set_defaults(func=_cmd_run)

    s = sub.add_parser("regress", help="run ci and compare with the committed baseline; exit 1 on any regression")
    s.add_argument("--baseline", help="baseline file (default reports/baseline/ci.json)")
    s.add_argument("--update", action="store_true", help="rewrite the baseline from this run (deliberately)")
    _runner_args(s)
    s.set_defaults(func=_cmd_regress)

    s = sub.add_parser("bench", help="performance benchmarks")
    s.add_argument("what", choices=["render", "methods"], help="render: s/image and corner error of the renderers; "
                   "methods: runtime of every calibrator on one observation set")
    s.add_argument("--spp", type=int, default=64, help="spp of the brute-force and path-traced references")
    s.add_argument("--views", help="render: views to average over [3]; methods: water views per set, "
                   "comma-separated, e.g. 10,30,60,120 [the preset's]")
    s.add_argument("--scale", type=float, default=1.0, help="resolution factor")
    s.add_argument("--preset", default="sun2024", help="methods: the scene whose synthetic corners are used")
    s.add_argument("--noise", type=float, default=0.2, help="methods: corner noise sigma (px)")
    s.add_argument("--repeats", type=int, default=3, help="methods: timed runs per method")
    s.add_argument("--methods", help="methods: comma-separated subset")
    s.add_argument("--air-fraction", type=float, help="methods, with --views: air views per water view [the preset's ratio]")
    s.add_argument("--board", help="methods: another board size, COLSxROWS inner corners (e.g. 9x6)")
    s.add_argument("--json", help="also write the table as JSON here")
    s.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from methods.base import CalibrationFileError, ObservationsError, OptionError
    from scenes.spec import SpecError

    try:
        return int(args.func(args) or 0)
    except (SpecError, FileNotFoundError, ValueError, ObservationsError, OptionError, CalibrationFileError) as exc:
        print(f"uwbench {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
