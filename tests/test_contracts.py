"""The shared parts of the file contracts (uwbench.core.contracts): their rules, the readers that use
them, and docs/formats.md against them."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from uwbench.core import contracts
from uwbench.methods.errors import ObservationsError
from uwbench.methods.observations import load_observations

ROOT = Path(__file__).resolve().parents[1]

GOOD = {"schema": "uwbench.observations/1", "board": {"cols": 9, "rows": 6, "square_mm": 25.0},
        "cameras": [{"name": "cam0", "image_size": [640, 480]}], "priors": {"n_water": 1.34, "t_mm": None},
        "sets": {"water": [{"corners": {"cam0": None}}]}}


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["board"].update(cols=True), "board.cols"),
    (lambda d: d["board"].update(rows=1), "board.rows"),
    (lambda d: d["board"].update(square_mm=float("nan")), "board.square_mm"),
    (lambda d: d["board"].update(type="circles"), "board.type"),
    (lambda d: d["cameras"][0].update(name=""), "cameras[0].name"),
    (lambda d: d["cameras"][0].update(image_size=[640, 0]), "cameras[0].image_size"),
    (lambda d: d["cameras"].append({"name": "cam0", "image_size": [640, 480]}), "cameras[].name"),
    (lambda d: d["priors"].update(n_glass=0.9), "priors.n_glass"),
    (lambda d: d["priors"].update(d0_mm=-1), "priors.d0_mm"),
    (lambda d: d["priors"].update(shared_interface="false"), "priors.shared_interface"),
])
def test_each_rule_names_its_field_in_the_readers_error(edit, field):
    data = copy.deepcopy(GOOD)
    edit(data)
    with pytest.raises(ObservationsError) as exc:
        load_observations(data)
    assert f"<observations>: {field}: must be" in str(exc.value)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["board"].update(cols=2.5), "board.cols"),
    (lambda d: d["board"].update(square_mm=0), "board.square_mm"),
    (lambda d: d["cameras"][0].update(image_size=[640]), "cameras[0].image_size"),
    (lambda d: d["cameras"].append(dict(d["cameras"][0])), "cameras[].name"),
    (lambda d: d["priors"].update(n_water=0.5), "priors.n_water"),
    (lambda d: d["priors"].update(t_mm="8"), "priors.t_mm"),
    # The physical bounds: a typo or a unit slip, refused alike.
    (lambda d: d["board"].update(cols=99999999999), "board.cols"),
    (lambda d: d["board"].update(rows=201), "board.rows"),
    (lambda d: d["board"].update(square_mm=1e-300), "board.square_mm"),
    (lambda d: d["board"].update(square_mm=1001), "board.square_mm"),
    (lambda d: d["priors"].update(n_water=1000), "priors.n_water"),
    (lambda d: d["priors"].update(n_glass=3.01), "priors.n_glass"),
    (lambda d: d["priors"].update(t_mm=1e300), "priors.t_mm"),
    (lambda d: d["priors"].update(d0_mm=5001), "priors.d0_mm"),
])
def test_capture_json_and_observations_json_give_the_same_verdict(tmp_path, edit, field):
    """One rule, one verdict: the same bad field is refused by both readers, named alike."""
    from uwbench.bench.rig.detect import CaptureError, load_capture_meta

    obs = copy.deepcopy(GOOD)
    edit(obs)
    capture = {"schema": "uwbench.capture/1", "board": obs["board"], "cameras": obs["cameras"], "priors": obs["priors"],
               "sets": {"water": [{"images": {"cam0": "water/0.png"}}]}}
    (tmp_path / "capture.json").write_text(json.dumps(capture))
    with pytest.raises(CaptureError) as from_capture:
        load_capture_meta(tmp_path)
    with pytest.raises(ObservationsError) as from_observations:
        load_observations(obs)
    assert f"capture.json: {field}: must be" in str(from_capture.value)
    assert f"<observations>: {field}: must be" in str(from_observations.value)


def test_priors_defaults_and_nulls():
    got = contracts.check_priors({"t_mm": None})
    assert got == {**contracts.DEFAULT_PRIORS, "t_mm": None}
    assert contracts.check_priors(None) == contracts.DEFAULT_PRIORS
    assert load_observations(copy.deepcopy(GOOD)).priors["n_glass"] == contracts.DEFAULT_PRIORS["n_glass"]


def test_a_key_that_is_not_a_name_is_quoted_in_the_field_path():
    assert contracts.field_path("sets", "water") == "sets.water"
    assert contracts.field_path("corners", "cam-left") == "corners.cam-left"
    assert contracts.field_path("corners", "a\rb") == "corners['a\\rb']"


def _section(text: str, heading: str) -> str:
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start: end if end > 0 else None]


@pytest.mark.parametrize("heading", ["capture.json", "observations.json"])
def test_formats_doc_names_every_contract_field(heading):
    section = _section((ROOT / "docs" / "formats.md").read_text(), heading)
    fields = [r.field for r in contracts.BOARD_RULES + contracts.CAMERA_RULES] + list(contracts.PRIOR_KEYS)
    missing = [f for f in fields if not re.search(rf"`?{re.escape(f)}`?", section)]
    assert not missing, f"docs/formats.md, {heading}: {missing} not described"


def test_formats_doc_states_the_prior_defaults():
    section = _section((ROOT / "docs" / "formats.md").read_text(), "observations.json")
    for key, value in contracts.DEFAULT_PRIORS.items():
        assert f"{value}" in section, (key, value)
