"""Lit boards and backgrounds: a matte or laminated board under the lamps, and a textured
wall or floor behind it. Off by default without changing a spec; the shading follows the lamp's
inverse square, cosine and the water's attenuation; the glare sits where the lamp mirrors; the board
occludes the background; the truth still holds on the lit images."""

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from uwbench.bench.rig.detect import detect_corners
from uwbench.scenes.optics import project
from uwbench.scenes.poses import camera_from_board, sample_poses, true_corners
from uwbench.scenes.render import Renderer, background_texture
from uwbench.scenes.spec import PRESET_DIR, BackgroundSpec, FinishSpec, LightSpec, SpecError, WaterSpec, load_spec, parse_spec, scaled


def _data(name="sun2024"):
    return tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())


LAMP = {"position_mm": [150.0, 0.0, 40.0], "intensity": 0.3}


# --------------------------------------------------------------------------- spec


def test_default_and_explicit_off_values_keep_the_resolved_spec():
    plain = parse_spec({**_data(), "lights": [LAMP]})
    assert plain.finish is None and plain.background is None
    assert "finish" not in plain.to_dict() and "background" not in plain.to_dict()
    off = parse_spec({**_data(), "lights": [LAMP], "finish": {"kind": "emitter", "albedo": 0.5}, "background": {"kind": "none"}})
    assert off.to_dict() == plain.to_dict()
    lit = parse_spec({**_data(), "lights": [LAMP], "finish": {"kind": "glossy", "roughness": 0.05},
                      "background": {"kind": "wall", "distance_mm": 1500.0}})
    d = lit.to_dict()
    assert d["finish"]["kind"] == "glossy" and d["finish"]["roughness"] == 0.05 and d["background"]["kind"] == "wall"
    assert lit.content_hash() != plain.content_hash()


@pytest.mark.parametrize(
    "patch, field",
    [
        ({"finish": {"kind": "matte"}}, "finish.kind: must be one of"),
        ({"finish": {"kind": "diffuse"}}, "finish.kind: a diffuse board needs light"),
        ({"finish": {"kind": "glossy", "roughness": 0.0}, "lights": [LAMP]}, "finish.roughness"),
        ({"finish": {"kind": "glossy", "shine": 1}, "lights": [LAMP]}, "finish: unknown key"),
        ({"background": {"kind": "wall"}}, "background.kind: a wall is lit like the board"),
        ({"background": {"kind": "sky"}, "lights": [LAMP]}, "background.kind: must be one of"),
        ({"background": {"kind": "wall", "distance_mm": 800.0}, "lights": [LAMP]}, "background.distance_mm"),
        ({"background": {"kind": "floor", "distance_mm": 200.0}, "lights": [LAMP]}, "background.distance_mm"),
    ],
)
def test_bad_lighting_keys_name_their_field(patch, field):
    with pytest.raises(SpecError, match=field):
        parse_spec({**_data(), **patch})


def test_background_textures_are_seeded_and_wrap():
    for kind in ("wall", "floor"):
        bg = BackgroundSpec(kind=kind, albedo=0.4, contrast=0.5)
        a, b, other = background_texture(bg, 1), background_texture(bg, 1), background_texture(bg, 2)
        assert np.array_equal(a, b) and not np.array_equal(a, other)
        assert 0.0 <= a.min() and a.max() <= 1.0 and abs(a.mean() - 0.4) < 0.05
        # A seamless repeat: the jump across the seam is no larger than the texture's own steps.
        inner = np.abs(np.diff(a, axis=1)).max()
        assert np.abs(a[:, 0] - a[:, -1]).max() <= inner + 1e-6
    assert np.ptp(background_texture(BackgroundSpec(kind="wall", contrast=0.0), 1)) == 0.0


# --------------------------------------------------------------------------- shading


def _spec(scale=0.25):
    return scaled(load_spec("sun2024"), scale)


def _face_on(spec, z_mm, dx=0.0):
    b = spec.board
    return np.eye(3), np.array([-(b.cols - 1) * b.square_mm / 2 + dx, -(b.rows - 1) * b.square_mm / 2, z_mm])


