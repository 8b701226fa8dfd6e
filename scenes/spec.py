"""Scene specs: TOML files (or presets) validated into frozen dataclasses.

Every rejection names the offending field (``cameras[1].port.n_glass``) and what is allowed, so
a user can fix the file without reading this module. Unknown keys are errors, not silence: a
misspelt ``tilt_degs`` must not quietly render an untilted port.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from uwbench.core.errors import DataError, UsageError
from uwbench.scenes import dispersion as _dispersion
from uwbench.scenes import optics

PRESET_DIR = Path(str(resources.files("uwbench.scenes") / "presets"))
RENDER_MODES = ("refract", "path")

# A scene name becomes the folder captures/NAME: one path component, not hidden, no separators.
# '@' and '.' are allowed because scaled() names scenes "sun2024@0.25".
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@+-]{0,99}")
NAME_RULE = "1-100 characters: letters, digits, '.', '_', '-', '@', '+', starting with a letter or digit"
# Images below this side cannot hold a detectable board with a margin (and scaled() would have to
# clamp the size, moving the principal point off the image).
MIN_IMAGE_SIDE_PX = 32
# 8K UHD (7680 x 4320): the renderer keeps several float64 buffers per pixel and sample, so much
# larger images exhaust memory (a 100x scale of a 1080p preset asked for 46 GiB).
MAX_IMAGE_PIXELS = 7680 * 4320
_BOARD_MAX_CORNERS_PER_SIDE = 200
# A rig's cameras: every view renders each of them, and every pose must fit all of them.
MAX_CAMERAS = 16
# [rig] shared_interface: ports whose planes differ by less than this (deg, mm) are one plane;
# presets print normals to 9 decimals, far inside it.
COPLANAR_TOL_DEG = 1e-3
COPLANAR_TOL_MM = 1e-3


class SpecError(DataError):
    """A scene spec that cannot be rendered; the message names the field and the fix."""


# --------------------------------------------------------------------------- dataclasses


BOARD_TYPES = ("chess", "charuco")
# [board] keys only a ChArUco board has: a chess spec leaves them out of its resolved dict, so its
# capture cache key and truth.json are what they were before ChArUco boards existed.
CHARUCO_KEYS = ("type", "dictionary", "marker_ratio")
DEFAULT_CHARUCO_DICTIONARY = "DICT_4X4_50"
DEFAULT_MARKER_RATIO = 0.7  # AquaCal's and OpenCV's samples' marker side / square side


@dataclass(frozen=True)
class BoardSpec:
    cols: int
    rows: int
    square_mm: float
    margin_squares: int = 1  # white border around the outermost squares, in squares
    # "charuco": OpenCV's CharucoBoard with squaresX = cols + 1, squaresY = rows + 1; its chessboard
    # corner id j * cols + i is our corner k (see charuco_board), so ids need no translation.
    type: str = "chess"
    dictionary: str = ""  # charuco: an OpenCV predefined dictionary name, e.g. DICT_4X4_50
    marker_ratio: float = 0.0  # charuco: marker side / square side

    @property
    def is_charuco(self) -> bool:
        return self.type == "charuco"

    def opencv_charuco(self):
        """cv2.aruco.CharucoBoard of this board (in mm): its chessboard corner id is our corner index k.

        OpenCV's corner id = j * (squaresX - 1) + i sits at ((i + 1) s, (j + 1) s) in its frame, whose
        origin is the outer corner of square (0, 0); ours (i s, j s) is that frame moved by -s in x
        and y, so board order, truth ids and detected ids agree.
        """
        import cv2

        if not self.is_charuco:
            raise ValueError("opencv_charuco: a chessboard has no ArUco markers")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), self.square_mm, self.marker_ratio * self.square_mm, dictionary)
        # OpenCV >= 4.6 starts every board with a black square (0, 0), like ours; the legacy
        # layout would swap the colours on boards with an even number of rows of squares.
        board.setLegacyPattern(False)
        return board

    def record(self) -> dict:
        """The board as capture.json and truth.json give it (the ChArUco keys only for a ChArUco board)."""
        out = {"cols": self.cols, "rows": self.rows, "square_mm": self.square_mm}
        if self.is_charuco:
            out.update(type=self.type, dictionary=self.dictionary, marker_ratio=self.marker_ratio)
        return out

    @property
    def corners_board(self) -> np.ndarray:
        """Inner corners (cols*rows, 3) in board order k = j*cols + i -> (i*s, j*s, 0)."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)], axis=1)
        return pts.astype(float)

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the printed board, margin included."""
        s, m = self.square_mm, self.margin_squares
        return (-(1 + m) * s, (self.cols + m) * s, -(1 + m) * s, (self.rows + m) * s)


@dataclass(frozen=True)
class CameraSpec:
    name: str
    image_size: tuple[int, int]
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]
    rig_from_camera_R: tuple[tuple[float, ...], ...]
    rig_from_camera_t: tuple[float, float, float]
    port: optics.FlatPort | None
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0

    @property
    def K(self) -> np.ndarray:
        return optics.camera_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def rig_from_camera(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.rig_from_camera_R, dtype=float), np.array(self.rig_from_camera_t, dtype=float)

    @property
    def camera_from_rig(self) -> tuple[np.ndarray, np.ndarray]:
        R, t = self.rig_from_camera
        return R.T, -R.T @ t


@dataclass(frozen=True)
class ViewsSpec:
    water: int = 10
    air: int = 10
    distance_mm: tuple[float, float] = (300.0, 800.0)
    max_board_tilt_deg: float = 45.0
    margin_px: float = 20.0  # every inner corner at least this far inside the image
    max_roll_deg: float = 180.0  # in-plane rotation of the board, uniform in [-max, max]
    distance_levels_mm: tuple[float, ...] = ()  # if given, views are split evenly over these (+-3 %)


@dataclass(frozen=True)
class PriorsSpec:
    n_air: float = 1.0
    n_glass: float = 1.5
    n_water: float = 1.333
    t_mm: float | None = None
    d0_mm: float | None = None

    def to_dict(self) -> dict:
        d = {"n_air": self.n_air, "n_glass": self.n_glass, "n_water": self.n_water}
        if self.t_mm is not None:
            d["t_mm"] = self.t_mm
        if self.d0_mm is not None:
            d["d0_mm"] = self.d0_mm
        return d


@dataclass(frozen=True)
class RenderSpec:
    mode: str = "refract"
    edge_spp: int = 256  # refract mode: samples per pixel on square edges (adaptive supersampling)
    spp: int = 64  # path mode: samples per pixel everywhere
    max_depth: int = 8  # path mode: path length
    psf_sigma_px: float = 0.0  # Gaussian optical blur, pixels (0: off)
    noise: bool = False  # shot + read noise, seeded from the scene seed
    full_well_e: float = 20000.0  # electrons at the white level (shot noise scale)
    read_noise_e: float = 0.0  # read noise, electrons RMS
    bit_depth: int = 16  # quantisation of the stored PNG (8..16)
    white_level: float = 0.85  # stored value of the white squares, fraction of full scale
    black_level: float = 0.05  # radiance of the black squares relative to the white ones
    # Realism keys (issue 13). Each is off at its default, and to_dict leaves defaults out, so a
    # spec without them keeps the dict (and cache key) it had before they existed.
    exposure: float = 1.0  # irradiance multiplier: electrons at white = exposure * white_level * full_well_e
    dark_signal_e: float = 0.0  # mean dark signal per pixel, electrons (EMVA 1288 mu_d)
    gain: float = 1.0  # analogue gain (ISO / base ISO): full scale is reached at full_well_e / gain electrons
    gamma: float = 1.0  # output encoding: stored = linear ** (1 / gamma) (1: linear)
    jpeg_quality: int = 0  # 1..100: the image goes through a JPEG at this quality (needs bit_depth 8); 0: off
    vignetting: float = 0.0  # fraction of light lost at the image corners (radial, quadratic in radius)
    aperture_mm: float = 0.0  # thin lens: entrance-pupil diameter in mm (0: pinhole, no defocus)
    focus_mm: float = 1000.0  # thin lens: the lens's focus distance (in air, as on its focus ring), mm
    # The rendered board's bow: a cylindrical sag (mm) across its width, towards the camera. Here and
    # not in [board] because [board] is the nominal (flat) geometry the calibrators are told.
    bow_mm: float = 0.0
    # Chromatic dispersion (scenes.dispersion): one render per band, summed with the sensor's
    # response. The ports' n_water / n_glass are then the indices at reference_nm, where the
    # truth's corners are; to_dict leaves all five keys out while dispersion is off.
    dispersion: bool = False
    bands_nm: tuple[float, ...] = _dispersion.DEFAULT_BANDS_NM
    band_weights: tuple[float, ...] = _dispersion.DEFAULT_BAND_WEIGHTS  # relative response, normalised to sum 1
    reference_nm: float = _dispersion.DEFAULT_REFERENCE_NM
    glass_abbe: float = _dispersion.DEFAULT_GLASS_ABBE  # Abbe number V_d of every port's glass


# The realism keys and their off values: to_dict omits a key at this value.
REALISM_RENDER_DEFAULTS = {
    "exposure": 1.0, "dark_signal_e": 0.0, "gain": 1.0, "gamma": 1.0, "jpeg_quality": 0, "vignetting": 0.0,
    "aperture_mm": 0.0, "focus_mm": 1000.0, "bow_mm": 0.0,
}
DISPERSION_KEYS = ("dispersion", "bands_nm", "band_weights", "reference_nm", "glass_abbe")


def bowed_points(board: BoardSpec, bow_mm: float, pts: np.ndarray) -> np.ndarray:
    """Board-frame points (N, 3) of the flat board moved onto the bowed surface: z = -bow (1 - u^2),
    u = -1..1 across the printed width (margin included), so the edges stay at z = 0 and the
    middle comes bow_mm towards the camera (the board's -z side faces it)."""
    x0, x1, _, _ = board.extent_mm
    u = (2 * pts[:, 0] - (x0 + x1)) / (x1 - x0)
    out = np.array(pts, dtype=float)
    out[:, 2] = -bow_mm * (1 - u * u)
    return out


@dataclass(frozen=True)
class WaterSpec:
    """The water path's optics for the ``water`` set (one band: the mono sensor's, about 550 nm).

    Image formation (Akkaynak & Treibitz 2018, "A revised underwater image formation model", CVPR):
    I = J exp(-attenuation z) + veiling_light (1 - exp(-veiling_per_m z)) + lamp backscatter, the
    last a single-scattering integral of the lamps' light along the ray (Jaffe 1990, IEEE J. Ocean.
    Eng. 15(2)) with a Henyey-Greenstein phase function of asymmetry ``phase_g``.
    """

    attenuation_per_m: float = 0.0  # beam attenuation c = a + b, 1/m (Akkaynak's beta_D)
    scattering_per_m: float = 0.0  # scattering coefficient b <= c, 1/m (lamp backscatter; path: albedo b/c)
    phase_g: float = 0.9  # Henyey-Greenstein asymmetry (Petzold's turbid-harbour phase function ~ 0.92)
    veiling_light: float = 0.0  # ambient veiling light B_inf, fraction of the white squares' radiance
    veiling_per_m: float | None = None  # Akkaynak's beta_B, 1/m [attenuation_per_m]


@dataclass(frozen=True)
class LightSpec:
    """A lamp in the water, in the rig frame (mm; mono: the camera's): a point source, optionally a spot.

    ``intensity`` 1 lights a white Lambertian surface 1 m away, face-on, in clear water, to the
    white squares' radiance.
    """

    position_mm: tuple[float, float, float]
    intensity: float = 1.0
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    beam_deg: float = 180.0  # half-angle of the beam (180: all round)


FINISH_KINDS = ("emitter", "diffuse", "glossy")
BACKGROUND_KINDS = ("none", "wall", "floor")


@dataclass(frozen=True)
class FinishSpec:
    """How the board's print meets light (the ``water`` set; the air set stays today's even emitter).

    ``emitter``: the board glows evenly (radiance 1 for white), as without [finish]. ``diffuse``: a
    matte print, Lambertian with ``albedo`` for white (black: albedo * render.black_level), lit by
    the [[lights]] lamps (inverse square, cosine, the water's attenuation on the lamp's leg and the
    camera's) plus ``ambient`` even light. ``glossy``: that print under a laminate, a GGX microfacet
    coat of roughness ``roughness`` (alpha) and index ``ior`` on top, whose mirrored lamp light is the
    glare patch; ``specular`` scales the coat's Fresnel reflectance (1: physical, 0: no glare).
    """

    kind: str = "emitter"
    albedo: float = 0.85  # white print under even light: ~0.8-0.9 (office paper's diffuse reflectance)
    ambient: float = 0.0  # even light on the board, in lamp units (1: white's radiance at albedo 1)
    roughness: float = 0.08  # GGX alpha of the laminate (glossy lamination film: ~0.05-0.1)
    ior: float = 1.5  # the coat's refractive index (PET/PVC laminate film: ~1.5-1.57)
    specular: float = 1.0  # multiplier on the coat's Fresnel reflectance (0 turns the glare off)


@dataclass(frozen=True)
class BackgroundSpec:
    """A textured plane behind the board (water set), lit like the board, instead of the black void.

    ``wall``: a tiled tank wall facing the rig at z = ``distance_mm`` (rig frame). ``floor``: a sandy
    sea floor, the plane y = ``distance_mm`` below the rig (OpenCV: y down) out to 10 m. The texture is
    procedural and seeded from the scene seed: tiles of ``feature_mm`` with dark grout and per-tile
    albedo, or sand noise with pebbles of about ``feature_mm``; ``contrast`` is its relative albedo swing.
    """

    kind: str = "none"
    distance_mm: float = 1500.0
    albedo: float = 0.4  # mean diffuse albedo (a painted tank wall, pale sand: ~0.3-0.5)
    contrast: float = 0.5  # texture amplitude as a fraction of the albedo (0: a plain plane)
    feature_mm: float = 150.0  # tile side / pebble size


@dataclass(frozen=True)
class SphereBarSpec:
    """A ball bar (two spheres on a rod) measured under water in ``postures`` seeded placements.

    The rod is not rendered: only the spheres are measured, and a rod would hide parts of their
    outlines. ``distance_mm`` is the range of the bar centre's distance from the rig origin.
    """

    diameters_mm: tuple[float, float] = (150.13, 150.13)
    spacing_mm: float = 497.72
    postures: int = 10
    distance_mm: tuple[float, float] = (2800.0, 3200.0)
    margin_px: float = 20.0  # every sphere outline this far inside every image
    # The bar makes at least this angle with every camera's line of sight to its centre: a bar
    # seen end-on would put one sphere behind the other.
    min_sight_angle_deg: float = 40.0


@dataclass(frozen=True)
class SceneSpec:
    name: str
    seed: int
    board: BoardSpec
    cameras: tuple[CameraSpec, ...]
    views: ViewsSpec
    priors: PriorsSpec
    render: RenderSpec
    description: str = ""
    sphere_bar: SphereBarSpec | None = None
    # [rig] shared_interface: every camera looks through one air|water plane (no glass), as an
    # array above a water surface does; the spec is checked to say so (_check_shared_interface).
    shared_interface: bool = False
    water: WaterSpec | None = None
    lights: tuple[LightSpec, ...] = ()
    finish: FinishSpec | None = None  # [finish]; None: the emitter board
    background: BackgroundSpec | None = None  # [background]; None: the black void

    @property
    def is_stereo(self) -> bool:
        """More than one camera (a rig of 2..MAX_CAMERAS)."""
        return len(self.cameras) > 1

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(name)

    def to_dict(self) -> dict:
        """The resolved spec as plain JSON-able data (every default filled in).

        A spec without a sphere bar has no ``sphere_bar`` key, and one without water, lights or a
        realism [render] key has none of those, so its dict (and the capture cache key and
        truth.json made from it) is what it was before they existed.
        """
        d = _to_jsonable(dataclasses.asdict(self))
        if not self.board.is_charuco:
            for key in CHARUCO_KEYS:
                del d["board"][key]
        if self.sphere_bar is None:
            del d["sphere_bar"]
        if not self.shared_interface:  # likewise: specs without [rig] keep their cache keys
            del d["shared_interface"]
        if self.water is None:
            del d["water"]
        if not self.lights:
            del d["lights"]
        for key in ("finish", "background"):  # likewise absent when not given
            if d[key] is None:
                del d[key]
        for key, off in REALISM_RENDER_DEFAULTS.items():
            if d["render"][key] == off:
                del d["render"][key]
        if not self.render.dispersion:
            for key in DISPERSION_KEYS:
                del d["render"][key]
        return d

    def content_hash(self) -> str:
        """SHA-256 of the resolved spec: names a sweep's scene variants by their content."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()


def _to_jsonable(obj):
    if isinstance(obj, dict):
        return {k: _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


# --------------------------------------------------------------------------- parsing helpers


def _check_keys(table: dict, allowed: set[str], where: str):
    if not isinstance(table, dict):
        raise SpecError(f"{where}: must be a table (got {type(table).__name__} {table!r:.60})")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(allowed)}")


def _num(table: dict, key: str, where: str, default=None, *, lo=None, hi=None, lo_open=False, why=""):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SpecError(f"{where}.{key}: must be a finite number (got {v!r})")
    v = float(v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise SpecError(f"{where}.{key}: must be {'>' if lo_open else '>='} {lo} (got {v}){why}")
    if hi is not None and v > hi:
        raise SpecError(f"{where}.{key}: must be <= {hi} (got {v}){why}")
    return v


def _int(table: dict, key: str, where: str, default=None, *, lo=None, hi=None):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise SpecError(f"{where}.{key}: must be an integer (got {v!r})")
    if lo is not None and v < lo:
        raise SpecError(f"{where}.{key}: must be >= {lo} (got {v})")
    if hi is not None and v > hi:
        raise SpecError(f"{where}.{key}: must be <= {hi} (got {v})")
    return v


def _vec(table: dict, key: str, where: str, n: int, default=None):
    if key not in table:
        if default is None:
            raise SpecError(f"{where}.{key}: required, missing")
        return tuple(default)
    v = table[key]
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise SpecError(f"{where}.{key}: must be a list of {n} finite numbers (got {v!r})")
    return tuple(float(x) for x in v)


def _transform(table, where: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(table, dict):
        raise SpecError(f"{where}: must be a table {{R = [[...]] or rvec = [...], t = [...]}}")
    _check_keys(table, {"R", "rvec", "t"}, where)
    if ("R" in table) == ("rvec" in table):
        raise SpecError(f"{where}: give exactly one of R (3x3 matrix) or rvec (rotation vector, radians)")
    t = np.array(_vec(table, "t", where, 3, default=(0.0, 0.0, 0.0)))
    if "rvec" in table:
        R = Rotation.from_rotvec(_vec(table, "rvec", where, 3)).as_matrix()
    else:
        try:
            R = np.asarray(table["R"], dtype=float)
        except (TypeError, ValueError):
            raise SpecError(f"{where}.R: must be a 3x3 matrix of finite numbers (got {table['R']!r:.80})") from None
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise SpecError(f"{where}.R: must be a 3x3 matrix of finite numbers")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise SpecError(f"{where}.R: must be a rotation matrix (orthonormal, det = +1)")
        # Re-orthonormalise so six printed decimals do not leak into the optics.
        R = Rotation.from_matrix(R).as_matrix()
    return R, t


# --------------------------------------------------------------------------- sections


def charuco_dictionary_names() -> list[str]:
    """OpenCV's predefined ArUco dictionaries (cv2.aruco.DICT_*), the names a ChArUco spec may give."""
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


def charuco_markers_needed(cols: int, rows: int) -> int:
    """Markers on a ChArUco board of cols x rows inner corners: one per white square."""
    return (cols + 1) * (rows + 1) // 2


def _parse_board(t: dict) -> BoardSpec:
    w = "board"
    if not isinstance(t, dict):
        raise SpecError("board: required table [board] with cols, rows, square_mm")
    _check_keys(t, {"cols", "rows", "square_mm", "margin_squares", "type", "dictionary", "marker_ratio"}, w)
    kind = t.get("type", "chess")
    if kind not in BOARD_TYPES:
        raise SpecError(f"board.type: must be one of {list(BOARD_TYPES)} (got {kind!r})")
    cols = _int(t, "cols", w, lo=2, hi=_BOARD_MAX_CORNERS_PER_SIDE)
    rows = _int(t, "rows", w, lo=2, hi=_BOARD_MAX_CORNERS_PER_SIDE)
    square = _num(t, "square_mm", w, lo=0, lo_open=True)
    margin = _int(t, "margin_squares", w, default=1, lo=1, hi=50)
    if kind == "chess":
        for key in ("dictionary", "marker_ratio"):
            if key in t:
                raise SpecError(f"board.{key}: only for type = \"charuco\" (this board is a chessboard); remove it or set board.type")
        if (cols + rows) % 2 == 0:
            raise SpecError(
                f"board.cols/board.rows: cols + rows must be odd (got {cols} + {rows}) so the checker "
                "colours break the board's 180-degree symmetry and corners can be ordered unambiguously"
            )
        return BoardSpec(cols, rows, square, margin)
    # ChArUco: the markers' ids order the corners, so cols + rows may be even.
    dictionary = t.get("dictionary", DEFAULT_CHARUCO_DICTIONARY)
    names = charuco_dictionary_names()
    if dictionary not in names:
        raise SpecError(f"board.dictionary: {dictionary!r:.60} is not an OpenCV ArUco dictionary; use one of cv2.aruco's "
                        f"predefined names, e.g. {', '.join(n for n in names if n.startswith('DICT_4X4') or n == 'DICT_5X5_100')}")
    import cv2

    have = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
    need = charuco_markers_needed(cols, rows)
    if need > have:
        raise SpecError(f"board.dictionary: a {cols} x {rows} ChArUco board needs {need} markers but {dictionary} has {have}; "
                        "use a larger dictionary (e.g. DICT_4X4_250) or a smaller board")
    ratio = _num(t, "marker_ratio", w, default=DEFAULT_MARKER_RATIO, lo=0.2, hi=0.9,
                 why="; the marker side as a fraction of the square side (a white border must remain around it)")
    return BoardSpec(cols, rows, square, margin, "charuco", dictionary, ratio)


def _parse_port(t: dict, w: str):
    _check_keys(t, {"tilt_deg", "tilt_azimuth_deg", "normal", "d0_mm", "t_mm", "n_air", "n_glass", "n_water"}, w)
    if "normal" in t and ("tilt_deg" in t or "tilt_azimuth_deg" in t):
        raise SpecError(f"{w}: give either normal or tilt_deg/tilt_azimuth_deg, not both")
    if "normal" in t:
        n = np.array(_vec(t, "normal", w, 3))
        norm = np.linalg.norm(n)
        if norm == 0:
            raise SpecError(f"{w}.normal: must not be the zero vector")
        n = n / norm
        if n[2] <= 0:
            raise SpecError(
                f"{w}.normal: must point from the camera into the water, n_z > 0 (got {t['normal']}); "
                "flip its sign"
            )
        tilt = math.degrees(math.acos(min(1.0, n[2])))
        az = math.degrees(math.atan2(n[1], n[0])) if tilt > 0 else 0.0
    else:
        tilt = _num(t, "tilt_deg", w, default=0.0, lo=0.0, hi=60.0)
        az = _num(t, "tilt_azimuth_deg", w, default=0.0, lo=-360.0, hi=360.0)
        tr, ar = math.radians(tilt), math.radians(az)
        n = np.array([math.sin(tr) * math.cos(ar), math.sin(tr) * math.sin(ar), math.cos(tr)])
    why_n = "; refractive indices below 1 are not physical"
    port = optics.FlatPort(
        normal=tuple(float(v) for v in n),
        d0_mm=_num(t, "d0_mm", w, lo=0.0, lo_open=True, why="; the inner glass face must be in front of the optical centre"),
        t_mm=_num(t, "t_mm", w, lo=0.0, why="; glass thickness cannot be negative (0 means no glass)"),
        n_air=_num(t, "n_air", w, default=1.0, lo=1.0, hi=3.0, why=why_n),
        n_glass=_num(t, "n_glass", w, default=1.52, lo=1.0, hi=3.0, why=why_n),
        n_water=_num(t, "n_water", w, default=1.333, lo=1.0, hi=3.0, why=why_n),
    )
    if port.n_water < port.n_air:
        # An error, not a warning: the benchmark's housings hold air (or a lighter medium) inside
        # and water outside; swapped indices are almost surely a typo, the calibrators' paraxial
        # priors (focal length x n_water / n_air) assume the port magnifies, and rays leaving a
        # denser inside are totally reflected beyond arcsin(n_water / n_air).
        raise SpecError(
            f"{w}.n_water: must be >= n_air (got n_water {port.n_water:g} < n_air {port.n_air:g}); the housing "
            "holds air inside and water outside; check that the two are not swapped"
        )
    return port, tilt, az


def _parse_camera(t: dict, idx: int) -> CameraSpec:
    w = f"cameras[{idx}]"
    if not isinstance(t, dict):
        raise SpecError(f"{w}: must be a table")
    _check_keys(
        t,
        {"name", "image_size", "fx", "fy", "hfov_deg", "cx", "cy", "dist", "rig_from_camera", "camera_from_rig", "port"},
        w,
    )
    name = t.get("name", f"cam{idx}")
    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise SpecError(f"{w}.name: must be a non-empty name of letters, digits, '-' or '_' (got {name!r})")
    size = t.get("image_size")
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and MIN_IMAGE_SIDE_PX <= v <= 20000 for v in size)
    ):
        raise SpecError(
            f"{w}.image_size: required, [width, height] in pixels, integers {MIN_IMAGE_SIDE_PX}..20000 (got {size!r})"
        )
    width, height = size
    _check_pixel_budget(width, height, f"{w}.image_size")
    if ("fx" in t) == ("hfov_deg" in t):
        raise SpecError(f"{w}: give exactly one of fx (pixels) or hfov_deg (horizontal field of view)")
    if "fx" in t:
        fx = _num(t, "fx", w, lo=0.0, lo_open=True)
    else:
        hfov = _num(t, "hfov_deg", w, lo=1.0, hi=150.0)
        fx = (width / 2.0) / math.tan(math.radians(hfov) / 2.0)
    fy = _num(t, "fy", w, default=fx, lo=0.0, lo_open=True)
    cx = _num(t, "cx", w, default=(width - 1) / 2.0)
    cy = _num(t, "cy", w, default=(height - 1) / 2.0)
    if not (0 <= cx <= width - 1 and 0 <= cy <= height - 1):
        raise SpecError(f"{w}.cx/cy: the principal point must lie inside the image (got {cx}, {cy})")
    dist = _vec(t, "dist", w, 5, default=(0.0,) * 5)
    if "rig_from_camera" in t and "camera_from_rig" in t:
        raise SpecError(f"{w}: give rig_from_camera or camera_from_rig, not both")
    if "camera_from_rig" in t:
        R_cr, t_cr = _transform(t["camera_from_rig"], f"{w}.camera_from_rig")
        R, tr = R_cr.T, -R_cr.T @ t_cr
    elif "rig_from_camera" in t:
        R, tr = _transform(t["rig_from_camera"], f"{w}.rig_from_camera")
    else:
        R, tr = np.eye(3), np.zeros(3)
    port, tilt, az = (None, 0.0, 0.0)
    if "port" in t:
        if not isinstance(t["port"], dict):
            raise SpecError(f"{w}.port: must be a table")
        port, tilt, az = _parse_port(t["port"], f"{w}.port")
    cam = CameraSpec(
        name=name,
        image_size=(width, height),
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        dist=dist,
        rig_from_camera_R=tuple(tuple(float(v) for v in row) for row in R),
        rig_from_camera_t=tuple(float(v) for v in tr),
        port=port,
        tilt_deg=tilt,
        tilt_azimuth_deg=az,
    )
    _check_lens_fold(cam, w)
    _check_port_transmits(cam, w)
    return cam


