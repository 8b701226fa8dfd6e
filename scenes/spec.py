"""Scene specs: TOML files (or presets) validated into frozen dataclasses. The scenes room's entry.

``load_spec`` reads a spec file or a preset; the model is scenes.spec_model, the TOML tables are
read by scenes.spec_parse, the physical checks are scenes.spec_checks and ``scaled`` is
scenes.spec_scaling. Every name other rooms use is importable from here.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from uwbench.scenes.spec_checks import (
    COPLANAR_TOL_DEG,
    COPLANAR_TOL_MM,
    MAX_IMAGE_PIXELS,
    MIN_IMAGE_SIDE_PX,
    MIN_SPHERE_DIAMETER_PX,
    NAME_PATTERN,
    NAME_RULE,
    check_scene_name,
    image_border_rays,
    port_plane_in_rig,
)
from uwbench.scenes.spec_model import (
    BACKGROUND_KINDS,
    BOARD_TYPES,
    CHARUCO_KEYS,
    DEFAULT_CHARUCO_DICTIONARY,
    DEFAULT_MARKER_RATIO,
    DISPERSION_KEYS,
    FINISH_KINDS,
    REALISM_RENDER_DEFAULTS,
    RENDER_MODES,
    BackgroundSpec,
    BoardSpec,
    CameraSpec,
    FinishSpec,
    LightSpec,
    PriorsSpec,
    RenderSpec,
    SceneSpec,
    SpecError,
    SphereBarSpec,
    ViewsSpec,
    WaterSpec,
    bowed_points,
)
from uwbench.scenes.spec_parse import MAX_CAMERAS, charuco_dictionary_names, charuco_markers_needed, parse_board_table, parse_spec
from uwbench.scenes.spec_scaling import ScaleError, scaled

__all__ = [
    "BACKGROUND_KINDS", "BOARD_TYPES", "CHARUCO_KEYS", "COPLANAR_TOL_DEG", "COPLANAR_TOL_MM", "DEFAULT_CHARUCO_DICTIONARY",
    "DEFAULT_MARKER_RATIO", "DISPERSION_KEYS", "FINISH_KINDS", "MAX_CAMERAS", "MAX_IMAGE_PIXELS", "MIN_IMAGE_SIDE_PX",
    "MIN_SPHERE_DIAMETER_PX", "NAME_PATTERN", "NAME_RULE", "PRESET_DIR", "REALISM_RENDER_DEFAULTS", "RENDER_MODES",
    "BackgroundSpec", "BoardSpec", "CameraSpec", "FinishSpec", "LightSpec", "PriorsSpec", "RenderSpec", "ScaleError",
    "SceneSpec", "SpecError", "SphereBarSpec", "ViewsSpec", "WaterSpec", "image_border_rays", "parse_board_table",
    "bowed_points", "charuco_dictionary_names", "charuco_markers_needed", "check_scene_name", "load_spec", "parse_spec",
    "port_plane_in_rig", "preset_names", "preset_summary", "scaled",
]

PRESET_DIR = Path(str(resources.files("uwbench.scenes") / "presets"))


def load_spec(spec_or_preset: str | Path) -> SceneSpec:
    """A spec from a TOML path or a preset name (see :func:`preset_names`)."""
    p = Path(spec_or_preset)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SpecError(f"spec file {str(p)!r} does not exist")
        source = str(p)
    else:
        p = PRESET_DIR / f"{spec_or_preset}.toml"
        if not p.is_file():
            raise SpecError(
                f"{spec_or_preset!r} is neither a spec file nor a preset; presets: {', '.join(preset_names())}"
            )
        source = f"preset {spec_or_preset}"
    try:
        data = tomllib.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise SpecError(f"{source}: not a UTF-8 text file; a spec is a TOML text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    return parse_spec(data, source)


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def preset_summary(name: str) -> str:
    """The first comment line of a preset file: what it reproduces."""
    for line in (PRESET_DIR / f"{name}.toml").read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""
