"""uwbench: a physically rendered benchmark suite for underwater (flat-port) camera calibration.

The installed namespace has three rooms by stage and one bottom layer:

- ``uwbench.scenes``: scene specs, the true optics, pose sampling, the Mitsuba renderer, captures;
- ``uwbench.methods``: the calibrators and the interface they share (never imports scenes or bench);
- ``uwbench.bench``: the user's-rig toolchain (``rig``), the truth-reading harness (``harness``),
  the execution runtime (``runtime``) and the command line (``cli``);
- ``uwbench.core``: what every room may use (errors, atomic files, JSON, content-hash caches).
"""

def __getattr__(name: str):
    # The version is looked up on first use: importlib.metadata costs every command ~80 ms at import.
    if name == "__version__":
        from importlib import metadata

        try:
            return metadata.version("uwbench")
        except metadata.PackageNotFoundError:  # a source tree that was never installed
            return "0+unknown"
    raise AttributeError(f"module 'uwbench' has no attribute {name!r}")