def _check_pixel_budget(width: int, height: int, where: str, fix: str = "use a smaller image_size"):
    if width * height > MAX_IMAGE_PIXELS:
        raise SpecError(
            f"{where}: {width} x {height} = {width * height / 1e6:.1f} megapixels is over the renderer's budget of "
            f"{MAX_IMAGE_PIXELS / 1e6:.1f} (8K UHD); {fix}"
        )


def _image_border_rays(cam: CameraSpec) -> np.ndarray:
    """Unit lines of sight (n, 3) through the image border and centre: the field of view's extremes."""
    width, height = cam.image_size
    u = np.linspace(0, width - 1, 17)
    v = np.linspace(0, height - 1, 9)
    px = np.array([[a, b] for a in u for b in (0, height - 1)] + [[a, b] for a in (0, width - 1) for b in v])
    xy = optics.undistort(optics.pixels_to_normalized(px, cam.K), cam.dist)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _check_port_transmits(cam: CameraSpec, w: str):
    """Every line of sight in the field of view must cross the port into the outside medium.

    Across parallel faces n sin(theta) is conserved, so a ray leaving the housing at angle theta to
    the normal is totally reflected at a face into index n2 when n_air sin(theta) >= n2: the image
    would be black there and the truth's corners undefined. Checked for the water set (n_water
    outside) and the glass (both sets; the air set's outside index is n_air itself).
    """
    port = cam.port
    if port is None:
        return
    try:
        with np.errstate(all="ignore"):
            cos = _image_border_rays(cam) @ np.asarray(port.normal)
    except optics.OpticsError as exc:  # the border's denser points than _check_lens_fold's
        raise SpecError(f"{w}.dist: {exc}; use smaller coefficients") from None
    if not np.all(np.isfinite(cos)):  # NaN would pass every comparison below
        raise SpecError(f"{w}.dist: the distortion overflows inside the image; use smaller coefficients")
    if np.any(cos <= 1e-6):
        raise SpecError(
            f"{w}.port: part of the field of view runs parallel to or behind the port plane (tilt "
            f"{cam.tilt_deg:g} deg); reduce the tilt or the field of view"
        )
    sin_max = float(np.sqrt(1.0 - np.min(cos) ** 2))
    worst = math.degrees(math.asin(min(1.0, sin_max)))
    faces = [("n_water", port.n_water)] + ([("n_glass", port.n_glass)] if port.t_mm > 0 else [])
    for key, n2 in faces:
        if port.n_air * sin_max >= n2:
            raise SpecError(
                f"{w}.port.n_air: {port.n_air:g} gives total internal reflection into {key} = {n2:g} for rays "
                f"{worst:.1f} deg off the port normal, inside the field of view (needs n_air * sin(angle) < {key}); "
                "housings are air-filled: use n_air = 1.0, or a smaller field of view or tilt"
            )


