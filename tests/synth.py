"""Synthetic observations for the methods' tests: a preset with its port and priors edited."""

from __future__ import annotations

import dataclasses
import math

from uwbench.scenes import optics
from uwbench.scenes.spec import load_spec
from uwbench.scenes.synthetic import synthetic_capture


def spec_with(preset: str = "sun2024-tilted", *, tilt_deg=None, azimuth_deg=0.0, d0_mm=None, t_mm=None,
              n_glass=None, water=None, air=None, priors_exact=True, seed=None):
    spec = load_spec(preset)
    cams = []
    for cam in spec.cameras:
        p = cam.port
        normal = p.normal
        tilt, az = cam.tilt_deg, cam.tilt_azimuth_deg
        if tilt_deg is not None:
            tr, ar = math.radians(tilt_deg), math.radians(azimuth_deg)
            normal = (math.sin(tr) * math.cos(ar), math.sin(tr) * math.sin(ar), math.cos(tr))
            tilt, az = tilt_deg, azimuth_deg
        port = optics.FlatPort(normal, d0_mm if d0_mm is not None else p.d0_mm, t_mm if t_mm is not None else p.t_mm,
                               p.n_air, n_glass if n_glass is not None else p.n_glass, p.n_water)
        cams.append(dataclasses.replace(cam, port=port, tilt_deg=tilt, tilt_azimuth_deg=az))
    spec = dataclasses.replace(spec, cameras=tuple(cams))
    if water is not None or air is not None:
        spec = dataclasses.replace(spec, views=dataclasses.replace(
            spec.views, water=water if water is not None else spec.views.water, air=air if air is not None else spec.views.air))
    if priors_exact:
        p = spec.cameras[0].port
        spec = dataclasses.replace(spec, priors=dataclasses.replace(spec.priors, n_glass=p.n_glass, n_water=p.n_water, t_mm=p.t_mm))
    if seed is not None:
        spec = dataclasses.replace(spec, seed=seed)
    return spec


def observations(spec, noise_px: float = 0.0, seed: int = 0):
    return synthetic_capture(spec, noise_px, seed)


# A 160 x 90 single-camera scene that renders in a second: for the command-line tests.
TINY_SPEC = """name = "tiny"
seed = {seed}
[board]
cols = 9
rows = 6
square_mm = 25.0
[[cameras]]
name = "cam0"
image_size = [160, 90]
hfov_deg = 70.0
[cameras.port]
d0_mm = 20.0
t_mm = 10.0
[views]
water = {water}
air = 0
distance_mm = [500.0, 780.0]
max_board_tilt_deg = 30.0
margin_px = 3
[render]
edge_spp = 16
"""


def write_tiny_spec(folder, seed=3, water=3) -> str:
    """TINY_SPEC with this seed and number of water views, written into ``folder``; its path."""
    p = folder / f"tiny{seed}.toml"
    p.write_text(TINY_SPEC.format(seed=seed, water=water))
    return str(p)
