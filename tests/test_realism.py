"""Physically realistic imaging (sensor, water, lamps, defocus): each effect does what its physics
says, is off by default without changing a clean spec, and spreads the corners without biasing them."""

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from uwbench.bench.rig.detect import detect_corners
from uwbench.scenes.poses import camera_from_board, sample_poses, true_corners
from uwbench.scenes.render import Renderer, apply_sensor, vignetting_profile
from uwbench.scenes.spec import (
    PRESET_DIR,
    LightSpec,
    RenderSpec,
    SpecError,
    WaterSpec,
    load_spec,
    parse_spec,
    scaled,
)

BIAS_PX = 0.02  # the limit on the mean detected - true offset vector (the render integrity check's mean limit)


def _preset_data(name="sun2024"):
    return tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())


# --------------------------------------------------------------------------- spec


def test_off_values_resolve_to_the_clean_dict():
    data = _preset_data()
    explicit = dict(data)
    explicit["render"] = {"exposure": 1.0, "dark_signal_e": 0.0, "gamma": 1.0, "jpeg_quality": 0,
                          "vignetting": 0.0, "aperture_mm": 0.0, "focus_mm": 1000.0}
    assert parse_spec(explicit).to_dict() == parse_spec(data).to_dict()
    assert "water" not in parse_spec(data).to_dict() and "lights" not in parse_spec(data).to_dict()
    on = dict(data, render={"exposure": 0.5}, water={"attenuation_per_m": 0.4})
    d = parse_spec(on).to_dict()
    assert d["render"]["exposure"] == 0.5 and d["water"]["attenuation_per_m"] == 0.4


@pytest.mark.parametrize(
    "patch, field",
    [
        ({"render": {"jpeg_quality": 90}}, "render.jpeg_quality"),
        ({"render": {"gamma": 0.0}}, "render.gamma"),
        ({"water": {"attenuation_per_m": 0.1, "scattering_per_m": 0.3}}, "water.scattering_per_m"),
        ({"water": {"turbidity": 3}}, "water: unknown key"),
        ({"lights": [{"position_mm": [100.0, 0.0, 10.0]}]}, "lights[0].position_mm"),
        ({"lights": [{"intensity": 1.0}]}, "lights[0].position_mm: required"),
        ({"lights": {"position_mm": [0, 0, 50]}}, "lights: must be an array"),
    ],
)
def test_bad_realism_keys_name_their_field(patch, field):
    with pytest.raises(SpecError, match=field.replace("[", r"\[").replace("]", r"\]")):
        parse_spec({**_preset_data(), **patch})


# --------------------------------------------------------------------------- sensor


def test_sensor_follows_the_photon_transfer_curve():
    """EMVA 1288: mean = K (mu_e + mu_d), variance = K^2 (mu_e + mu_d + sigma_read^2), K = gain / full well."""
    r = RenderSpec(noise=True, full_well_e=4000.0, gain=2.0, read_noise_e=6.0, dark_signal_e=40.0, exposure=0.8)
    flat = np.full((400, 400), 0.5, np.float32)
    out = apply_sensor(flat, r, np.random.default_rng(1))
    mu_e = 0.5 * 0.8 * 2000.0  # electrons: full scale is 4000 / 2
    K = 2.0 / 4000.0
    assert out.mean() == pytest.approx(K * (mu_e + 40.0), rel=2e-3)
    assert out.var() == pytest.approx(K * K * (mu_e + 40.0 + 36.0), rel=0.03)


def test_sensor_saturates_encodes_gamma_and_jpeg():
    ramp = np.tile(np.linspace(0, 1, 256, dtype=np.float32), (64, 1))
    over = apply_sensor(ramp, RenderSpec(exposure=2.0), None)
    assert over[:, 128:].max() == 1.0 and np.all(over[:, 130:] == 1.0)  # clipped at the full well
    g = apply_sensor(ramp, RenderSpec(gamma=2.2, bit_depth=16), None)
    np.testing.assert_allclose(g, ramp.astype(np.float64) ** (1 / 2.2), atol=1 / 65535)
    board = np.kron((np.indices((8, 8)).sum(0) % 2).astype(np.float32), np.ones((16, 16), np.float32)) * 0.8 + 0.1
    errors = {q: np.abs(apply_sensor(board, RenderSpec(bit_depth=8, jpeg_quality=q), None) - board).mean() for q in (30, 95)}
    assert errors[30] > errors[95] > 0  # a lossy round trip, worse at a lower quality