def _check_lens_fold(cam: CameraSpec, w: str):
    """Reject a distortion that folds over inside the image (undistortion would be ambiguous)."""
    width, height = cam.image_size
    border = np.array(
        [[u, v] for u in np.linspace(0, width - 1, 9) for v in np.linspace(0, height - 1, 7)], dtype=float
    )
    try:
        with np.errstate(all="ignore"):  # huge coefficients overflow; the result is checked below
            xy = optics.undistort(optics.pixels_to_normalized(border, cam.K), cam.dist)
    except optics.OpticsError as exc:
        raise SpecError(f"{w}.dist: {exc}; use smaller coefficients") from None
    if not np.all(np.isfinite(xy)):
        raise SpecError(f"{w}.dist: the distortion overflows inside the image (no finite undistortion); use smaller coefficients")


def _parse_views(t: dict) -> ViewsSpec:
    w = "views"
    _check_keys(
        t, {"water", "air", "distance_mm", "distance_levels_mm", "max_board_tilt_deg", "max_roll_deg", "margin_px"}, w
    )
    if "distance_mm" in t and "distance_levels_mm" in t:
        raise SpecError(
            f"{w}.distance_mm/{w}.distance_levels_mm: give one, not both (levels draw each view within +-3 % "
            "of a level and would ignore the range)"
        )
    levels = ()
    if "distance_levels_mm" in t:
        raw = t["distance_levels_mm"]
        if not isinstance(raw, list) or not raw or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in raw
        ):
            raise SpecError(f"{w}.distance_levels_mm: must be a non-empty list of positive finite distances (got {raw!r:.80})")
        levels = tuple(float(v) for v in raw)
    default_range = (min(levels) * 0.97, max(levels) * 1.03) if levels else (300.0, 800.0)
    dist = _vec(t, "distance_mm", w, 2, default=default_range)
    if not 0 < dist[0] <= dist[1]:
        raise SpecError(f"{w}.distance_mm: must be [near, far] with 0 < near <= far (got {list(dist)})")
    water = _int(t, "water", w, default=10, lo=0, hi=500)
    air = _int(t, "air", w, default=10, lo=0, hi=500)
    if water + air == 0:
        raise SpecError(f"{w}.water/{w}.air: both are 0, so nothing would be rendered; give at least one view")
    return ViewsSpec(
        water=water,
        air=air,
        distance_mm=dist,
        max_board_tilt_deg=_num(t, "max_board_tilt_deg", w, default=45.0, lo=0.0, hi=80.0),
        margin_px=_num(t, "margin_px", w, default=20.0, lo=0.0),
        max_roll_deg=_num(t, "max_roll_deg", w, default=180.0, lo=0.0, hi=180.0),
        distance_levels_mm=levels,
    )


