"""The ``uwbench`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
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

    s = sub.add_parser("bench", help="performance benchmarks")
    s.add_argument("what", choices=["render"], help="render: s/image and corner error of the renderers")
    s.add_argument("--spp", type=int, default=64, help="spp of the brute-force and path-traced references")
    s.add_argument("--views", type=int, default=3, help="views to average over")
    s.add_argument("--scale", type=float, default=1.0, help="resolution factor")
    s.add_argument("--json", help="also write the table as JSON here")
    s.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from scenes.spec import SpecError

    try:
        return int(args.func(args) or 0)
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"uwbench {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