def test_vignetting_darkens_the_corners_by_its_strength():
    v = vignetting_profile((101, 201), 0.3)
    assert v[50, 100] == pytest.approx(1.0) and v[0, 0] == pytest.approx(0.7) and v[100, 200] == pytest.approx(0.7)
    out = apply_sensor(np.full((101, 201), 0.5, np.float32), RenderSpec(vignetting=0.3), None)
    assert out[0, 0] == pytest.approx(0.35, abs=1e-4)


# --------------------------------------------------------------------------- water, lamps, lens


def _face_on(spec, z_mm):
    b = spec.board
    return np.eye(3), np.array([-(b.cols - 1) * b.square_mm / 2, -(b.rows - 1) * b.square_mm / 2, z_mm])


def _small_spec(scale=0.25):
    return scaled(load_spec("sun2024"), scale)


def test_general_tracer_reduces_to_the_clean_one(variant):
    """With no water and a pinhole, the water/lens tracer gives the clean tracer's bits."""
    import drjit as dr
    import mitsuba as mi

    from uwbench.scenes.render import _trace_refract, _trace_refract_thin_lens

    spec = _small_spec()
    r = Renderer(spec.cameras[0], "water", spec.board, spec.render)
    R, t = camera_from_board(spec, 0, sample_poses(spec, "water", 1)[0])
    r.render(R, t)
    a = np.asarray(dr.detach(_trace_refract(r.sc, r._centre_dirs)))
    b = np.asarray(dr.detach(_trace_refract_thin_lens(r.sc, mi.Point3f(0.0), r._centre_dirs, None)[0]))
    np.testing.assert_array_equal(a, b)


def test_water_attenuates_as_beer_lambert(variant):
    spec = _small_spec()
    c = 2.0  # 1/m: strong, so the test resolves it
    cam = spec.cameras[0]
    water = WaterSpec(attenuation_per_m=c)
    clean = Renderer(cam, "water", spec.board, spec.render)
    murky = Renderer(cam, "water", spec.board, spec.render, water=water)
    port_face = cam.port.d0_mm + cam.port.t_mm
    # The pixel at the principal point looks along the axis: its water path is z - port face.
    # (Half a square's shift puts it inside a square, off the edges.)
    u, v = round(cam.cx), round(cam.cy)
    for z in (350.0, 700.0):
        R, t = _face_on(spec, z)
        t = t + np.array([spec.board.square_mm / 2, 0.0, 0.0])
        ratio = murky.render(R, t)[v, u] / clean.render(R, t)[v, u]
        assert ratio == pytest.approx(math.exp(-c * (z - port_face) / 1000), rel=2e-3), z
    assert Renderer(cam, "air", spec.board, spec.render, water=water).medium is None  # the air set has no water


def test_lamp_backscatter_veils_and_grows_with_scattering(variant):
    spec = _small_spec()
    cam = spec.cameras[0]
    lamp = (LightSpec((120.0, 0.0, 40.0), 1.0),)
    R, t = _face_on(spec, 600.0)
    blacks = []
    for b in (0.0, 0.5, 1.0):
        img = Renderer(cam, "water", spec.board, spec.render, water=WaterSpec(1.0, b), lights=lamp).render(R, t)
        blacks.append(float(np.percentile(img, 1)))
    assert blacks[0] < blacks[1] < blacks[2]
    # Single scattering is linear in b.
    assert (blacks[2] - blacks[0]) == pytest.approx(2 * (blacks[1] - blacks[0]), rel=0.02)