def _parse_priors(t: dict) -> PriorsSpec:
    w = "priors"
    _check_keys(t, {"n_air", "n_glass", "n_water", "t_mm", "d0_mm"}, w)
    why = "; refractive indices below 1 are not physical"
    return PriorsSpec(
        n_air=_num(t, "n_air", w, default=1.0, lo=1.0, hi=3.0, why=why),
        n_glass=_num(t, "n_glass", w, default=1.5, lo=1.0, hi=3.0, why=why),
        n_water=_num(t, "n_water", w, default=1.333, lo=1.0, hi=3.0, why=why),
        t_mm=_num(t, "t_mm", w, lo=0.0) if "t_mm" in t else None,
        d0_mm=_num(t, "d0_mm", w, lo=0.0, lo_open=True) if "d0_mm" in t else None,
    )


def _parse_render(t: dict) -> RenderSpec:
    w = "render"
    names = {f.name for f in dataclasses.fields(RenderSpec)}
    _check_keys(t, names, w)
    mode = t.get("mode", "refract")
    if mode not in RENDER_MODES:
        raise SpecError(f"{w}.mode: must be one of {list(RENDER_MODES)} (got {mode!r})")
    noise = t.get("noise", False)
    if not isinstance(noise, bool):
        raise SpecError(f"{w}.noise: must be true or false (got {noise!r})")
    d = RenderSpec()
    r = RenderSpec(
        mode=mode,
        edge_spp=_int(t, "edge_spp", w, default=d.edge_spp, lo=1, hi=4096),
        spp=_int(t, "spp", w, default=d.spp, lo=1, hi=65536),
        max_depth=_int(t, "max_depth", w, default=d.max_depth, lo=2, hi=64),
        psf_sigma_px=_num(t, "psf_sigma_px", w, default=d.psf_sigma_px, lo=0.0, hi=20.0),
        noise=noise,
        full_well_e=_num(t, "full_well_e", w, default=d.full_well_e, lo=1.0, lo_open=False),
        read_noise_e=_num(t, "read_noise_e", w, default=d.read_noise_e, lo=0.0),
        bit_depth=_int(t, "bit_depth", w, default=d.bit_depth, lo=8, hi=16),
        white_level=_num(t, "white_level", w, default=d.white_level, lo=0.0, hi=1.0, lo_open=True),
        black_level=_num(t, "black_level", w, default=d.black_level, lo=0.0, hi=0.9),
        exposure=_num(t, "exposure", w, default=d.exposure, lo=0.0, lo_open=True, hi=100.0),
        dark_signal_e=_num(t, "dark_signal_e", w, default=d.dark_signal_e, lo=0.0),
        gain=_num(t, "gain", w, default=d.gain, lo=1.0, hi=1000.0),
        gamma=_num(t, "gamma", w, default=d.gamma, lo=0.2, hi=5.0),
        jpeg_quality=_int(t, "jpeg_quality", w, default=d.jpeg_quality, lo=0, hi=100),
        vignetting=_num(t, "vignetting", w, default=d.vignetting, lo=0.0, hi=0.95),
        aperture_mm=_num(t, "aperture_mm", w, default=d.aperture_mm, lo=0.0, hi=200.0),
        focus_mm=_num(t, "focus_mm", w, default=d.focus_mm, lo=1.0, lo_open=False),
        bow_mm=_num(t, "bow_mm", w, default=d.bow_mm, lo=0.0, hi=50.0),
    )
    if r.jpeg_quality and r.bit_depth != 8:
        raise SpecError(f"{w}.jpeg_quality: JPEG stores 8 bits; set {w}.bit_depth = 8 (got {r.bit_depth}) or jpeg_quality = 0")
    return _parse_dispersion(t, r, w)