def test_matte_board_follows_inverse_square_cosine_and_both_water_legs(variant):
    """The principal-point pixel, inside a white square, against the analytic diffuse radiance."""
    spec = _spec()
    cam = spec.cameras[0]
    lamp = LightSpec((120.0, 0.0, 40.0), 0.4)
    c = 1.5  # /m: strong, so both legs' attenuation is resolved
    finish = FinishSpec(kind="diffuse", albedo=0.8, ambient=0.05)
    r = Renderer(cam, "water", spec.board, spec.render, WaterSpec(attenuation_per_m=c), (lamp,), finish)
    face = cam.port.d0_mm + cam.port.t_mm
    u, v = round(cam.cx), round(cam.cy)
    for z in (350.0, 700.0):
        R, t = _face_on(spec, z, dx=spec.board.square_mm / 2)  # the axis meets a white square's middle
        pixel = r.render(R, t)[v, u]
        lx, _, lz = lamp.position_mm
        dist = math.hypot(lx, z - lz)
        cos_i = (z - lz) / dist
        E = lamp.intensity * (1000.0 / dist) ** 2 * cos_i * math.exp(-c * dist / 1000)  # lamp units: E / pi
        expected = spec.render.white_level * finish.albedo * (E + finish.ambient) * math.exp(-c * (z - face) / 1000)
        assert pixel == pytest.approx(expected, rel=2e-3), z


def test_glare_sits_where_the_lamp_mirrors_and_grows_with_specular(variant):
    """Glossy minus matte peaks at the projection (through the port) of the lamp's mirror image in the board plane."""
    spec = _spec()
    cam, b = spec.cameras[0], spec.board
    lamp = LightSpec((60.0, -30.0, 40.0), 0.4)
    z = 450.0
    R, t = _face_on(spec, z)
    centres = dataclasses.replace(spec.render, edge_spp=1)  # pixel centres only: the two renders sample alike
    matte = Renderer(cam, "water", b, centres, None, (lamp,), FinishSpec(kind="diffuse")).render(R, t)
    glare = {}
    for s in (1.0, 4.0):
        img = Renderer(cam, "water", b, centres, None, (lamp,), FinishSpec(kind="glossy", specular=s)).render(R, t)
        glare[s] = img - matte
    mirror = np.array([[lamp.position_mm[0], lamp.position_mm[1], 2 * z - lamp.position_mm[2]]])
    expected_uv = project(mirror, cam.K, cam.dist, cam.port)[0]
    v, u = np.unravel_index(np.argmax(glare[1.0]), matte.shape)
    assert np.hypot(u - expected_uv[0], v - expected_uv[1]) < 3.0, ((u, v), expected_uv)
    assert glare[1.0].min() >= -1e-6 and glare[1.0].max() > 0.01
    np.testing.assert_allclose(glare[4.0], 4 * glare[1.0], atol=1e-5)  # the coat's reflection scales linearly


def test_board_occludes_the_background_and_shadows_it(variant):
    spec = _spec()
    cam, b = spec.cameras[0], spec.board
    lamps = (LightSpec((150.0, 0.0, 40.0), 0.4),)
    finish = FinishSpec(kind="diffuse")
    wall = BackgroundSpec(kind="wall", distance_mm=1200.0, contrast=0.0)
    R, t = _face_on(spec, 500.0)
    # Pixel centres only: supersampling's per-pixel shifts follow the list of edge pixels, which the wall changes.
    centres = dataclasses.replace(spec.render, edge_spp=1)
    void = Renderer(cam, "water", b, centres, None, lamps, finish).render(R, t)
    walled = Renderer(cam, "water", b, centres, None, lamps, finish, wall, 1).render(R, t)
    board_px = void > 1e-4
    assert np.array_equal(walled[board_px], void[board_px])  # every pixel that sees the board is unchanged
    seen = walled[~board_px]
    assert seen.min() >= 0.0 and np.median(seen) > 0.01  # the wall is lit where the void was black
    # The lamp at +x throws the board's shadow onto the wall towards -x of the board: dark wall pixels there.
    rows = slice(round(cam.cy) - 2, round(cam.cy) + 3)
    left = walled[rows, : int(np.argmax(board_px[round(cam.cy)]))]
    assert left.min() < 0.2 * np.median(seen)