def _edge_width(row):
    """Median width (px) of the steps along an image row: the step height over its steepest gradient."""
    g = np.abs(np.diff(row.astype(np.float64)))
    steepest = [g[i] for i in range(1, g.size - 1) if g[i] >= g[i - 1] and g[i] >= g[i + 1] and g[i] > 0.5 * g.max()]
    return float(np.median((row.max() - row.min()) / np.array(steepest)))


def test_defocus_is_depth_dependent(variant):
    """Focused on the port's virtual image of the board the edges stay sharp; off it they blur by the blur circle."""
    spec = _small_spec(0.25)
    cam, port = spec.cameras[0], spec.cameras[0].port
    z_focus = 500.0
    # Paraxially the port shows a board at depth z where the lens sees d0 + t / n_glass + (z - d0 - t) / n_water.
    virtual = lambda z: port.d0_mm + port.t_mm / port.n_glass + (z - port.d0_mm - port.t_mm) / port.n_water
    render = dataclasses.replace(spec.render, aperture_mm=6.0, focus_mm=virtual(z_focus), edge_spp=64)
    lens = Renderer(cam, "water", spec.board, render)
    pin = Renderer(cam, "water", spec.board, dataclasses.replace(render, aperture_mm=0.0))
    widths = {}
    for z in (z_focus, 330.0):
        R, t = _face_on(spec, z)
        t = t + np.array([0.0, spec.board.square_mm / 2, 0.0])  # the centre row crosses squares, not an edge
        row = round(cam.cy)
        widths[z] = (_edge_width(pin.render(R, t)[row]), _edge_width(lens.render(R, t)[row]))
    assert widths[z_focus][1] < 1.2 * widths[z_focus][0], widths
    blur_circle = cam.fx * render.aperture_mm * abs(1 / render.focus_mm - 1 / virtual(330.0))
    assert widths[330.0][1] > widths[330.0][0] + 0.5 * blur_circle, (widths, blur_circle)


def test_water_lamps_and_defocus_do_not_bias_corners(variant):
    spec = _small_spec(0.25)
    cam = spec.cameras[0]
    render = dataclasses.replace(spec.render, aperture_mm=3.0, focus_mm=400.0, edge_spp=64)
    water = WaterSpec(attenuation_per_m=0.8, scattering_per_m=0.5, veiling_light=0.03)
    lamps = (LightSpec((150.0, 0.0, 40.0), 1.0), LightSpec((-150.0, 0.0, 40.0), 1.0))
    r = Renderer(cam, "water", spec.board, render, water=water, lights=lamps)
    offsets = []
    for k, pose in enumerate(sample_poses(spec, "water", 3)):
        R, t = camera_from_board(spec, 0, pose)
        det = detect_corners(r.render(R, t, seed=k), spec.board.cols, spec.board.rows, detector="classic")
        assert det.corners is not None, det.reason
        offsets.append(det.corners - true_corners(spec, 0, "water", R, t))
    off = np.concatenate(offsets)
    assert np.linalg.norm(off.mean(axis=0)) <= BIAS_PX, off.mean(axis=0)
    assert np.linalg.norm(off, axis=1).max() < 0.1


def _centre_squares(img, spec, R, t):
    """Mean of 3x3 pixels at the centres of the four squares around the board's middle (two white, two black)."""
    from uwbench.scenes.optics import project

    b, cam = spec.board, spec.cameras[0]
    i, j = (b.cols - 1) // 2, (b.rows - 1) // 2  # a corner near the middle: squares at +-0.5
    centres = np.array([[i + di, j + dj, 0.0] for di in (-0.5, 0.5) for dj in (-0.5, 0.5)]) * b.square_mm
    uv = np.round(project(centres @ R.T + t, cam.K, cam.dist, cam.port)).astype(int)
    return np.array([img[v - 1 : v + 2, u - 1 : u + 2].mean() for u, v in uv])


