"""Small scenes for the bundle and submission tests: port values and a baseline no other number of a
bundle is likely to spell, rendered at half of 640 x 480 in seconds; 3 in-air views each, what
refractive_ba and sun_ga take their intrinsics from (tests/test_suite.py)."""

from __future__ import annotations

from uwbench.scenes.spec import parse_spec, scaled

PORT_LEFT = {"tilt_deg": 2.7, "tilt_azimuth_deg": 41.0, "d0_mm": 23.7189, "t_mm": 6.4213, "n_air": 1.0, "n_glass": 1.49,
             "n_water": 1.333}
PORT_RIGHT = {**PORT_LEFT, "tilt_deg": 1.9, "tilt_azimuth_deg": 203.0, "d0_mm": 21.5837}
BASELINE_MM = 87.3412


def _camera(name: str, port: dict, **extra) -> dict:
    return {"name": name, "image_size": [640, 480], "fx": 520.0, "dist": [-0.04, 0.01, 0.0, 0.0, 0.0], "port": port, **extra}


def stereo_spec():
    """Two cameras with tilted ports; the priors say a 6 mm port (it is 6.4213) and give no d0."""
    return scaled(parse_spec({
        "name": "bundle-stereo", "seed": 7, "description": "bundle tests: a stereo rig",
        "board": {"cols": 9, "rows": 6, "square_mm": 25.0},
        "cameras": [_camera("left", PORT_LEFT),
                    _camera("right", PORT_RIGHT, rig_from_camera={"rvec": [0.0, -0.05, 0.0], "t": [BASELINE_MM, 0.0, 0.0]})],
        "views": {"water": 5, "air": 3, "distance_mm": [350.0, 650.0], "max_board_tilt_deg": 35.0},
        "priors": {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.333, "t_mm": 6.0},
    }), 0.5)


def mono_spec():
    """One camera, 6 water views (the last held out by default): what zhang calibrates."""
    return scaled(parse_spec({
        "name": "bundle-mono", "seed": 11, "description": "bundle tests: one camera",
        "board": {"cols": 9, "rows": 6, "square_mm": 25.0},
        "cameras": [_camera("cam0", PORT_LEFT)],
        "views": {"water": 6, "air": 3, "distance_mm": [350.0, 650.0], "max_board_tilt_deg": 35.0},
        "priors": {"n_air": 1.0, "n_glass": 1.5, "n_water": 1.333, "t_mm": 6.0},
    }), 0.5)
