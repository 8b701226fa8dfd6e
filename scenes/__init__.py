"""Scenes: specs, true optics, board poses, the Mitsuba renderer and the capture cache."""

if __name__ != "uwbench.scenes":  # the folder imported by its own name (a checkout on sys.path): two copies of every class
    raise ImportError(f"{__name__} is uwbench's scenes room: import uwbench.scenes (pip install -e . from the checkout)")

