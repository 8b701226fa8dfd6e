"""capture.json read and checked: what detection may take from a capture folder."""

from __future__ import annotations

from pathlib import Path

from uwbench.bench.rig.detection import DEFAULT_FIRST_SQUARE, FIRST_SQUARES, CaptureError
from uwbench.core import contracts
from uwbench.core.files import read_json
from uwbench.methods.observations import SETS
from uwbench.scenes.capture import CAPTURE_SCHEMA


def _fail(path: Path, field: str, what: str) -> CaptureError:
    return CaptureError(f"{path}: {field}: {what}")


def load_capture_meta(capture_dir: str | Path) -> dict:
    """capture.json, checked: board, cameras, priors and sets of relative image paths inside the folder."""
    capture_dir = Path(capture_dir)
    path = capture_dir / "capture.json"
    if not path.is_file():
        raise CaptureError(f"{capture_dir} is not a capture: capture.json is missing (run `uwbench render` for a render, "
                           "or `uwbench import` for your own photos, first)")
    try:
        meta = read_json(path)
    except ValueError as exc:
        raise CaptureError(f"{exc}; re-render the capture or rewrite capture.json") from None
    if not isinstance(meta, dict):
        raise _fail(path, "top level", "must be a JSON object")
    if meta.get("schema", CAPTURE_SCHEMA) != CAPTURE_SCHEMA:
        raise _fail(path, "schema", f"expected 'uwbench.capture/1', got {meta.get('schema')!r}")
    try:  # the fields capture.json shares with observations.json: declared once (uwbench.core.contracts)
        board = contracts.check_board(meta.get("board"))
        contracts.check_cameras(meta.get("cameras"))
        if not isinstance(meta.get("priors"), dict):
            raise contracts.ContractError("priors", "required, an object with n_air, n_glass, n_water")
        contracts.check_priors(meta["priors"])
    except contracts.ContractError as exc:
        raise _fail(path, exc.field, exc.what) from None
    kind = board.get("type", "chess")
    if kind == "charuco":
        from uwbench.scenes.spec import SpecError, parse_board_table

        try:  # the spec's own checks of a ChArUco board (dictionary name, markers enough, ratio)
            parse_board_table({k: board[k] for k in ("cols", "rows", "square_mm", "type", "dictionary", "marker_ratio") if k in board})
        except SpecError as exc:
            raise _fail(path, "board", f"{exc}") from None
    if board.get("first_square", DEFAULT_FIRST_SQUARE) not in FIRST_SQUARES:
        raise _fail(path, "board.first_square", f"must be one of {list(FIRST_SQUARES)} (the colour of the square diagonally "
                    f"outside corner 0), got {board.get('first_square')!r}")
    cams = meta["cameras"]
    names = [c["name"] for c in cams]
    sets = meta.get("sets")
    if not isinstance(sets, dict) or not sets:
        raise _fail(path, "sets", f"required, an object of {list(SETS)} lists of views")
    root = capture_dir.resolve()
    for set_name, views in sets.items():
        if set_name not in SETS:
            raise _fail(path, contracts.field_path("sets", set_name), f"unknown set; sets are {list(SETS)}")
        if not isinstance(views, list):
            raise _fail(path, f"sets.{set_name}", "must be a list of views {images: {camera: path}}")
        for k, v in enumerate(views):
            imgs = v.get("images") if isinstance(v, dict) else None
            if not isinstance(imgs, dict) or not imgs:
                raise _fail(path, f"sets.{set_name}[{k}].images", "required, an object {camera: relative image path}")
            for cam, rel in imgs.items():
                where = contracts.field_path(f"sets.{set_name}[{k}].images", cam)
                if cam not in names:
                    raise _fail(path, where, f"camera {cam!r} is not in cameras ({names})")
                if not isinstance(rel, str) or not rel or Path(rel).is_absolute() or not (root / rel).resolve().is_relative_to(root):
                    raise _fail(path, where, f"must be a path relative to the capture folder, inside it (got {rel!r})")
    return meta
