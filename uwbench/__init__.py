"""uwbench: a physically rendered benchmark suite for underwater (flat-port) camera calibration.

The installed namespace has three rooms by stage and one bottom layer:

- ``uwbench.scenes``: scene specs, the true optics, pose sampling, the Mitsuba renderer, captures;
- ``uwbench.methods``: the calibrators and the interface they share (never imports scenes or bench);
- ``uwbench.bench``: the user's-rig toolchain (``rig``), the truth-reading harness (``harness``),
  the execution runtime (``runtime``) and the command line (``cli``);
- ``uwbench.core``: what every room may use (errors, atomic files, JSON, content-hash caches).
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("uwbench")
except _metadata.PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