def _parse_dispersion(t: dict, r: RenderSpec, w: str) -> RenderSpec:
    """[render] dispersion and its band keys (scenes.dispersion), checked against each other."""
    on = t.get("dispersion", False)
    if not isinstance(on, bool):
        raise SpecError(f"{w}.dispersion: must be true or false (got {on!r})")
    given = [k for k in DISPERSION_KEYS[1:] if k in t]
    if not on:
        if given:
            raise SpecError(f"{w}.{given[0]}: only used with {w}.dispersion = true; set dispersion = true or drop {given[0]}")
        return r
    lo, hi = _dispersion.MIN_NM, _dispersion.MAX_NM
    bands = r.bands_nm
    if "bands_nm" in t:
        raw = t["bands_nm"]
        if (not isinstance(raw, list) or not 1 <= len(raw) <= 16
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in raw)):
            raise SpecError(f"{w}.bands_nm: must be a list of 1 to 16 wavelengths in nm (got {raw!r:.80})")
        bands = tuple(float(v) for v in raw)
        if not all(lo <= v <= hi for v in bands) or any(b <= a for a, b in itertools.pairwise(bands)):
            raise SpecError(f"{w}.bands_nm: wavelengths must be increasing and within {lo:g}..{hi:g} nm, the range of the "
                            f"water and glass fits (got {list(bands)})")
    if "band_weights" in t:
        raw = t["band_weights"]
        if (not isinstance(raw, list) or len(raw) != len(bands)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in raw)
                or sum(raw) <= 0):
            raise SpecError(f"{w}.band_weights: must be {len(bands)} non-negative numbers, one per band of bands_nm, not all 0 "
                            f"(the sensor's relative response; got {raw!r:.80})")
        weights = tuple(float(v) for v in raw)
    elif bands == _dispersion.DEFAULT_BANDS_NM:
        weights = _dispersion.DEFAULT_BAND_WEIGHTS
    else:
        raise SpecError(f"{w}.band_weights: required with a bands_nm other than the default {list(_dispersion.DEFAULT_BANDS_NM)}: "
                        "one weight per band, the sensor's relative response there")
    total = sum(weights)
    return dataclasses.replace(
        r,
        dispersion=True,
        bands_nm=bands,
        band_weights=tuple(v / total for v in weights),
        reference_nm=_num(t, "reference_nm", w, default=r.reference_nm, lo=lo, hi=hi, why=" (the fits' range)"),
        glass_abbe=_num(t, "glass_abbe", w, default=r.glass_abbe, lo=15.0, hi=100.0,
                        why=" (optical glasses and plastics have Abbe numbers of about 17 to 95)"),
    )


