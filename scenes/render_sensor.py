"""The camera's sensor on a rendered linear image: vignetting, blur, exposure, noise, quantisation, JPEG."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from uwbench.scenes.render_backend import RenderError

if TYPE_CHECKING:
    from uwbench.scenes.spec_model import RenderSpec


@functools.lru_cache(maxsize=2)
def vignetting_profile(shape: tuple[int, int], strength: float) -> np.ndarray:
    """Relative illumination 1 - strength (r / r_corner)^2 about the image centre: the even
    polynomial vignetting model's first term (Goldman 2010, IEEE TPAMI 32(12)), ``strength`` lost at the corners.

    Remembered (read-only) for the last two image sizes: a capture's images share it, and building
    it anew cost 0.1-0.2 s a 3-megapixel image, a third of the tank sensor's time.
    """
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    r2 = ((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    profile = 1.0 - strength * r2
    profile.setflags(write=False)
    return profile


def apply_sensor(img: np.ndarray, render: RenderSpec, rng: np.random.Generator) -> np.ndarray:
    """An EMVA 1288-style camera on the linear image; returns stored values in [0, 1].

    In order: vignetting and PSF blur (optics), exposure; photo-electrons (full_well_e / gain per
    full scale) plus dark signal, with shot noise (Poisson) and read noise (Gaussian) when render.noise;
    saturation at the full well; gain to digital numbers, i.e. quantisation to bit_depth (the system
    gain K = gain (2^bit_depth - 1) / full_well_e DN per electron); then the output encoding (gamma) and
    a JPEG round trip. Every step is skipped at its off value, so old specs give the same bits.
    """
    import cv2

    out = img.astype(np.float64)
    if render.vignetting > 0:
        out = out * vignetting_profile(out.shape, render.vignetting)
    if render.psf_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), render.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if render.exposure != 1.0:
        out = out * render.exposure
    # Electrons per full scale: the gain amplifies, so fewer electrons fill the digital range.
    full_scale_e = render.full_well_e / render.gain if render.gain != 1.0 else render.full_well_e
    if render.noise:
        mean_e = np.clip(out, 0, None) * full_scale_e
        if render.dark_signal_e > 0:
            mean_e = mean_e + render.dark_signal_e
        electrons = rng.poisson(mean_e).astype(np.float64)
        if render.read_noise_e > 0:
            electrons += rng.normal(0.0, render.read_noise_e, out.shape)
        out = electrons / full_scale_e
    elif render.dark_signal_e > 0:
        out = out + render.dark_signal_e / full_scale_e
    levels = (1 << render.bit_depth) - 1
    out = np.clip(out, 0.0, 1.0)
    if render.gamma != 1.0:
        out = out ** (1.0 / render.gamma)
    out = np.round(out * levels) / levels
    if render.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", np.round(out * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, render.jpeg_quality])
        if not ok:
            raise RenderError(f"render.jpeg_quality = {render.jpeg_quality}: OpenCV could not encode the JPEG")
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float64) / 255.0
    return out
