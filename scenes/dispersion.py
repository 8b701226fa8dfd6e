"""Chromatic dispersion of the port: the water's and the glass's index per wavelength band.

Mitsuba's ``dielectric`` takes one index, so a dispersive scene is rendered once per band with
that band's indices and the band images are summed with the sensor's spectral response
(scenes.render.Renderer). The spec's port ``n_water`` / ``n_glass`` are the indices at
``reference_nm``: the truth's ``corners`` are for that wavelength, and every band's index is the
reference value moved along the material's dispersion curve:

- water: Daimon & Masumura 2007 (Appl. Opt. 46(18), 3811-3820), the four-term Sellmeier fit for
  pure water at 20 C (n = 1.3396 at 450 nm, 1.3347 at 550 nm, 1.3317 at 650 nm), shifted by a
  constant so it passes through the port's n_water at reference_nm (salinity and temperature move
  the curve nearly in parallel over the visible);
- glass: a two-term Cauchy law n = A + B / lambda^2 through the port's n_glass at reference_nm,
  with B from the Abbe number V_d = (n_d - 1) / (n_F - n_C) (Fraunhofer d, F, C lines), the
  number a glass datasheet gives (Schott N-BK7 64.17, fused silica 67.82, PMMA about 57.2).

The air inside the housing is taken as non-dispersive (its index varies by 3e-6 over the visible).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from uwbench.scenes import optics

# Daimon & Masumura 2007, Table 3, pure water at 20.0 C: n^2 - 1 = sum A_i l^2 / (l^2 - B_i), l in um.
_DM2007_A = (5.684027565e-1, 1.726177391e-1, 2.086189578e-2, 1.130748688e-1)
_DM2007_B = (5.101829712e-3, 1.821153936e-2, 2.620722293e-2, 1.069792721e1)  # um^2
WATER_FORMULA = "Daimon & Masumura 2007, pure water at 20 C, shifted to the port's n_water at reference_nm"
GLASS_FORMULA = "Cauchy n = A + B / lambda^2 through the port's n_glass at reference_nm, B from the Abbe number V_d"

# Fraunhofer lines (nm) that define the Abbe number V_d = (n_d - 1) / (n_F - n_C).
LAMBDA_D_NM, LAMBDA_F_NM, LAMBDA_C_NM = 587.56, 486.13, 656.27
# The visible range the two fits are used in (Daimon & Masumura fit 182-1129 nm; a two-term Cauchy
# law holds for glasses over the visible only).
MIN_NM, MAX_NM = 380.0, 780.0

# The default bands are the blue, green and red channels of a colour camera (450 / 550 / 650 nm
# peaks), weighted by ITU-R BT.601's luma coefficients (0.114 B, 0.587 G, 0.299 R), which is the
# grey OpenCV's cvtColor(BGR2GRAY) makes of a colour image: the grey image a user detects on.
DEFAULT_BANDS_NM = (450.0, 550.0, 650.0)
DEFAULT_BAND_WEIGHTS = (0.114, 0.587, 0.299)
DEFAULT_REFERENCE_NM = 550.0
DEFAULT_GLASS_ABBE = 64.17  # Schott N-BK7 (n_d 1.5168): the crown glass of the default n_glass 1.52


def water_index_dm2007(nm: float) -> float:
    """Pure water's index at 20 C (Daimon & Masumura 2007), wavelength in nm."""
    l2 = (nm / 1000.0) ** 2
    return math.sqrt(1.0 + sum(a * l2 / (l2 - b) for a, b in zip(_DM2007_A, _DM2007_B)))


def water_index(nm: float, n_at_reference: float, reference_nm: float) -> float:
    """The water's index at ``nm``, the Daimon & Masumura curve through n_at_reference at reference_nm."""
    if nm == reference_nm:
        return n_at_reference  # exactly: the reference band's port is the spec's
    return n_at_reference + water_index_dm2007(nm) - water_index_dm2007(reference_nm)


def cauchy_b_nm2(n_at_reference: float, reference_nm: float, abbe_vd: float) -> float:
    """Cauchy's B (nm^2) of a glass with index n_at_reference at reference_nm and Abbe number V_d.

    With n = A + B / l^2: n_F - n_C = B k (k = 1/l_F^2 - 1/l_C^2) and n_d = n_ref + B (1/l_d^2 -
    1/l_ref^2), so V_d B k = n_ref - 1 + B (1/l_d^2 - 1/l_ref^2) gives B.
    """
    k = 1.0 / LAMBDA_F_NM**2 - 1.0 / LAMBDA_C_NM**2
    return (n_at_reference - 1.0) / (abbe_vd * k - (1.0 / LAMBDA_D_NM**2 - 1.0 / reference_nm**2))


def glass_index(nm: float, n_at_reference: float, reference_nm: float, abbe_vd: float) -> float:
    """The glass's index at ``nm`` (Cauchy through n_at_reference at reference_nm, dispersion from V_d)."""
    b = cauchy_b_nm2(n_at_reference, reference_nm, abbe_vd)
    return n_at_reference + b * (1.0 / nm**2 - 1.0 / reference_nm**2)


def band_key(nm: float) -> str:
    """A band's name in truth.json: its wavelength in nm as written ("450", "532.5")."""
    return f"{nm:g}"


def band_port(port: optics.FlatPort | None, nm: float, reference_nm: float, abbe_vd: float) -> optics.FlatPort | None:
    """The port with its glass and water indices at ``nm`` (the spec's are at reference_nm)."""
    if port is None or nm == reference_nm:
        return port
    return dataclasses.replace(
        port,
        n_glass=glass_index(nm, port.n_glass, reference_nm, abbe_vd),
        n_water=water_index(nm, port.n_water, reference_nm),
    )


def bands(render) -> list[tuple[float, float]]:
    """[(wavelength nm, weight)] of a RenderSpec: its bands with dispersion on, else the reference alone."""
    if not render.dispersion:
        return [(render.reference_nm, 1.0)]
    return list(zip(render.bands_nm, render.band_weights))


def band_cameras(cam, render) -> list[tuple[float, float, object]]:
    """[(nm, weight, camera with that band's port)] for a CameraSpec under a RenderSpec."""
    return [
        (nm, w, dataclasses.replace(cam, port=band_port(cam.port, nm, render.reference_nm, render.glass_abbe)))
        for nm, w in bands(render)
    ]


def combined_corners(corners_by_band: dict, weights: dict) -> np.ndarray:
    """The response-weighted mean of per-band corner positions: where a detector finds the corners
    of the band images' weighted sum (to first order in the bands' offsets, which are small against
    the edges' width; measured in tests/test_dispersion.py)."""
    total = sum(weights.values())
    return sum(np.asarray(corners_by_band[k], float) * (w / total) for k, w in weights.items())