def _parse_water(t: dict) -> WaterSpec:
    w = "water"
    _check_keys(t, {f.name for f in dataclasses.fields(WaterSpec)}, w)
    d = WaterSpec()
    c = _num(t, "attenuation_per_m", w, default=d.attenuation_per_m, lo=0.0, hi=50.0)
    b = _num(t, "scattering_per_m", w, default=d.scattering_per_m, lo=0.0, hi=50.0)
    if b > c:
        raise SpecError(
            f"{w}.scattering_per_m: {b:g} /m exceeds attenuation_per_m {c:g} /m; attenuation is absorption plus "
            "scattering, so it is at least the scattering coefficient"
        )
    return WaterSpec(
        attenuation_per_m=c,
        scattering_per_m=b,
        phase_g=_num(t, "phase_g", w, default=d.phase_g, lo=-0.99, hi=0.99),
        veiling_light=_num(t, "veiling_light", w, default=d.veiling_light, lo=0.0, hi=1.0),
        veiling_per_m=_num(t, "veiling_per_m", w, lo=0.0, hi=50.0) if "veiling_per_m" in t else None,
    )


def _parse_lights(raw) -> tuple[LightSpec, ...]:
    if not isinstance(raw, list) or not all(isinstance(x, dict) for x in raw):
        raise SpecError("lights: must be an array of tables, one [[lights]] per lamp")
    lights = []
    for i, t in enumerate(raw):
        w = f"lights[{i}]"
        _check_keys(t, {f.name for f in dataclasses.fields(LightSpec)}, w)
        direction = np.array(_vec(t, "direction", w, 3, default=(0.0, 0.0, 1.0)))
        if np.linalg.norm(direction) == 0:
            raise SpecError(f"{w}.direction: must not be the zero vector")
        lights.append(LightSpec(
            position_mm=_vec(t, "position_mm", w, 3),
            intensity=_num(t, "intensity", w, default=1.0, lo=0.0, hi=1e4),
            direction=tuple(float(v) for v in direction / np.linalg.norm(direction)),
            beam_deg=_num(t, "beam_deg", w, default=180.0, lo=1.0, hi=180.0),
        ))
    return tuple(lights)


def _table_kind(t: dict, cls, kinds, w: str):
    """(the table's defaults, its ``kind``) after checking its keys against ``cls``'s fields."""
    _check_keys(t, {f.name for f in dataclasses.fields(cls)}, w)
    d = cls()
    kind = t.get("kind", d.kind)
    if kind not in kinds:
        raise SpecError(f"{w}.kind: must be one of {list(kinds)} (got {kind!r})")
    return d, kind


def _parse_finish(t: dict, lights: tuple[LightSpec, ...]) -> FinishSpec:
    w = "finish"
    d, kind = _table_kind(t, FinishSpec, FINISH_KINDS, w)
    f = FinishSpec(
        kind=kind,
        albedo=_num(t, "albedo", w, default=d.albedo, lo=0.0, hi=1.0, lo_open=True),
        ambient=_num(t, "ambient", w, default=d.ambient, lo=0.0, hi=100.0),
        roughness=_num(t, "roughness", w, default=d.roughness, lo=0.01, hi=1.0),
        ior=_num(t, "ior", w, default=d.ior, lo=1.0, hi=3.0, lo_open=True),
        specular=_num(t, "specular", w, default=d.specular, lo=0.0, hi=10.0),
    )
    if kind == "emitter":
        return None  # today's board: the same resolved spec (and cache key) as without [finish]
    if not lights and f.ambient == 0:
        raise SpecError(f"{w}.kind: a {kind} board needs light: add [[lights]] lamps or set {w}.ambient > 0")
    return f


