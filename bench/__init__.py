"""The bench: the user's-rig toolchain (rig), the truth-reading harness (harness), the execution runtime
(runtime) and the command line (cli)."""

if __name__ != "uwbench.bench":  # the folder imported by its own name (a checkout on sys.path): two copies of every class
    raise ImportError(f"{__name__} is uwbench's bench room: import uwbench.bench (pip install -e . from the checkout)")

