import copy
import tomllib

import numpy as np
import pytest

from uwbench.scenes.poses import PoseError, camera_from_board, sample_poses, true_corners
from uwbench.scenes.spec import PRESET_DIR, SpecError, load_spec, parse_spec, preset_names, scaled


def sun_data():
    return tomllib.loads((PRESET_DIR / "sun2024.toml").read_text())


def test_presets_load_and_are_documented():
    names = preset_names()
    assert {"sun2024", "sun2024-tilted", "liu2022", "liu2022-sim"} <= set(names)
    for name in names:
        spec = load_spec(name)
        text = (PRESET_DIR / f"{name}.toml").read_text()
        assert "Not in the paper" in text, f"{name}: document the values the paper does not give"
        assert spec.name == name


def test_preset_values_follow_the_papers():
    sun = load_spec("sun2024")
    assert sun.cameras[0].image_size == (1920, 1080)
    assert sun.cameras[0].fx == pytest.approx(960 / np.tan(np.radians(35)))
    assert (sun.board.cols, sun.board.rows, sun.board.square_mm) == (9, 6, 25.0)
    assert sun.cameras[0].port.normal == (0.0, 0.0, 1.0)
    tilted = load_spec("sun2024-tilted")
    assert np.degrees(np.arccos(tilted.cameras[0].port.normal[2])) == pytest.approx(3.0)
    liu = load_spec("liu2022")
    right = liu.camera("right")
    R, t = right.camera_from_rig
    np.testing.assert_allclose(t, [-1147.532, 5.206, 257.982], atol=1e-9)
    assert right.dist == (0.014, 0.008, -0.001, -0.024, 0.001)  # Table 2 reordered to OpenCV's
    sim = load_spec("liu2022-sim")
    assert sim.cameras[0].port.d0_mm == 30.0 and sim.cameras[0].port.t_mm == 0.0
    assert sim.views.water == 16


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda d: d["cameras"][0]["port"].update(n_glass=0.9), "cameras[0].port.n_glass"),
        (lambda d: d["cameras"][0]["port"].update(n_water=0.5), "cameras[0].port.n_water"),
        (lambda d: d["cameras"][0]["port"].update(t_mm=-1.0), "cameras[0].port.t_mm"),
        (lambda d: d["cameras"][0]["port"].update(d0_mm=0.0), "cameras[0].port.d0_mm"),
        (
            lambda d: (d["cameras"][0]["port"].pop("tilt_deg"), d["cameras"][0]["port"].update(normal=[0.1, 0.0, -1.0])),
            "cameras[0].port.normal",
        ),
        (lambda d: d["views"].update(distance_mm=[20.0, 780.0]), "views.distance_mm"),
        (lambda d: d["views"].update(distance_mm=[800.0, 300.0]), "views.distance_mm"),
        (lambda d: d["views"].update(distance_mm=[50.0, 60.0]), "views.distance_mm"),
        (lambda d: d["board"].update(cols=8), "board.cols/board.rows"),
        (lambda d: d["board"].update(colums=9), "board"),
        (lambda d: d["cameras"][0]["port"].update(tilt_degs=3.0), "cameras[0].port"),
        (lambda d: d.update(seeed=3), "spec"),
        (lambda d: d["render"].update(mode="raytrace") if "render" in d else d.update(render={"mode": "raytrace"}), "render.mode"),
        (lambda d: d["cameras"][0].update(image_size=[1920]), "cameras[0].image_size"),
        (lambda d: d["cameras"][0].update(dist=[-2.0, 0, 0, 0, 0]), "cameras[0].dist"),
    ],
)
def test_bad_specs_name_the_field(edit, field):
    data = copy.deepcopy(sun_data())
    edit(data)
    with pytest.raises(SpecError) as info:
        parse_spec(data)
    assert str(info.value).startswith(field), str(info.value)


def test_unknown_preset_lists_the_presets():
    with pytest.raises(SpecError, match="sun2024"):
        load_spec("no-such-preset")


def test_poses_keep_corners_inside_every_camera_and_repeat():
    spec = load_spec("liu2022")
    poses = sample_poses(spec, "water", 4)
    again = sample_poses(spec, "water", 4)
    for p, q in zip(poses, again):
        np.testing.assert_array_equal(p.R, q.R)
    for p in poses:
        for ci, cam in enumerate(spec.cameras):
            R, t = camera_from_board(spec, ci, p)
            uv = true_corners(spec, ci, "water", R, t)
            w, h = cam.image_size
            m = spec.views.margin_px
            assert uv.min() >= m and uv[:, 0].max() <= w - 1 - m and uv[:, 1].max() <= h - 1 - m
            # The board faces the camera within the tilt limit.
            centre = R @ np.array([390.0, 300.0, 0.0]) + t
            cos_tilt = R[:, 2] @ centre / np.linalg.norm(centre)
            assert np.degrees(np.arccos(cos_tilt)) <= spec.views.max_board_tilt_deg + 1e-9


def test_distance_levels_are_used():
    spec = load_spec("liu2022")
    d = [p.distance_mm for p in sample_poses(spec, "water", 6)]
    assert all(abs(x - lvl) <= 0.031 * lvl for x, lvl in zip(d, [1500, 1500, 2000, 2000, 2500, 2500]))


def test_impossible_poses_fail_fast_with_a_message():
    data = sun_data()
    data["views"]["margin_px"] = 300.0  # fits at the far distance, not at the near one
    data["views"]["max_board_tilt_deg"] = 0.0
    spec = parse_spec(data)
    with pytest.raises(PoseError, match="views"):
        sample_poses(spec, "water", 10)  # the first view is drawn from the nearest tenth of the range


def test_scaled_spec_keeps_pixel_centre_convention():
    spec = load_spec("sun2024")
    half = scaled(spec, 0.5)
    c, h = spec.cameras[0], half.cameras[0]
    assert h.image_size == (960, 540)
    assert h.cx == pytest.approx((c.cx + 0.5) * 0.5 - 0.5)
    assert h.fx == pytest.approx(c.fx / 2)