def _parse_background(t: dict, lights: tuple[LightSpec, ...], finish: FinishSpec | None) -> BackgroundSpec | None:
    w = "background"
    d, kind = _table_kind(t, BackgroundSpec, BACKGROUND_KINDS, w)
    bg = BackgroundSpec(
        kind=kind,
        distance_mm=_num(t, "distance_mm", w, default=d.distance_mm, lo=0.0, lo_open=True, hi=10_000.0),
        albedo=_num(t, "albedo", w, default=d.albedo, lo=0.0, hi=1.0),
        contrast=_num(t, "contrast", w, default=d.contrast, lo=0.0, hi=1.0),
        feature_mm=_num(t, "feature_mm", w, default=d.feature_mm, lo=5.0, hi=2000.0),
    )
    if kind == "none":
        return None  # the void: the same resolved spec as without [background]
    if not lights and (finish is None or finish.ambient == 0):
        raise SpecError(f"{w}.kind: a {kind} is lit like the board: add [[lights]] lamps or a [finish] with ambient > 0")
    return bg


def _check_background_behind(spec: SceneSpec):
    """The background plane must lie beyond every board the views can place (the board occludes it).

    Bounded from the spec alone: the far distance (+3 % for distance levels) plus the board's half
    diagonal for a wall; for a floor, that far distance times the steepest downward ray of any
    camera (paraxially, through the port) plus the half diagonal.
    """
    bg = spec.background
    if bg is None:
        return
    v = spec.views
    far = (max(v.distance_levels_mm) * 1.03) if v.distance_levels_mm else v.distance_mm[1]
    x0, x1, y0, y1 = spec.board.extent_mm
    half_diag = math.hypot(x1 - x0, y1 - y0) / 2
    if bg.kind == "wall":
        need = far + half_diag
    else:
        # Camera ray slopes down the image (y / z), shrunk by the port (n_air / n_water paraxially).
        slope = max((cam.image_size[1] - 1 - cam.cy) / cam.fy * (1.0 if cam.port is None else cam.port.n_air / cam.port.n_water)
                    for cam in spec.cameras)
        need = far * slope + half_diag
    if bg.distance_mm <= need:
        raise SpecError(
            f"background.distance_mm: {bg.distance_mm:g} mm puts the {bg.kind} within reach of the board (boards reach "
            f"about {need:.0f} mm at views' far distance {far:g} mm); use a distance beyond {need:.0f} mm"
        )


def _parse_sphere_bar(t: dict) -> SphereBarSpec:
    w = "sphere_bar"
    names = {f.name for f in dataclasses.fields(SphereBarSpec)}
    _check_keys(t, names, w)
    d = SphereBarSpec()
    diam = _vec(t, "diameters_mm", w, 2, default=d.diameters_mm)
    if min(diam) <= 0:
        raise SpecError(f"{w}.diameters_mm: both diameters must be > 0 mm (got {list(diam)})")
    spacing = _num(t, "spacing_mm", w, default=d.spacing_mm, lo=0.0, lo_open=True)
    if spacing <= (diam[0] + diam[1]) / 2:
        raise SpecError(
            f"{w}.spacing_mm: {spacing:g} mm is not more than the sum of the radii ({(diam[0] + diam[1]) / 2:g} mm): "
            "the spheres would overlap; use a larger spacing or smaller diameters"
        )
    dist = _vec(t, "distance_mm", w, 2, default=d.distance_mm)
    if not 0 < dist[0] <= dist[1]:
        raise SpecError(f"{w}.distance_mm: must be [near, far] with 0 < near <= far (got {list(dist)})")
    return SphereBarSpec(
        diameters_mm=diam,
        spacing_mm=spacing,
        postures=_int(t, "postures", w, default=d.postures, lo=1, hi=100),
        distance_mm=dist,
        margin_px=_num(t, "margin_px", w, default=d.margin_px, lo=0.0),
        min_sight_angle_deg=_num(t, "min_sight_angle_deg", w, default=d.min_sight_angle_deg, lo=10.0, hi=90.0),
    )


# Outlines narrower than this carry too few edge pixels for a sub-pixel sphere fit.
MIN_SPHERE_DIAMETER_PX = 16.0


def _check_sphere_bar_fits(spec: SceneSpec):
    """A bar that cannot fit in every image at the near distance (scenes.sphere_bar.placeable), or
    spheres too small to measure at the far one (paraxially: the port multiplies the focal length by
    about n_water / n_air, as in _check_board_fits), are refused before any posture is drawn.
    """
    bar = spec.sphere_bar
    if bar is None:
        return
    near, far = bar.distance_mm
    for cam in spec.cameras:
        if cam.port is None:
            raise SpecError(f"sphere_bar: {cam.name} has no port; the sphere bar is measured under water, give every camera a [cameras.port]")
        face = cam.port.d0_mm + cam.port.t_mm
        if near - bar.spacing_mm / 2 - max(bar.diameters_mm) <= face:
            raise SpecError(
                f"sphere_bar.distance_mm: at the near distance {near:g} mm a sphere can reach {cam.name}'s port "
                f"(outer face at {face:g} mm); use a near distance well beyond spacing_mm / 2 + a diameter"
            )
        scale = cam.port.n_water / cam.port.n_air
        f = min(cam.fx, cam.fy) * scale
        small = f * min(bar.diameters_mm) / far
        if small < MIN_SPHERE_DIAMETER_PX:
            raise SpecError(
                f"sphere_bar.diameters_mm: a {min(bar.diameters_mm):g} mm sphere spans only {small:.1f} px in {cam.name} at "
                f"the far distance {far:g} mm, below the {MIN_SPHERE_DIAMETER_PX:g} px an outline fit needs; use larger "
                "spheres, a nearer distance_mm or a larger --scale"
            )
    from uwbench.scenes.sphere_bar import placeable  # a module of its own: it projects through scenes.optics

    if not placeable(spec, near):
        raise SpecError(
            f"sphere_bar.distance_mm: at the near distance {near:g} mm the bar ({bar.spacing_mm:g} mm, spheres "
            f"{'/'.join(f'{d:g}' for d in bar.diameters_mm)} mm) does not fit, whole and {bar.margin_px:g} px inside, in every "
            "camera's view; increase distance_mm or use a shorter bar"
        )


# --------------------------------------------------------------------------- entry points