# --------------------------------------------------------------------------- truth


def test_evenly_lit_board_before_a_wall_keeps_the_truth(variant):
    """A matte board in even light before a tiled wall, no sensor noise: the integrity thresholds (mean 0.02 px,
    max 0.1 px). Lamp light is left out on purpose: its shading gradient moves corners by ~0.06 px
    (measured; `uwbench run realism` reports it as an effect), which is the detector meeting real light,
    not an error of the truth."""
    spec = _spec(0.5)
    lit = dataclasses.replace(spec, finish=FinishSpec(kind="diffuse", ambient=1.0),
                              background=BackgroundSpec(kind="wall", distance_mm=1500.0))
    r = Renderer.for_spec(lit, lit.cameras[0], "water")
    errors = []
    for pose in sample_poses(lit, "water", 2):
        R, t = camera_from_board(lit, 0, pose)
        det = detect_corners(r.render(R, t), lit.board.cols, lit.board.rows, detector="classic")
        assert det.corners is not None, det.reason
        errors.append(np.linalg.norm(det.corners - true_corners(lit, 0, "water", R, t), axis=1))
    e = np.concatenate(errors)
    assert e.mean() <= 0.02 and e.max() <= 0.1, (e.mean(), e.max())


@pytest.mark.slow
def test_path_mode_lit_matte_board_matches_the_refract_shading(variant):
    """Mitsuba's path tracer (a diffuse BSDF under a point lamp, through the dielectric port) against
    the refract mode's analytic shading, square by square (3x3-pixel means at the square centres).

    The tolerances come from the path tracer's noise at 64 spp (measured at this scale: the per-square
    ratio's spread is ~1 % in clear water, 4-10 % in water, where volpath samples the free-flight
    distances): each square within 5 % in clear water and their mean within 1.5 %; in absorbing water
    the mean over the white squares within 5 %. The laminate is not compared: Mitsuba's roughplastic
    weights its diffuse base by the coat's Fresnel transmission, which the refract mode's additive
    GGX coat leaves out (under water the coat reflects ~0.35 %, so the two differ by about that).
    """
    from tests.conftest import slow_reduced

    spec = scaled(load_spec("sun2024"), 0.125)
    cam, b = spec.cameras[0], spec.board
    lamp = LightSpec((120.0, 0.0, 40.0), 0.4)
    finish = FinishSpec(kind="diffuse", albedo=0.8)
    square_centres = np.array([[i + 0.5, j + 0.5, 0.0] for i in range(-1, b.cols) for j in range(-1, b.rows)]) * b.square_mm
    white = np.array([(i + j) % 2 == 0 for i in range(-1, b.cols) for j in range(-1, b.rows)])
    distances = (500.0,) if slow_reduced() else (350.0, 700.0)
    for water in (None, WaterSpec(attenuation_per_m=1.5)):
        for z in distances:
            R, t = _face_on(spec, z)
            uv = np.round(project(square_centres @ R.T + t, cam.K, cam.dist, cam.port)).astype(int)
            means = {}
            for mode in ("refract", "path"):
                render = dataclasses.replace(spec.render, mode=mode, spp=64)
                img = Renderer(cam, "water", b, render, water, (lamp,), finish).render(R, t, seed=1)
                means[mode] = np.array([img[v - 1 : v + 2, u - 1 : u + 2].mean() for u, v in uv])
            if means["refract"][white].mean() < means["refract"][~white].mean():
                white = ~white  # the board's first square is black: the parity is the other way round
            ratio = means["path"][white] / means["refract"][white]
            if water is None:
                assert np.all(np.abs(ratio - 1.0) < 0.05), (z, ratio)
                assert ratio.mean() == pytest.approx(1.0, abs=0.015), z
            else:
                assert ratio.mean() == pytest.approx(1.0, abs=0.05), z
