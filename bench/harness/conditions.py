"""Imaging conditions of the paper experiment: ``clean`` renders and ``tank`` renders of the same scenes.

A condition changes how a scene is imaged, never what the scene is: ``tank`` takes a scene's
spec and replaces its imaging tables (IMAGING_TABLES: the sensor, lens, board bow and edge sampling
of ``[render]``, the ``[water]`` medium, the ``[[lights]]``, the board's ``[finish]`` under them and the
``[background]``) with those of the tank preset written
for that paper's rig (TANK_PRESET), and names it NAME-tank. The rig, port, board, views, priors
and seeds stay those of the scene, so the two conditions of a table differ only by the physics of
the images. ``clean`` is the scene as its preset defines it.
"""

from __future__ import annotations

import copy
import tomllib

from uwbench.core.errors import DataError

CONDITIONS = ("clean", "tank")
# The spec tables that describe the imaging, not the scene.
IMAGING_TABLES = ("render", "water", "lights", "finish", "background")
# Each paper scene's tank parameters: the tank preset of the same paper and rig family (each preset
# documents where its numbers come from).
TANK_PRESET = {"sun2024": "sun2024-tank", "sun2024-tilted": "sun2024-tank", "liu2022-sim": "liu2022-tank",
               "housing-stereo-640": "housing-stereo-640-tank"}


class ConditionError(DataError):
    """An unknown condition, or a scene that has no tank parameters."""


def preset_data(name: str) -> dict:
    """A preset's raw TOML tables."""
    from uwbench.scenes.spec import PRESET_DIR

    return tomllib.loads((PRESET_DIR / f"{name}.toml").read_text(encoding="utf-8"))


def check_conditions(conditions) -> tuple[str, ...]:
    conditions = tuple(conditions)
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise ConditionError(f"--condition: {', '.join(bad) or 'none given'}: choose from {', '.join(CONDITIONS)} (or 'both')")
    return conditions


def with_condition(data: dict, condition: str) -> dict:
    """A scene's raw spec tables under ``condition`` (a new dict; ``data`` is not changed)."""
    check_conditions([condition])
    if condition == "clean":
        return copy.deepcopy(data)
    name = data.get("name", "")
    if name not in TANK_PRESET:
        raise ConditionError(f"condition {condition!r}: scene {name!r} has no tank parameters; scenes with them: "
                             f"{', '.join(TANK_PRESET)}")
    tank = preset_data(TANK_PRESET[name])
    out = {k: copy.deepcopy(v) for k, v in data.items() if k not in IMAGING_TABLES}
    out |= {k: copy.deepcopy(tank[k]) for k in IMAGING_TABLES if k in tank}
    out["name"] = f"{name}-{condition}"
    # sun2024 (housing-stereo-640) under tank is the sun2024-tank (housing-stereo-640-tank) preset itself: the same description too, so the two
    # resolve to one spec and share one capture instead of re-rendering each other's.
    out["description"] = (tank.get("description", "") if out["name"] == tank.get("name") else
                          f"{data.get('description', name)}; imaged under {TANK_PRESET[name]}'s tank conditions")
    return out


def condition_spec(preset: str, condition: str):
    """The SceneSpec of a preset under ``condition``."""
    from uwbench.scenes.spec import parse_spec

    return parse_spec(with_condition(preset_data(preset), condition), f"preset {preset} ({condition})")


def condition_note(spec, condition: str) -> str:
    """One sentence for a report header: what the condition's images are."""
    if condition == "clean":
        return ("Condition: clean — noise-free renders (the scene's preset as it is: no sensor noise, no water medium, "
                "pinhole focus, flat board).")
    base = spec.name.removesuffix(f"-{condition}")
    r, w = spec.render, spec.water
    parts = []
    if r.noise:
        parts.append(f"sensor noise (full well {r.full_well_e:g} e-, read {r.read_noise_e:g} e-, gain {r.gain:g})")
    parts.append(f"{r.bit_depth}-bit" + (f" gamma {r.gamma:g}" if r.gamma != 1 else "") + (f" JPEG q{r.jpeg_quality}" if r.jpeg_quality else ""))
    if r.aperture_mm:
        parts.append(f"thin-lens defocus (pupil {r.aperture_mm:g} mm, focus {r.focus_mm:g} mm)")
    if r.psf_sigma_px:
        parts.append(f"PSF σ {r.psf_sigma_px:g} px")
    if r.vignetting:
        parts.append(f"vignetting {r.vignetting:g}")
    if r.bow_mm:
        parts.append(f"board bow {r.bow_mm:g} mm")
    if w is not None:
        parts.append(f"water c {w.attenuation_per_m:g}/m, b {w.scattering_per_m:g}/m")
    if spec.lights:
        parts.append(f"{len(spec.lights)} lamp(s) (backscatter)")
    if spec.finish is not None:
        parts.append(f"{spec.finish.kind} board lit by the lamps")
    if spec.background is not None:
        parts.append(f"{spec.background.kind} background at {spec.background.distance_mm:g} mm")
    return (f"Condition: tank — scene `{base}` imaged with the imaging tables ([render], [water], [[lights]], [finish], [background]) of preset "
            f"`{TANK_PRESET.get(base, '?')}`: " + ", ".join(parts) + ".")