def parse_spec(data: dict, source: str = "<spec>") -> SceneSpec:
    """Validate a spec's TOML data (a dict) into a SceneSpec."""
    _check_keys(
        data,
        {"name", "seed", "description", "board", "cameras", "views", "priors", "render", "sphere_bar", "rig", "water", "lights",
         "finish", "background"},
        "spec",
    )
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise SpecError(f"name: required, a non-empty string ({source})")
    check_scene_name(name, f"name ({source})")
    seed = _int(data, "seed", "spec", default=7, lo=0, hi=2**63 - 1)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SpecError(f"description: must be a string (got {description!r:.60})")
    if "board" not in data:
        raise SpecError("board: required table [board] with cols, rows, square_mm")
    board = _parse_board(data["board"])
    cams_raw = data.get("cameras")
    if not isinstance(cams_raw, list) or not 1 <= len(cams_raw) <= MAX_CAMERAS:
        got = f"got {len(cams_raw)}" if isinstance(cams_raw, list) else "missing"
        raise SpecError(f"cameras: required, one [[cameras]] table (mono) or up to {MAX_CAMERAS} (a rig; {got})")
    cameras = tuple(_parse_camera(c, i) for i, c in enumerate(cams_raw))
    if len({c.name for c in cameras}) != len(cameras):
        raise SpecError("cameras[].name: camera names must be unique")
    views = _parse_views(data.get("views", {}))
    priors = _parse_priors(data.get("priors", {}))
    render = _parse_render(data.get("render", {}))
    for i, cam in enumerate(cameras):
        if cam.port is None and views.water > 0:
            raise SpecError(f"cameras[{i}].port: required when views.water > 0 (a camera under water needs a housing)")
        if cam.port is not None:
            face = cam.port.d0_mm + cam.port.t_mm
            if views.distance_mm[0] <= face + board.square_mm:
                raise SpecError(
                    f"views.distance_mm: the near distance {views.distance_mm[0]} mm puts the board behind or "
                    f"on {cam.name}'s port (outer face at {face} mm); use a near distance well beyond it"
                )
    _check_band_ports(cameras, render)
    sphere_bar = _parse_sphere_bar(data["sphere_bar"]) if "sphere_bar" in data else None
    water = _parse_water(data["water"]) if "water" in data else None
    lights = _parse_lights(data["lights"]) if "lights" in data else ()
    for i, lamp in enumerate(lights):
        for cam in cameras:
            Rc, tc = cam.camera_from_rig
            in_cam = Rc @ np.array(lamp.position_mm) + tc
            if cam.port is not None and cam.port.normal_array @ in_cam <= cam.port.d0_mm + cam.port.t_mm:
                raise SpecError(
                    f"lights[{i}].position_mm: {list(lamp.position_mm)} (rig frame) is not in the water beyond {cam.name}'s port; "
                    "lamps sit beside the housing, beyond the port's outer face"
                )
    shared = _parse_rig(data.get("rig", {}))
    finish = _parse_finish(data["finish"], lights) if "finish" in data else None
    background = _parse_background(data["background"], lights, finish) if "background" in data else None
    spec = SceneSpec(name, seed, board, cameras, views, priors, render, description, sphere_bar, shared, water, lights,
                     finish, background)
    _check_background_behind(spec)
    _check_shared_interface(spec)
    _check_board_fits(spec)
    _check_sphere_bar_fits(spec)
    return spec


def _check_band_ports(cameras, render: RenderSpec):
    """Every band's port must be physical and transmit the whole field of view, as the reference one does."""
    if not render.dispersion:
        return
    for i, cam in enumerate(cameras):
        for nm, _ in _dispersion.bands(render):
            try:
                band_cam = dataclasses.replace(cam, port=_dispersion.band_port(cam.port, nm, render.reference_nm, render.glass_abbe))
                _check_port_transmits(band_cam, f"cameras[{i}] at {nm:g} nm")
            except (optics.OpticsError, SpecError) as exc:
                raise SpecError(f"render.bands_nm: the {nm:g} nm band makes cameras[{i}]'s port unusable ({exc}); "
                                "use bands nearer reference_nm or a larger glass_abbe") from None


def _parse_rig(t: dict) -> bool:
    _check_keys(t, {"shared_interface"}, "rig")
    shared = t.get("shared_interface", False)
    if not isinstance(shared, bool):
        raise SpecError(f"rig.shared_interface: must be true or false (got {shared!r})")
    return shared


def port_plane_in_rig(cam: CameraSpec) -> tuple[np.ndarray, float]:
    """(unit normal n, offset D) of the port's inner face in the rig frame: {X : n . X = D}."""
    R, t = cam.rig_from_camera
    n = R @ np.asarray(cam.port.normal, float)
    return n, float(n @ t + cam.port.d0_mm)


def _check_shared_interface(spec: SceneSpec):
    """[rig] shared_interface = true: every port is an air|water plane (t = 0), all one plane of the rig.

    Each camera's normal and d0 are its own (the plane seen from its centre), so a copied
    per-camera port is the usual mistake: the message gives the d0 and normal that would be right.
    """
    if not spec.shared_interface:
        return
    if len(spec.cameras) < 2:
        raise SpecError("rig.shared_interface: needs at least two cameras (one camera always has its own plane)")
    for i, cam in enumerate(spec.cameras):
        if cam.port is None:
            raise SpecError(f"cameras[{i}].port: rig.shared_interface needs every camera behind the shared plane; give it a port")
        if cam.port.t_mm != 0:
            raise SpecError(f"cameras[{i}].port.t_mm: rig.shared_interface is one air|water plane, no glass: use t_mm = 0 "
                            f"(got {cam.port.t_mm:g}), or drop [rig] shared_interface")
    n0, D0 = port_plane_in_rig(spec.cameras[0])
    for i, cam in enumerate(spec.cameras[1:], start=1):
        n, D = port_plane_in_rig(cam)
        angle = math.degrees(math.atan2(np.linalg.norm(np.cross(n, n0)), n @ n0))
        R, t = cam.rig_from_camera
        want_n = R.T @ n0
        want_d0 = D0 - n0 @ t
        if angle > COPLANAR_TOL_DEG or abs(D - D0) > COPLANAR_TOL_MM:
            raise SpecError(
                f"cameras[{i}].port: rig.shared_interface = true, but {cam.name}'s port plane is {angle:.4g} deg and "
                f"{D - D0:+.4g} mm off {spec.cameras[0].name}'s; in one plane it needs normal = "
                f"[{', '.join(f'{v:.9f}' for v in want_n)}] and d0_mm = {want_d0:.6f} (or drop [rig] shared_interface)"
            )


def check_scene_name(name: str, where: str = "name"):
    """A scene name is used as a folder name (captures/NAME): refuse paths, '..' and hidden names."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise SpecError(f"{where}: {name!r:.80} is not a safe folder name; use {NAME_RULE}")


def _check_board_fits(spec: SceneSpec):
    """A board that cannot fit in the image even seen face-on at the far distance: no pose exists."""
    far = spec.views.distance_mm[1]
    b = spec.board
    size = np.array([(b.cols - 1) * b.square_mm, (b.rows - 1) * b.square_mm])
    for cam in spec.cameras:
        w, h = cam.image_size
        scale = 1.0 if cam.port is None else cam.port.n_water / cam.port.n_air
        # Paraxially the port multiplies the focal length by about n_water / n_air.
        with np.errstate(over="ignore"):  # an overflow to inf is still a board that does not fit
            span_px = np.array([cam.fx, cam.fy]) * scale * size / far
        room = np.array([w, h]) - 2 * spec.views.margin_px
        if np.any(span_px > room) and np.any(span_px[::-1] > room):
            raise SpecError(
                f"views.distance_mm: the board's corners span about {span_px.round(0).tolist()} px at the far "
                f"distance {far} mm, more than the {[int(v) for v in room]} px of {cam.name}'s image inside views.margin_px; no pose can satisfy "
                "the range: increase distance_mm or use a smaller board"
            )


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
