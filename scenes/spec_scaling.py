"""A scene at another resolution (``--scale``): intrinsics and image size scaled, geometry kept."""

from __future__ import annotations

import dataclasses
import math

from uwbench.core.errors import UsageError
from uwbench.scenes.spec_checks import MAX_IMAGE_PIXELS, MIN_IMAGE_SIDE_PX, _check_board_fits, _check_sphere_bar_fits, check_scene_name
from uwbench.scenes.spec_model import SceneSpec, SpecError


class ScaleError(SpecError, UsageError):
    """A resolution factor (``--scale``) that gives no usable image."""


def scaled(spec: SceneSpec, factor: float) -> SceneSpec:
    """The same scene at another resolution (tests use 1/4): K and image size scaled, geometry kept.

    Pixel centres stay at integer coordinates: a coordinate u maps to (u + 0.5) * f - 0.5. Raises
    ScaleError for a factor that is not positive and finite, or that gives an image below
    MIN_IMAGE_SIDE_PX or above MAX_IMAGE_PIXELS; the scaled scene is re-checked like a parsed one.
    """
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor <= 0:
        raise ScaleError(f"scale: must be a positive finite factor such as 0.25 or 2 (got {factor!r})")
    if factor == 1.0:
        return spec
    cams = []
    for cam in spec.cameras:
        w, h = cam.image_size
        # Compared as floats first: a factor like 1e300 must be refused, not overflow round().
        if (w * factor) * (h * factor) > MAX_IMAGE_PIXELS:
            highest = math.sqrt(MAX_IMAGE_PIXELS / (w * h))
            raise ScaleError(
                f"scale: {factor:g} makes {cam.name}'s {w} x {h} image {w * factor:.0f} x {h * factor:.0f} = "
                f"{w * h * factor * factor / 1e6:.3g} megapixels, over the renderer's budget of {MAX_IMAGE_PIXELS / 1e6:.1f} "
                f"(8K UHD); use a scale of at most {highest:.3g}"
            )
        sw, sh = round(w * factor), round(h * factor)
        if min(sw, sh) < MIN_IMAGE_SIDE_PX:
            lowest = MIN_IMAGE_SIDE_PX / min(w, h)
            raise ScaleError(
                f"scale: {factor:g} makes {cam.name}'s {w} x {h} image {sw} x {sh} px, below the usable minimum of "
                f"{MIN_IMAGE_SIDE_PX} px a side; use a scale of at least {lowest:.3g}"
            )
        cams.append(
            dataclasses.replace(
                cam,
                image_size=(sw, sh),
                fx=cam.fx * factor,
                fy=cam.fy * factor,
                cx=(cam.cx + 0.5) * factor - 0.5,
                cy=(cam.cy + 0.5) * factor - 0.5,
            )
        )
    views = dataclasses.replace(spec.views, margin_px=spec.views.margin_px * factor)
    bar = None if spec.sphere_bar is None else dataclasses.replace(spec.sphere_bar, margin_px=spec.sphere_bar.margin_px * factor)
    out = dataclasses.replace(spec, name=f"{spec.name}@{factor:g}", cameras=tuple(cams), views=views, sphere_bar=bar)
    for cam in out.cameras:
        if not (0 <= cam.cx <= cam.image_size[0] - 1 and 0 <= cam.cy <= cam.image_size[1] - 1):
            raise ScaleError(f"scale: {factor:g} moves {cam.name}'s principal point off the image ({cam.cx:.2f}, {cam.cy:.2f}); use a larger scale")
    check_scene_name(out.name, "scale")
    try:
        _check_board_fits(out)
    except SpecError as exc:
        raise ScaleError(f"scale: {factor:g} leaves no room for the board ({exc})") from None
    try:
        _check_sphere_bar_fits(out)
    except SpecError as exc:
        raise ScaleError(f"scale: {factor:g} leaves the sphere bar unmeasurable ({exc})") from None
    return out
