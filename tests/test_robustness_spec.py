"""Hostile specs: every bad value is a SpecError naming its field, never another exception."""

import copy
import math
import re
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uwbench.scenes.spec import MAX_IMAGE_PIXELS, PRESET_DIR, ScaleError, SceneSpec, SpecError, load_spec, parse_spec, scaled

# The spec's top-level tables and keys (parse_spec's), and "spec" for the spec as a whole. An edit may
# add one the preset lacks (hypothesis can draw "water" as an unknown key's name): its error names it.
SECTIONS = ("name", "seed", "description", "board", "cameras", "views", "priors", "render", "sphere_bar", "rig", "water",
            "lights", "finish", "background", "spec")
FIELD = re.compile(r"^({})[\w\[\]./]*[ :]".format("|".join(SECTIONS)))


def preset_data(name):
    return tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())


def paths(node, prefix=()):
    """Every key/index path into a nested dict/list, containers included."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += paths(v, prefix + (i,))
    return out


def parent_of(data, path):
    node = data
    for p in path[:-1]:
        node = node[p]
    return node


hostile_values = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, -1, 0, -0.0, 1e308, -1e308, 10**30, True, None, "", "x", "1.0", [], {}, [1], [[1, 2]], {"a": 1}]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.text(max_size=8),
    st.lists(st.floats(min_value=-1e4, max_value=1e4), max_size=6),
)


@st.composite
def edited_specs(draw):
    data = copy.deepcopy(preset_data(draw(st.sampled_from(["sun2024", "sun2024-tilted", "liu2022", "liu2022-sim"]))))
    for _ in range(draw(st.integers(1, 3))):
        all_paths = paths(data)
        if not all_paths:
            break
        path = draw(st.sampled_from(all_paths))
        parent = parent_of(data, path)
        action = draw(st.sampled_from(["replace", "delete", "unknown_key", "scale_number"]))
        if action == "replace":
            parent[path[-1]] = copy.deepcopy(draw(hostile_values))  # a later edit may go inside it: never the shared one
        elif action == "delete":
            del parent[path[-1]]
        elif action == "unknown_key" and isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=6))] = copy.deepcopy(draw(hostile_values))
        elif action == "scale_number" and isinstance(parent[path[-1]], (int, float)) and not isinstance(parent[path[-1]], bool):
            parent[path[-1]] = parent[path[-1]] * draw(st.sampled_from([-1, 0, 1e-9, 0.5, 2, 1e9]))
    return data


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edited_specs())
def test_any_edit_gives_a_field_error_or_a_valid_spec(data):
    try:
        spec = parse_spec(data)
    except SpecError as exc:
        assert FIELD.match(str(exc)), f"error does not start with a field name: {exc}"
        return
    assert isinstance(spec, SceneSpec)
    for cam in spec.cameras:
        w, h = cam.image_size
        assert 0 <= cam.cx <= w - 1 and 0 <= cam.cy <= h - 1 and w * h <= MAX_IMAGE_PIXELS
    assert spec.views.water + spec.views.air > 0


@settings(max_examples=150, deadline=None)
@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 200)))
def test_any_scale_gives_a_scale_error_or_a_usable_image(factor):
    try:
        spec = scaled(load_spec("sun2024"), factor)
    except ScaleError as exc:
        assert str(exc).startswith("scale: ")
        return
    w, h = spec.cameras[0].image_size
    assert min(w, h) >= 32 and w * h <= MAX_IMAGE_PIXELS
    assert 0 <= spec.cameras[0].cx <= w - 1 and 0 <= spec.cameras[0].cy <= h - 1


@pytest.mark.parametrize("name", ["../../escape/evil", "/abs/path", "..", ".", ".hidden", "a/b", "a\\b", "", "x" * 101, "tab\tname"])
def test_scene_names_must_be_safe_folder_names(name):
    data = preset_data("sun2024")
    data["name"] = name
    with pytest.raises(SpecError, match=r"^name") as info:
        parse_spec(data)
    if name:
        assert "letters, digits" in str(info.value)


def test_names_the_harness_makes_are_allowed():
    data = preset_data("sun2024")
    data["name"] = "sun2024-water4-air2-heldout"
    assert scaled(parse_spec(data), 0.25).name == "sun2024-water4-air2-heldout@0.25"


@pytest.mark.parametrize(
    "edit, field, words",
    [
        (lambda d: d["cameras"][0]["port"].update(n_air=1.4, n_water=1.333), "cameras[0].port.n_water", "n_air"),
        # n_water >= n_air but the glass is less dense than the inside: TIR at the glass at the image edge.
        (lambda d: d["cameras"][0]["port"].update(n_air=2.5, n_glass=1.49, n_water=2.6), "cameras[0].port.n_air", "total internal reflection into n_glass"),
        (lambda d: d["views"].update(water=0, air=0), "views.water/views.air", "at least one view"),
        (lambda d: d["views"].update(distance_levels_mm=[400.0, 600.0]), "views.distance_mm/views.distance_levels_mm", "not both"),
        (lambda d: d["views"].pop("distance_mm") and d["views"].update(distance_levels_mm=[400.0, math.inf]), "views.distance_levels_mm", "finite"),
        (lambda d: d["cameras"][0].update(image_size=[20000, 20000]), "cameras[0].image_size", "megapixels"),
        (lambda d: d["cameras"][0].update(image_size=[20, 1080]), "cameras[0].image_size", "32..20000"),
        (lambda d: d["cameras"][0].update(rig_from_camera={"R": [[1, 0], [0, 1, 0], "x"]}), "cameras[0].rig_from_camera.R", "3x3"),
        (lambda d: d.update(views="many"), "views", "must be a table"),
        (lambda d: d["board"].update(cols=100001), "board.cols", "<= 200"),
    ],
)
def test_silent_acceptances_are_errors(edit, field, words):
    data = preset_data("sun2024")
    edit(data)
    with pytest.raises(SpecError) as info:
        parse_spec(data)
    assert str(info.value).startswith(field) and words in str(info.value), str(info.value)


def test_tir_boundary_follows_snell():
    # n_air sin(theta_max) < n_glass passes; the same rig with the indices tipped over it fails.
    spec = load_spec("sun2024")
    import numpy as np

    from uwbench.scenes.spec import image_border_rays

    cos_min = float((image_border_rays(spec.cameras[0]) @ np.array(spec.cameras[0].port.normal)).min())
    n_limit = 1.49 / math.sqrt(1 - cos_min**2)  # n_air at which the widest ray just reaches TIR in the glass
    for n_air, ok in ((n_limit * 0.99, True), (n_limit * 1.01, False)):
        data = preset_data("sun2024")
        data["cameras"][0]["port"].update(n_air=n_air, n_water=max(n_air, 1.333))
        if ok:
            parse_spec(data)
        else:
            with pytest.raises(SpecError, match="total internal reflection"):
                parse_spec(data)


@pytest.mark.parametrize("factor, words", [(math.inf, "positive finite"), (math.nan, "positive finite"), (0, "positive finite"),
                                           (-1, "positive finite"), (100, "megapixels"), (0.001, "usable minimum")])
def test_bad_scales_are_refused(factor, words):
    with pytest.raises(ScaleError, match=words):
        scaled(load_spec("sun2024"), factor)


def test_a_distortion_whose_undistortion_diverges_at_the_border_names_dist():
    # Found by the edit test at 30 000 examples: the port check's denser border points met the
    # diverging undistortion that the lens-fold check's coarser grid had missed.
    data = preset_data("sun2024")
    data["cameras"][0]["dist"][0] = -9694314189696212.0
    with pytest.raises(SpecError, match=r"^cameras\[0\]\.dist: undistortion did not converge"):
        parse_spec(data)
