"""The ``uwbench`` command line: ``parser`` (the arguments, ``main`` and its one-line error contract)
and the commands by room (``rig_commands``: presets, render, detect, import, show, compare,
calibrate, measure, methods; ``harness_commands``: run, regress, sweep, bench, docs)."""

from uwbench.bench.cli.parser import build_parser, main

__all__ = ["build_parser", "main"]