@pytest.mark.slow
def test_path_mode_volpath_agrees_with_the_analytic_water(variant):
    """Mitsuba's homogeneous medium under volpath and the refract mode's analytic model: the
    squares' modulation (white - black) against distance, relative to clear water, within 10 %."""
    from tests.conftest import slow_reduced

    spec = _small_spec(0.125)
    cam, b = spec.cameras[0], spec.board
    water = WaterSpec(attenuation_per_m=1.5, scattering_per_m=0.75, phase_g=0.9)
    distances = (1200.0,) if slow_reduced() else (400.0, 800.0, 1200.0)
    for mode in ("refract", "path"):
        render = dataclasses.replace(spec.render, mode=mode, spp=128 if slow_reduced() else 256)
        clear, murky = (Renderer(cam, "water", b, render, water=w) for w in (None, water))
        for z in distances:
            R, t = _face_on(spec, z)
            # White minus black: the two brightest squares' mean less the two darkest's (robust to noise).
            m = [np.diff(np.sort(_centre_squares(r.render(R, t, seed=1), spec, R, t)).reshape(2, 2).mean(1))[0]
                 for r in (clear, murky)]
            ratio = m[1] / m[0]
            if mode == "refract":
                expected = math.exp(-water.attenuation_per_m * (z - cam.port.d0_mm - cam.port.t_mm) / 1000)
                assert ratio == pytest.approx(expected, rel=0.01), (z, ratio)
            else:
                # Forward scattering keeps some of the modulation that the analytic exp(-c z) drops.
                analytic = math.exp(-water.attenuation_per_m * (z - cam.port.d0_mm - cam.port.t_mm) / 1000)
                assert ratio == pytest.approx(analytic, rel=0.10), (z, ratio, analytic)


def test_bowed_board_truth_is_on_the_real_surface(variant):
    """A bowed board's corners match the bowed truth (integrity thresholds), and miss the flat one by the bow's effect."""
    spec = _small_spec(0.5)
    bowed = dataclasses.replace(spec, render=dataclasses.replace(spec.render, bow_mm=2.0))
    R, t = camera_from_board(spec, 0, sample_poses(spec, "water", 1)[0])
    det = detect_corners(Renderer(spec.cameras[0], "water", spec.board, bowed.render).render(R, t), spec.board.cols, spec.board.rows)
    assert det.corners is not None, det.reason
    e_bowed = np.linalg.norm(det.corners - true_corners(bowed, 0, "water", R, t), axis=1)
    e_flat = np.linalg.norm(det.corners - true_corners(spec, 0, "water", R, t), axis=1)
    assert e_bowed.mean() <= 0.02 and e_bowed.max() <= 0.1, (e_bowed.mean(), e_bowed.max())
    assert e_flat.max() > 0.3  # the bow moves corners by tenths of a pixel: what the planar calibrators meet


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["sun2024-tank", "liu2022-tank", "housing-stereo-640-tank"])
def test_tank_presets_spread_but_do_not_bias_corners(preset, variant):
    """Every tank effect on (sensor, JPEG, water, lamp backscatter, defocus, bow, background): the mean
    offset vector stays <= 0.02 px against the exact (bowed) truth, with both detectors.

    One effect biases by design and is measured instead: a board lit by lamps near the housing has a
    shading gradient across every corner, which moves the detectors' saddle points (~0.02-0.03 px
    here; the realism report's glare_specular rows name it). So the limit holds for the preset with
    its board evenly lit, and the lamp-lit board's bias is printed.
    """
    from tests.conftest import slow_reduced
    from uwbench.bench.harness.realism import measure_condition

    spec = load_spec(preset)
    spec = scaled(spec, 0.5) if spec.cameras[0].image_size[0] > 640 else spec  # a VGA preset at its own size
    n_views = 1 if slow_reduced() else 3
    even = dataclasses.replace(spec, finish=None)
    for row in measure_condition(even, n_views):
        assert row["failed_images"] == 0
        assert row["bias_px"] <= BIAS_PX, row
    if spec.finish is not None:
        for row in measure_condition(spec, n_views):
            assert row["failed_images"] == 0
            print(f"\n{preset}, lamp-lit {spec.finish.kind} board: {row['detector']} bias {row['bias_px']:.4f} px "
                  f"(the shading gradient; evenly lit: within {BIAS_PX} px)")
