"""Mitsuba 3 renders of a checkerboard (or a ball bar's spheres, :class:`SphereRenderer`) seen through a flat port.

The scene is in millimetres, in the camera's frame (OpenCV axes). It holds the port's two faces as
Mitsuba ``dielectric`` rectangles (their normals point back at the camera, so the camera side is
each face's exterior) and the board as a rectangle ``area`` emitter whose radiance is a ``bitmap``
texture with one texel per square and nearest filtering: the pattern's edges are exact.

Primary rays are our own, not a Mitsuba sensor's: pixel sample positions go through the exact
K (fx != fy allowed) and the inverse of OpenCV's distortion, with pixel (0, 0)'s centre at 0.0,
so the images obey the same camera model as the truth.

Two modes:
- ``refract`` (default): deterministic. Each ray follows the transmitted lobe of each dielectric
  (Mitsuba's own BSDF sample, transmission only, Fresnel-weighted) to the board. Pixels are box-
  filtered: one sample at every pixel centre, then adaptive supersampling of the pixels whose 3x3
  neighbourhood is not flat (the square edges), with a low-discrepancy pattern per pixel.
- ``path``: Mitsuba's own path integrator fed with our rays: reflections, ghosts, noise.

Continuation rays start a small step along their own direction, not along the surface normal as
``spawn_ray`` does: a step along the ray keeps it on the same line, so it cannot bias the corners.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from dataclasses import dataclass

import numpy as np

from uwbench.core.errors import RunError
from uwbench.scenes import dispersion, optics
from uwbench.scenes.spec import BackgroundSpec, BoardSpec, CameraSpec, FinishSpec, LightSpec, RenderSpec, WaterSpec, bowed_points

_CONTINUE_MM = 1e-3  # step along the ray past an interface (scene in mm; faces >= 1e-3 mm apart)
_MAX_RAYS = 1 << 23  # rays per wavefront: bounds memory (each ray holds ~200 bytes of state)
_EDGE_THRESHOLD = 0.01  # a pixel is an edge pixel if its 3x3 neighbourhood spans > 1 % of white
_EDGE_PROBE_SPP = 16  # first-level samples in edge pixels; only mixed pixels get the rest
_BACKSCATTER_STEPS = 12  # quadrature nodes per ray (measured: within 0.002 of full scale of 64 nodes, half an 8-bit step)
_WATER_MAX_PATH_MM = 10_000.0  # rays that miss everything: the water beyond 10 m adds < 1e-4 of white

_VARIANT: str | None = None


class RenderError(RunError):
    pass


def _gpu_present() -> bool:
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) == "":
        return False
    return any(os.path.exists(p) for p in ("/dev/nvidia0", "/dev/nvidiactl"))


# The portable LLVM target: Haswell's ISA (x86-64-v3: AVX2, FMA, BMI) at 8 float lanes, which every
# x86-64 CPU sold since 2015 runs. Measured (1 sun2024-tilted@0.25 view): at a fixed vector width
# the target CPU and features do not change a bit (rocketlake = haswell at 8 and 4 lanes,
# rocketlake = skylake-avx512 at 16), while the width does (16 vs 8 vs 4: ~900 edge pixels differ
# by up to 0.0033, corners by up to 5e-4 px). drjit's default width is the host's register size,
# so without the pin an AVX-512 and an AVX2 machine render different bits. Not verified on a second
# CPU model: Embree (Mitsuba's ray tracer for llvm) picks its own ISA at run time, so renders may
# still differ across CPUs in the last bits; the gate's tolerances do not rely on bit identity.
PORTABLE_CPU = "haswell"
PORTABLE_WIDTH = 8
_PORTABLE_NEEDS = ("+avx2", "+fma")  # llvm.fma without hardware FMA aborts the process (drjit 1.5)
LLVM_WIDTHS = (4, 8, 16)

_ISA: dict | None = None


def _drjit_core():
    """libdrjit-core.so's target API via ctypes: drjit's Python module does not wrap it.

    The symbols are C++ (mangled) functions of drjit 1.5: jit_llvm_set_target(const char *cpu,
    const char *features, uint32_t width), jit_llvm_target_cpu(), jit_llvm_target_features(),
    jit_llvm_vector_width().
    """
    import ctypes

    import drjit as dr

    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    try:
        api = {
            "set": lib._Z19jit_llvm_set_targetPKcS0_j,
            "cpu": lib._Z19jit_llvm_target_cpuv,
            "features": lib._Z24jit_llvm_target_featuresv,
            "width": lib._Z21jit_llvm_vector_widthv,
        }
    except AttributeError as exc:
        raise RenderError(
            f"drjit {dr.__version__}: libdrjit-core.so lacks the LLVM target API ({exc}); set UWBENCH_LLVM_TARGET=native "
            "to render with drjit's own target"
        ) from None
    api["set"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    api["set"].restype = None
    api["cpu"].restype = api["features"].restype = ctypes.c_char_p
    api["width"].restype = ctypes.c_uint32
    return api


def _llvm_isa(api) -> dict:
    return {
        "backend": "llvm",
        "target_cpu": (api["cpu"]() or b"").decode(),
        "target_features": (api["features"]() or b"").decode(),
        "vector_width": int(api["width"]()),
    }


def _pin_llvm_target() -> dict:
    """Set the LLVM target before the first render kernel; returns the ISA record (truth.json, cache key).

    UWBENCH_LLVM_TARGET: ``portable`` (default: PORTABLE_CPU, no extra features) or ``native``
    (drjit's host target). UWBENCH_LLVM_WIDTH: 4, 8 or 16 float lanes (default 8 portable, the host's
    native). A CPU without AVX2/FMA falls back to native, with a warning, since the portable kernels
    would not run there. drjit keys its on-disk kernel cache (~/.drjit) by a hash of the kernel's
    IR, which holds the target CPU, features and vector types: a kernel compiled for one target is
    never reused for another (checked: each target compiled its own kernels into a shared cache and
    rendered the same bits as with a fresh one).
    """
    import logging

    api = _drjit_core()
    native = _llvm_isa(api)
    if not native["target_cpu"]:
        return native  # the LLVM backend did not load: the first kernel reports why
    mode = os.environ.get("UWBENCH_LLVM_TARGET", "portable").strip() or "portable"
    if mode not in ("portable", "native"):
        raise RenderError(f"UWBENCH_LLVM_TARGET={mode!r}: must be 'portable' (default) or 'native'")
    width_env = os.environ.get("UWBENCH_LLVM_WIDTH", "").strip()
    width = None
    if width_env:
        if width_env not in {str(w) for w in LLVM_WIDTHS}:
            raise RenderError(f"UWBENCH_LLVM_WIDTH={width_env!r}: must be one of {', '.join(map(str, LLVM_WIDTHS))}")
        width = int(width_env)
        # Wider than the hardware registers makes LLVM abort the process ("Do not know how to split").
        if width > native["vector_width"]:
            raise RenderError(
                f"UWBENCH_LLVM_WIDTH={width}: this CPU's registers hold {native['vector_width']} floats; "
                f"use {native['vector_width']} or less"
            )
    if mode == "portable" and not all(f in native["target_features"].split(",") for f in _PORTABLE_NEEDS):
        logging.getLogger("uwbench.render").warning(
            "CPU %s lacks AVX2/FMA: rendering with its native LLVM target; pixels may differ from other machines in the last bits",
            native["target_cpu"],
        )
        mode = "native"
    if mode == "portable":
        api["set"](PORTABLE_CPU.encode(), None, width or PORTABLE_WIDTH)
    elif width is not None:
        api["set"](native["target_cpu"].encode(), native["target_features"].encode(), width)
    isa = _llvm_isa(api)
    isa.update(mode=mode, host_cpu=native["target_cpu"])
    return isa


def select_variant() -> str:
    """Choose and set the Mitsuba variant once: UWBENCH_VARIANT, else cuda (GPU), else llvm.

    For llvm the LLVM target is pinned first (see _pin_llvm_target), so the vector width, which
    changes the pixels' last bits, does not depend on the CPU.
    """
    global _VARIANT, _ISA
    import mitsuba as mi

    if _VARIANT is not None:
        return _VARIANT
    wanted = os.environ.get("UWBENCH_VARIANT")
    candidates = [wanted] if wanted else (["cuda_ad_rgb"] if _gpu_present() else []) + ["llvm_ad_rgb"]
    errors = []
    for variant in candidates:
        if variant not in mi.variants():
            errors.append(f"{variant}: not in this Mitsuba build")
            continue
        try:
            isa = _pin_llvm_target() if variant.startswith("llvm") else {"backend": variant.split("_")[0]}
            mi.set_variant(variant)
            import drjit as dr

            dr.eval(mi.Float(1.0) + 1.0)  # the first kernel is where a missing libLLVM/CUDA fails
            _VARIANT, _ISA = variant, isa
            return variant
        except RenderError:
            raise  # a bad UWBENCH_LLVM_* setting: say so rather than try another backend
        except Exception as exc:  # noqa: BLE001 - report every backend that failed
            errors.append(f"{variant}: {exc}")
    raise RenderError(
        "no vectorised Mitsuba variant works here ("
        + "; ".join(errors)
        + "). llvm_ad_rgb needs libLLVM >= 17: on Debian/Ubuntu `apt-get install libllvm19` "
        "(or point DRJIT_LIBLLVM_PATH at libLLVM.so)."
    )


def isa() -> dict:
    """What the render kernels were compiled for: backend and, for llvm, target CPU, features, width."""
    select_variant()
    return dict(_ISA)


def mitsuba_versions() -> dict:
    import drjit as dr
    import mitsuba as mi

    return {"mitsuba": mi.__version__, "drjit": dr.__version__, "variant": select_variant(), "isa": isa()}


# --------------------------------------------------------------------------- scene building


def board_texture(board: BoardSpec, black_level: float) -> np.ndarray:
    """One texel per square, margin included; square (a, b) covering x in [(a-1)s, a s] is black iff a+b even.

    Rows run along board y. Square (0, 0), diagonally outside corner 0, is black; with cols + rows
    odd the 180-degree rotation swaps the colours, which is what orders the corners. A ChArUco
    board: charuco_texture.
    """
    if board.is_charuco:
        return charuco_texture(board, black_level)
    m = board.margin_squares
    H, W = board.rows + 1 + 2 * m, board.cols + 1 + 2 * m
    tex = np.ones((H, W), dtype=np.float32)
    b, a = np.mgrid[0 : board.rows + 1, 0 : board.cols + 1]
    tex[m : m + board.rows + 1, m : m + board.cols + 1] = np.where((a + b) % 2 == 0, black_level, 1.0)
    return tex


# Texels per square of a ChArUco texture are searched up to this; the texture stays under ~64 MB.
_CHARUCO_MAX_TEXELS_PER_SQUARE = 480


def charuco_texels_per_square(board: BoardSpec) -> int:
    """The fewest texels per square that put every square and marker-cell edge on a texel edge.

    With nearest filtering an edge on a texel boundary is as exact as the chessboard's one texel
    per square: the square corners are (any integer count keeps those exact), and so are the
    markers' cells when the marker side and its white inset are whole multiples of a texel.
    Ratios no count up to _CHARUCO_MAX_TEXELS_PER_SQUARE aligns get that many (markers then
    within 1/480 of a square; the corners stay exact).
    """
    import cv2

    cells = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)).markerSize + 2  # + the black border
    for p in range(cells, _CHARUCO_MAX_TEXELS_PER_SQUARE + 1):
        marker = board.marker_ratio * p
        inset = (p - marker) / 2
        if abs(marker / cells - round(marker / cells)) < 1e-9 and abs(inset - round(inset)) < 1e-9:
            return p
    return _CHARUCO_MAX_TEXELS_PER_SQUARE


def charuco_texture(board: BoardSpec, black_level: float) -> np.ndarray:
    """OpenCV's own image of the ChArUco board (CharucoBoard.generateImage), white margin added.

    Rows run along board y, like board_texture's; square (0, 0) is black as there, so the corners
    (the chessboard's) are where a chessboard of the same size has them.
    """
    p = charuco_texels_per_square(board)
    sx, sy = board.cols + 1, board.rows + 1
    img = board.opencv_charuco().generateImage((sx * p, sy * p), marginSize=0, borderBits=1)
    m = board.margin_squares * p
    tex = np.ones((sy * p + 2 * m, sx * p + 2 * m), dtype=np.float32)
    tex[m : m + sy * p, m : m + sx * p] = np.where(img < 128, black_level, 1.0)
    return tex


def _board_local_to_board(board: BoardSpec) -> np.ndarray:
    """4x4: Mitsuba rectangle local ([-1,1]^2, normal +z) -> board frame, emitting towards -z_board.

    A 180-degree turn about x (x, y, z) -> (x, -y, -z) keeps det = +1; texture row r then maps to
    board y decreasing, which board_texture's rows are flipped for.
    """
    x0, x1, y0, y1 = board.extent_mm
    hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
    return np.array(
        [[hx, 0, 0, (x0 + x1) / 2], [0, -hy, 0, (y0 + y1) / 2], [0, 0, -1.0, 0], [0, 0, 0, 1.0]], dtype=float
    )


def _port_face_transform(normal: np.ndarray, offset_mm: float, half_size_mm: float) -> np.ndarray:
    """4x4 for a square face n.X = offset whose Mitsuba normal (+z local) points back at the camera."""
    z = -normal
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2] = x * half_size_mm, y * half_size_mm, z
    M[:3, 3] = normal * offset_mm
    return M


def _max_field_tan(cam: CameraSpec) -> float:
    w, h = cam.image_size
    border = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [w / 2, 0], [0, h / 2]], dtype=float)
    xy = optics.undistort(optics.pixels_to_normalized(border, cam.K), cam.dist)
    return float(np.max(np.linalg.norm(xy, axis=1)))


@dataclass
class _Scene:
    scene: object
    params: object
    board_key: str
    n_interfaces: int
    board_vertices: np.ndarray | None = None  # a bowed board: its mesh's vertices, board frame (V, 3)


_BOW_SUBDIV = 4  # mesh columns per square: every corner is a vertex, the chords stay within 1e-3 mm of the bow


def _bowed_board_mesh(board: BoardSpec, bow_mm: float) -> tuple[dict, np.ndarray]:
    """A bowed board as a Mitsuba ``ply`` mesh (board frame; its dict and vertices): a grid of
    vertices with the square corners among them (so the truth corners are exact), cylindrical
    along y so each quad is planar. Texture coordinates are the flat board's.

    Mitsuba builds meshes with emitters from files, so the mesh goes through a temporary PLY.
    """
    import tempfile

    x0, x1, y0, y1 = board.extent_mm
    nx = round((x1 - x0) / board.square_mm) * _BOW_SUBDIV
    ny = round((y1 - y0) / board.square_mm)
    gx, gy = np.meshgrid(np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1))
    flat = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    verts = bowed_points(board, bow_mm, flat)
    uv = np.stack([(gx.ravel() - x0) / (x1 - x0), (y1 - gy.ravel()) / (y1 - y0)], axis=1)  # v down: the texture rows are flipped
    idx = np.arange(gx.size).reshape(ny + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    # Wound so the normal is -z_board: the emitting side faces the camera, as the rectangle's does.
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)])
    vdata = np.hstack([verts, uv]).astype("<f4")
    fdata = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fdata["n"], fdata["i"] = 3, faces
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vdata)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float u\nproperty float v\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    tmp = tempfile.NamedTemporaryFile(suffix=".ply", delete=False)
    with tmp:
        tmp.write(head.encode() + vdata.tobytes() + fdata.tobytes())
    return {"type": "ply", "filename": tmp.name, "face_normals": True}, verts


def build_scene(cam: CameraSpec, set_name: str, board: BoardSpec, render: RenderSpec, medium=None,
                lighting: _Lighting | None = None) -> _Scene:
    """The Mitsuba scene for one camera and one set (the board pose is set per view).

    ``medium`` (a _Medium) matters in path mode only: the water beyond the port becomes a
    ``homogeneous`` medium and the lamps point/spot emitters in it (refract mode models both itself).
    ``lighting`` (a lit board and/or a background): in refract mode the board and the background are
    emitters whose radiance is their albedo texture, shaded analytically at the hit point
    (_shade); in path mode they are Mitsuba BSDFs (diffuse, roughplastic) lit by the lamp emitters.
    """
    import mitsuba as mi

    select_variant()
    port = optics.port_for_set(cam.port, set_name)
    tex = board_texture(board, render.black_level)[::-1].copy()  # see _board_local_to_board
    shapes = {
        "type": "scene",
        "board": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(_board_local_to_board(board)),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
            "emitter": {
                "type": "area",
                "radiance": {
                    "type": "bitmap",
                    "bitmap": mi.Bitmap(tex[:, :, None]),
                    "filter_type": "nearest",
                    "wrap_mode": "clamp",
                    "raw": True,
                },
            },
        },
    }
    if lighting is not None and render.mode == "path":
        _path_materials(shapes, tex, lighting)
    if lighting is not None and lighting.background is not None:
        shapes["background"] = _background_shape(cam, lighting, render.mode == "path")
    verts = ply = None
    if render.bow_mm > 0:
        mesh, verts = _bowed_board_mesh(board, render.bow_mm)
        ply = mesh["filename"]
        board_entry = shapes["board"]
        del board_entry["to_world"]
        board_entry.update(mesh)
    port_shapes, n_interfaces = _port_shapes(cam, port, medium if render.mode == "path" else None)
    shapes.update(port_shapes)
    try:
        scene = mi.load_dict(shapes)
    finally:
        if ply is not None:
            os.unlink(ply)
    params = mi.traverse(scene)
    if lighting is not None:
        lighting.bind(scene)
    if verts is not None:
        return _Scene(scene, params, "board.vertex_positions", n_interfaces, verts)
    key = next(k for k in params.keys() if k.endswith("to_world") and "board" in k)
    return _Scene(scene, params, key, n_interfaces)


# --------------------------------------------------------------------------- lit board, background


@dataclass
class _Lighting:
    """A lit board ([finish], None: the emitter board) and a background plane, for one camera of the water set."""

    finish: FinishSpec | None
    background: BackgroundSpec | None
    seed: int  # the scene seed: the background's texture
    background_ptr: object = None  # the background shape in the built scene (refract mode tells hits apart by it)

    def bind(self, scene):
        import mitsuba as mi

        for shape in scene.shapes():
            if shape.id() == "background":
                self.background_ptr = mi.ShapePtr(shape)


_BACKGROUND_TILE_TEXELS = 64  # texels per feature (tile side, pebble): ~2 mm for 150 mm features
_BACKGROUND_PERIOD = 8  # features per texture period (the texture repeats beyond it)
_FLOOR_REACH_MM = 10_000.0  # the sea floor runs out to 10 m: beyond it the water hides it anyway


def background_texture(bg: BackgroundSpec, seed: int) -> np.ndarray:
    """The background's albedo, one period (square, float32, values in [0, 1]), seeded.

    A wall: square tiles with per-tile albedo (uniform +- contrast / 2), 5 % of the side dark grout,
    and a fine mottle. A floor: sand noise at three scales plus pebbles (discs of 0.3-1 feature,
    lighter or darker). Both wrap seamlessly, so the repeat has no seam edge.
    """
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng([seed, 0xBAC6])
    p, n = _BACKGROUND_TILE_TEXELS, _BACKGROUND_PERIOD
    size = p * n
    c = bg.contrast
    if bg.kind == "wall":
        tiles = 1.0 + c * rng.uniform(-0.5, 0.5, (n, n))
        rel = np.kron(tiles, np.ones((p, p)))
        grout = max(1, round(0.05 * p))
        idx = np.arange(size) % p
        line = (idx < grout)
        rel[line, :] = 1.0 - c
        rel[:, line] = 1.0 - c
        mottle = gaussian_filter(rng.standard_normal((size, size)), 2.0, mode="wrap")
        rel = rel + 0.1 * c * mottle / mottle.std()
    else:
        rel = np.zeros((size, size))
        for sigma, weight in ((2.0, 0.25), (8.0, 0.35), (32.0, 0.4)):
            octave = gaussian_filter(rng.standard_normal((size, size)), sigma, mode="wrap")
            rel += weight * octave / octave.std()
        rel = 1.0 + 0.25 * c * rel
        v, u = np.mgrid[0:size, 0:size]
        for _ in range(3 * n):
            cu, cv = rng.uniform(0, size, 2)
            radius = rng.uniform(0.15, 0.5) * p
            du = (u - cu + size / 2) % size - size / 2  # wrapped distance: pebbles cross the seam whole
            dv = (v - cv + size / 2) % size - size / 2
            rel[du * du + dv * dv < radius * radius] = 1.0 + c * rng.choice([-0.6, 0.6])
    return np.clip(bg.albedo * rel, 0.0, 1.0).astype(np.float32)


def _background_shape(cam: CameraSpec, lighting: _Lighting, path_mode: bool) -> dict:
    """The background plane (rig frame, see BackgroundSpec) in this camera's frame, its face towards the rig."""
    import mitsuba as mi

    bg = lighting.background
    D = bg.distance_mm
    if bg.kind == "wall":
        half = D * (_max_field_tan(cam) + 1.0) + 1000.0
        # Local x -> x, y -> -y, z -> -z (det +1): the face looks back at the rig.
        M_rig = np.array([[half, 0, 0, 0], [0, -half, 0, 0], [0, 0, -1.0, D], [0, 0, 0, 1.0]])
        extent = (2 * half, 2 * half)
    else:
        half_x, half_z = _FLOOR_REACH_MM, _FLOOR_REACH_MM / 2
        # Local x -> x, y -> z, z -> -y (det +1): the face looks up at the rig.
        M_rig = np.array([[half_x, 0, 0, 0], [0, 0, -1.0, D], [0, half_z, 0, half_z], [0, 0, 0, 1.0]])
        extent = (2 * half_x, 2 * half_z)
    Rc, tc = cam.camera_from_rig
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rc, tc
    period_mm = bg.feature_mm * _BACKGROUND_PERIOD
    tex = {
        "type": "bitmap",
        "bitmap": mi.Bitmap(background_texture(bg, lighting.seed)[:, :, None]),
        "filter_type": "bilinear",
        "wrap_mode": "repeat",
        "raw": True,
        "to_uv": mi.ScalarTransform4f.scale([extent[0] / period_mm, extent[1] / period_mm, 1.0]),
    }
    shape = {"type": "rectangle", "to_world": mi.ScalarTransform4f(T @ M_rig)}
    if path_mode:
        shape["bsdf"] = {"type": "diffuse", "reflectance": tex}
    else:
        shape["bsdf"] = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
        shape["emitter"] = {"type": "area", "radiance": tex}
    return shape


def _path_materials(shapes: dict, tex: np.ndarray, lighting: _Lighting):
    """Path mode: the lit board as Mitsuba's diffuse (matte) or roughplastic (laminate, GGX) BSDF, no emitter."""
    import mitsuba as mi

    f = lighting.finish
    if f is None:
        return
    board = shapes["board"]
    reflectance = {"type": "bitmap", "bitmap": mi.Bitmap((tex * f.albedo)[:, :, None]), "filter_type": "nearest",
                   "wrap_mode": "clamp", "raw": True}
    del board["emitter"]
    if f.kind == "diffuse":
        board["bsdf"] = {"type": "diffuse", "reflectance": reflectance}
    else:
        board["bsdf"] = {"type": "roughplastic", "distribution": "ggx", "alpha": f.roughness, "int_ior": f.ior,
                         "ext_ior": 1.333, "diffuse_reflectance": reflectance,
                         "specular_reflectance": {"type": "rgb", "value": f.specular}, "nonlinear": False}
    if f.ambient > 0:
        # Even light from every direction: Mitsuba's constant environment, at ambient white radiance.
        shapes["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": f.ambient}}


def _ggx_coat(f: FinishSpec, n, wi, wo, cos_i, cos_o):
    """The laminate's specular BRDF F D G / (4 cos_i cos_o), 1/sr.

    GGX normal distribution D and Smith's separable masking G1(wi) G1(wo) (Walter et al. 2007,
    EGSR), the coat's dielectric Fresnel F at the half vector (Mitsuba's fresnel), times ``specular``.
    """
    import drjit as dr
    import mitsuba as mi

    a2 = f.roughness * f.roughness
    h = dr.normalize(wi + wo)
    cos_h = dr.maximum(dr.dot(n, h), 0.0)
    D = a2 / (math.pi * dr.square(cos_h * cos_h * (a2 - 1.0) + 1.0))

    def g1(c):
        return 2.0 * c / (c + dr.sqrt(a2 + (1.0 - a2) * c * c))

    F = mi.fresnel(dr.maximum(dr.dot(wi, h), 0.0), f.ior / 1.333)[0]  # the coat meets water
    return f.specular * F * D * g1(cos_i) * g1(cos_o) / (4.0 * dr.maximum(cos_i * cos_o, 1e-9))


def _shade(lighting: _Lighting, medium, scene, si, d, albedo, hit):
    """Radiance leaving lit surfaces towards the camera, at refract-mode hits (board or background).

    ``albedo`` is the emitter's texture value at the hit. Each lamp adds albedo / pi x its irradiance
    (inverse square, the cosine at the surface, the spot cone, exp(-c r) over the lamp's leg through
    the water); the laminate adds its GGX glare; ``ambient`` adds albedo x ambient. The background
    sees a lamp only where the board does not shadow it (a shadow ray); a plane board cannot shadow
    itself from lamps on its lit side. An emitter board keeps its radiance unshaded.
    """
    import drjit as dr
    import mitsuba as mi

    if lighting.background_ptr is not None:
        on_bg = hit & (si.shape == lighting.background_ptr)
    else:
        on_bg = mi.Bool(False)
    on_board = hit & ~on_bg
    f = lighting.finish
    n = si.n
    n = dr.select(dr.dot(n, d) > 0, -n, n)  # the side facing the camera
    wo = -d
    cos_o = dr.maximum(dr.dot(n, wo), 0.0)
    ambient = 0.0 if f is None else f.ambient
    irr = dr.zeros(mi.Float, dr.width(albedo)) + ambient * math.pi  # irradiance in lamp units: L = albedo E / pi
    glare = dr.zeros(mi.Float, dr.width(albedo))
    for lamp in medium.lamps_cam:
        E, r, travel = _lamp_irradiance(lamp, si.p)
        wi = -travel
        cos_i = dr.maximum(dr.dot(n, wi), 0.0)
        E_n = E * cos_i * dr.exp(-medium.c * r)
        if lighting.background_ptr is not None:
            shadow = scene.ray_test(si.spawn_ray_to(mi.Point3f(*lamp[0])), on_bg)
            E_n = dr.select(on_bg & shadow, 0.0, E_n)
        irr += E_n
        if f is not None and f.kind == "glossy":
            glare += dr.select(on_board & (cos_i > 0) & (cos_o > 0), _ggx_coat(f, n, wi, wo, cos_i, cos_o) * E_n, 0.0)
    lit = albedo * irr / math.pi
    board_lit = lit * (1.0 if f is None else f.albedo) + glare
    out = dr.select(on_bg, lit, dr.select(on_board, board_lit if f is not None else albedo, albedo))
    return dr.select(hit, out, 0.0)


def _mitsuba_water(medium) -> dict:
    """Mitsuba's homogeneous medium for the water (coefficients per mm: the scene is in mm)."""
    w = medium.water
    c = w.attenuation_per_m / 1000.0
    return {
        "type": "homogeneous",
        "sigma_t": {"type": "rgb", "value": c},
        "albedo": {"type": "rgb", "value": (w.scattering_per_m / w.attenuation_per_m) if c > 0 else 0.0},
        "phase": {"type": "hg", "g": w.phase_g},
    }


def _mitsuba_lamps(medium) -> dict:
    """The lamps as point lights, spots where they have a beam: the intensity that gives E = pi at 1 m (LightSpec)."""
    import mitsuba as mi

    out = {}
    for i, (pos, intensity, axis, cos_half) in enumerate(medium.lamps_cam):
        value = intensity * math.pi * 1e6
        if cos_half <= -1.0:
            out[f"lamp{i}"] = {"type": "point", "position": [float(v) for v in pos], "intensity": {"type": "rgb", "value": value}}
        else:
            half = math.degrees(math.acos(cos_half))
            up = [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0]
            out[f"lamp{i}"] = {
                "type": "spot",
                "to_world": mi.ScalarTransform4f().look_at(origin=[float(v) for v in pos],
                                                           target=[float(p + a) for p, a in zip(pos, axis)], up=up),
                "intensity": {"type": "rgb", "value": value},
                "cutoff_angle": half + 1.0,
                "beam_width": max(half - 1.0, 0.1),
            }
    return out


def _port_shapes(cam: CameraSpec, port, medium=None) -> tuple[dict, int]:
    """The port's faces as Mitsuba dielectric rectangles, and how many interfaces a ray crosses.

    With a ``medium`` (path mode), the outermost face's interior (the side away from the camera,
    its normal pointing back at it) is the water medium, and the lamps are added.
    """
    import mitsuba as mi

    shapes = {}
    n_interfaces = 0
    if port is not None:
        n = port.normal_array
        # Faces just big enough for the field of view, so a stereo partner's rays never meet them.
        half = 1.5 * (port.d0_mm + port.t_mm) * (_max_field_tan(cam) + 0.2) / max(n[2], 0.5) + 5.0
        shapes["port_inner"] = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(_port_face_transform(n, port.d0_mm, half)),
            "bsdf": {"type": "dielectric", "int_ior": port.n_glass, "ext_ior": port.n_air},
        }
        n_interfaces = 1
        if port.t_mm > 0:
            shapes["port_outer"] = {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f(_port_face_transform(n, port.d0_mm + port.t_mm, half)),
                "bsdf": {"type": "dielectric", "int_ior": port.n_water, "ext_ior": port.n_glass},
            }
            n_interfaces = 2
        else:
            # No glass: the single interface is air -> outside medium.
            shapes["port_inner"]["bsdf"] = {"type": "dielectric", "int_ior": port.n_water, "ext_ior": port.n_air}
        if medium is not None:
            shapes["port_outer" if port.t_mm > 0 else "port_inner"]["interior"] = _mitsuba_water(medium)
            shapes.update(_mitsuba_lamps(medium))
    return shapes, n_interfaces


def set_board_pose(sc: _Scene, R: np.ndarray, t: np.ndarray, board: BoardSpec):
    import mitsuba as mi

    if sc.board_vertices is not None:
        sc.params[sc.board_key] = mi.Float((sc.board_vertices @ R.T + t).astype(np.float32).ravel())
        sc.params.update()
        return
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    sc.params[sc.board_key] = mi.Transform4f(M @ _board_local_to_board(board))
    sc.params.update()


# --------------------------------------------------------------------------- rays


def pixel_directions(cam: CameraSpec, u: np.ndarray, v: np.ndarray):
    """Unit air directions (drjit Vector3f) of pixel positions (u, v), exact K and distortion.

    Undistortion runs in float64 inside drjit (Newton, analytic Jacobian); float32 rays follow.
    """
    import drjit as dr
    import mitsuba as mi

    F64 = dr.float64_array_t(mi.Float)
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx, cam.cy
    xd = (F64(u) - cx) / fx
    yd = (F64(v) - cy) / fy
    k1, k2, p1, p2, k3 = cam.dist
    x, y = F64(xd), F64(yd)
    if any(cam.dist):
        for _ in range(8):  # quadratic convergence from the distorted point: 8 is ample
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dr_dr2 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            fxv = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fyv = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            a = radial + 2 * x * x * dr_dr2 + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dr_dr2 + 2 * p1 * x + 2 * p2 * y
            e = radial + 2 * y * y * dr_dr2 + 6 * p1 * y + 2 * p2 * x
            det = a * e - b * b
            x = x - (e * fxv - b * fyv) / det
            y = y - (-b * fxv + a * fyv) / det
    inv = dr.rsqrt(x * x + y * y + 1)
    return mi.Vector3f(mi.Float(x * inv), mi.Float(y * inv), mi.Float(inv))


def _board_or_interface(sc, ctx, si, ray, active, weight, L):
    """One hit of a refract-mode ray: add the board's radiance where it hit the board, else follow
    the dielectric's transmitted lobe (Fresnel-weighted), stepping along the new direction."""
    import drjit as dr
    import mitsuba as mi

    emitter = si.emitter(sc.scene, active)
    hit_board = active & (emitter != None)  # noqa: E711 - drjit pointer comparison
    L += dr.select(hit_board, weight * emitter.eval(si, hit_board)[0], 0.0)
    active &= ~hit_board
    bsdf = si.bsdf(ray)
    bs, w = bsdf.sample(ctx, si, 1.0, mi.Point2f(0.5, 0.5), active)
    active &= bs.pdf > 0
    weight *= w[0]
    d_out = si.to_world(bs.wo)
    return mi.Ray3f(si.p + d_out * _CONTINUE_MM, d_out), active, weight, L


def _trace_refract(sc: _Scene, d):
    """Radiance along camera rays with direction ``d``: transmitted lobes only, Fresnel-weighted."""
    import mitsuba as mi

    ctx = mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.DeltaTransmission)
    ray = mi.Ray3f(mi.Point3f(0.0), d)
    weight = mi.Float(1.0)
    L = mi.Float(0.0)
    active = mi.Bool(True)
    for _ in range(sc.n_interfaces + 1):
        si = sc.scene.ray_intersect(ray, active)
        active &= si.is_valid()
        ray, active, weight, L = _board_or_interface(sc, ctx, si, ray, active, weight, L)
    return L



@dataclass
class _Medium:
    """The water set's medium in one camera's frame: coefficients per mm, lamps in camera coordinates."""

    water: WaterSpec
    lamps_cam: list  # (position (3,), intensity, direction (3,), cos of the beam half-angle)

    @property
    def c(self) -> float:
        return self.water.attenuation_per_m / 1000.0

    @property
    def veil_c(self) -> float:
        w = self.water
        return (w.attenuation_per_m if w.veiling_per_m is None else w.veiling_per_m) / 1000.0


def _lamp_irradiance(lamp, x):
    """Irradiance (white-radiance units, see LightSpec) and unit travel direction of a lamp's light at points x."""
    import drjit as dr
    import mitsuba as mi

    pos, intensity, axis, cos_half = lamp
    delta = x - mi.Point3f(*pos)
    r2 = dr.squared_norm(delta)
    r = dr.sqrt(r2)
    travel = delta / r
    E = intensity * math.pi * 1e6 / r2  # intensity 1: E = pi at 1000 mm, a white Lambertian radiance of 1
    if cos_half > -1.0:
        # A 2-degree soft edge: real spots fall off over a few degrees, and a hard cut would alias.
        cos_axis = dr.dot(travel, mi.Vector3f(*axis))
        soft = math.sin(math.radians(2.0))
        E = E * dr.clip((cos_axis - cos_half) / soft + 0.5, 0.0, 1.0)
    return E, r, travel


def _water_radiance(medium: _Medium, o, d, seg, emitted):
    """(direct, scattered) radiance reaching the start ``o`` of a water path of length ``seg`` along
    ``d`` that ends on ``emitted``.

    Direct light attenuated as exp(-c z), ambient veiling light B_inf (1 - exp(-beta_B z))
    (Akkaynak & Treibitz 2018), and the lamps' single-scattered light, integrated over the path
    with nodes crowded near its start (s = seg u^2), where the lamps beside the housing are.
    """
    import drjit as dr

    w = medium.water
    direct = emitted * dr.exp(-medium.c * seg)
    L = dr.zeros(type(seg), dr.width(seg))
    if w.veiling_light > 0:
        L += w.veiling_light * (1.0 - dr.exp(-medium.veil_c * seg))
    b = w.scattering_per_m / 1000.0
    if b > 0 and medium.lamps_cam:
        g = w.phase_g
        n = _BACKSCATTER_STEPS
        for k in range(n):
            u = (k + 0.5) / n
            s = seg * (u * u)
            ds = seg * (2.0 * u / n)
            x = o + d * s
            for lamp in medium.lamps_cam:
                E, r, travel = _lamp_irradiance(lamp, x)
                # Scattering angle between the lamp light's travel and the direction to the camera (-d).
                cos_t = -dr.dot(travel, d)
                phase = (1 - g * g) / (4 * math.pi * dr.power(1 + g * g - 2 * g * cos_t, 1.5))
                L += b * phase * E * dr.exp(-medium.c * (r + s)) * ds
    return direct, L


def _trace_refract_thin_lens(sc: _Scene, o, d, medium: _Medium | None, scatter: bool = True, lighting: _Lighting | None = None):
    """As _trace_refract, from pupil points ``o``, and through ``medium`` after the last interface.

    Returns (direct, scattered) radiance; the scattered light (veil, backscatter) is smooth across
    a pixel, so supersampling computes it at the pixel centre only (``scatter`` False skips it).
    """
    import drjit as dr
    import mitsuba as mi

    ctx = mi.BSDFContext(mi.TransportMode.Radiance, mi.BSDFFlags.DeltaTransmission)
    ray = mi.Ray3f(o, d)
    weight = mi.Float(1.0)
    L = mi.Float(0.0)
    L_scatter = mi.Float(0.0)
    active = mi.Bool(True)
    for i in range(sc.n_interfaces + 1):
        si = sc.scene.ray_intersect(ray, active)
        in_water = medium is not None and i == sc.n_interfaces
        if in_water:
            # The last segment is the water path: it ends on the board (or a sphere) or runs on.
            hit = active & si.is_valid()
            emitter = si.emitter(sc.scene, hit)
            hit_emitter = hit & (emitter != None)  # noqa: E711 - drjit pointer comparison
            emitted = dr.select(hit_emitter, emitter.eval(si, hit_emitter)[0], 0.0)
            if lighting is not None:
                emitted = _shade(lighting, medium, sc.scene, si, ray.d, emitted, hit_emitter)
            seg = dr.select(hit, si.t, _WATER_MAX_PATH_MM)
            if scatter:
                direct, scattered = _water_radiance(medium, ray.o, ray.d, seg, emitted)
                L_scatter = dr.select(active, weight * scattered, 0.0)
            else:
                direct = emitted * dr.exp(-medium.c * seg)
            L += dr.select(active, weight * direct, 0.0)
            break
        active &= si.is_valid()
        ray, active, weight, L = _board_or_interface(sc, ctx, si, ray, active, weight, L)
    return L, L_scatter

def _trace_path(sc: _Scene, d, integrator, sampler, o=None):
    import mitsuba as mi

    ray = mi.Ray3f(mi.Point3f(0.0) if o is None else o, d)
    spec, _, _ = integrator.sample(sc.scene, sampler, ray, None, True)
    return spec[0]


def make_medium(cam: CameraSpec, set_name: str, water: WaterSpec | None, lights: tuple[LightSpec, ...],
                lit: bool = False) -> _Medium | None:
    """The water set's medium for ``cam`` (lamps moved from the rig frame to the camera's); None when
    clear or in air, unless ``lit`` (a lit board or background needs the lamps, in clear water too)."""
    if set_name != "water" or (water is None and not lights and not lit):
        return None
    R, t = cam.camera_from_rig
    lamps = [
        (tuple(float(v) for v in R @ np.array(lamp.position_mm) + t), float(lamp.intensity),
         tuple(float(v) for v in R @ np.array(lamp.direction)),
         -1.0 if lamp.beam_deg >= 180.0 else math.cos(math.radians(lamp.beam_deg)))
        for lamp in lights
    ]
    return _Medium(water or WaterSpec(), lamps)


def _band_renderers(cam: CameraSpec, set_name: str, render: RenderSpec, make) -> list | None:
    """[render] dispersion: [(weight, renderer)], one renderer per band made by ``make(band camera,
    render without dispersion)``; None without dispersion. Bands whose ports are the same for this
    set (no port; the air set through a glass-less port) are one render with their weights summed."""
    if not render.dispersion:
        return None
    plain = dataclasses.replace(render, dispersion=False)
    merged: dict = {}
    for _, weight, band_cam in dispersion.band_cameras(cam, render):
        key = optics.port_for_set(band_cam.port, set_name)
        if key in merged:
            merged[key][1] += weight
        else:
            merged[key] = [band_cam, weight]
    return [(weight, make(band_cam, plain)) for band_cam, weight in merged.values()]


def _band_sum(bands: list, render_one) -> np.ndarray:
    """The bands' linear images (each normalised to the white level) weighted by the sensor's response."""
    out = None
    for weight, renderer in bands:
        img = render_one(renderer).astype(np.float64) * weight
        out = img if out is None else out + img
    return out.astype(np.float32)


class Renderer:
    """Renders one camera of one capture set; reuse it across the views of that set.

    ``water``, ``lights``, ``finish`` and ``background`` (the spec's [water], [[lights]], [finish],
    [background]) act on the ``water`` set only: the air set is the in-air step, an evenly lit board
    in a lab. ``seed`` (the scene's) seeds the background texture. With ``render.dispersion`` it
    holds one Renderer per wavelength band (that band's port indices) and sums their images with the
    band weights.
    """

    def __init__(self, cam: CameraSpec, set_name: str, board: BoardSpec, render: RenderSpec,
                 water: WaterSpec | None = None, lights: tuple[LightSpec, ...] = (),
                 finish: FinishSpec | None = None, background: BackgroundSpec | None = None, seed: int = 0):
        self.cam, self.set_name, self.board, self.render_spec = cam, set_name, board, render
        self._bands = _band_renderers(cam, set_name, render, lambda c, r: Renderer(c, set_name, board, r, water, lights,
                                                                                  finish, background, seed))
        if self._bands is not None:
            return
        self.lighting = None
        if set_name == "water" and (finish is not None or background is not None):
            self.lighting = _Lighting(finish, background, seed)
        self.medium = make_medium(cam, set_name, water, lights, lit=self.lighting is not None)
        self.sc = build_scene(cam, set_name, board, render, self.medium, self.lighting)
        self._init_rays()

    @classmethod
    def for_spec(cls, spec, cam: CameraSpec, set_name: str) -> Renderer:
        """The renderer of ``spec``'s camera ``cam`` for one set, with every scene effect of the spec."""
        return cls(cam, set_name, spec.board, spec.render, spec.water, spec.lights, spec.finish, spec.background, spec.seed)

    def _init_rays(self):
        w, h = self.cam.image_size
        v, u = np.mgrid[0:h, 0:w]
        self._centre_dirs = pixel_directions(self.cam, u.ravel().astype(np.float64), v.ravel().astype(np.float64))
        port = optics.port_for_set(self.cam.port, self.set_name)
        self.white = self._white_radiance(port)
        self._depth_mm = (1.0, 1.0)  # nearest and farthest scene depth: bounds the defocus blur

    @property
    def thin_lens(self) -> bool:
        return self.render_spec.aperture_mm > 0

    def _white_radiance(self, port) -> float:
        """Radiance of a white square seen head-on: the image is scaled so this is render.white_level."""
        if port is None:
            return 1.0
        # Transmitted radiance: (1 - F) and Mitsuba's (n_i / n_t)^2 radiance scaling per interface.
        idx = [port.n_air, port.n_glass, port.n_water] if port.t_mm > 0 else [port.n_air, port.n_water]
        value = 1.0
        for n1, n2 in zip(idx[:-1], idx[1:]):
            f0 = ((n1 - n2) / (n1 + n2)) ** 2
            value *= (1 - f0) * (n1 / n2) ** 2
        return value

    def _lens_rays(self, d, lens_uv):
        """Thin lens: the pinhole ray ``d`` fixes the point in focus (at focus_mm along z, in air);
        a ray from pupil point ``lens_uv`` (unit square, mapped to the pupil disk) aims at it."""
        import drjit as dr
        import mitsuba as mi

        r = self.render_spec.aperture_mm / 2
        disk = mi.warp.square_to_uniform_disk_concentric(mi.Point2f(mi.Float(lens_uv[0]), mi.Float(lens_uv[1])))
        o = mi.Point3f(disk.x * r, disk.y * r, 0.0)
        focus = d * (self.render_spec.focus_mm / d.z)
        return o, dr.normalize(focus - o)

    def _trace(self, d, path_tools=None, lens_uv=None, scatter=True):
        """Radiance along rays ``d`` (from the pupil points ``lens_uv`` with a thin lens): the refract
        tracer, or (integrator, sampler) path tracing. ``scatter`` False: the water's direct light
        only (see _trace_refract_thin_lens); the scattered part of the last call is in self._scatter."""
        import drjit as dr
        import mitsuba as mi

        o = None
        if lens_uv is not None and self.thin_lens:
            o, d = self._lens_rays(d, lens_uv)
        if path_tools is not None:
            L = _trace_path(self.sc, d, *path_tools, o=o)
        elif o is None and self.medium is None:
            L = _trace_refract(self.sc, d)  # the clean pinhole tracer, kernel unchanged
        else:
            L, L_scatter = _trace_refract_thin_lens(self.sc, mi.Point3f(0.0) if o is None else o, d, self.medium, scatter,
                                                    self.lighting)
            if scatter and self.medium is not None:
                self._scatter = np.asarray(dr.detach(L_scatter)).astype(np.float64)
                return np.asarray(dr.detach(L)).astype(np.float64) + self._scatter
        return np.asarray(dr.detach(L)).astype(np.float64)

    def _set_depths(self, points_cam: np.ndarray, pad_mm: float = 0.0):
        z = points_cam[:, 2]
        self._depth_mm = (max(1.0, float(z.min()) - pad_mm), float(z.max()) + pad_mm)

    def defocus_radius_px(self) -> int:
        """A bound on the blur circle's radius over the scene's depths (0 without a thin lens).

        Through the port the lens sees the water's objects nearer, at about n_air / n_water of their
        distance (paraxially), so the bound spans that virtual depth to the real one.
        """
        if not self.thin_lens:
            return 0
        port = optics.port_for_set(self.cam.port, self.set_name)
        shrink = 1.0 if port is None else port.n_air / port.n_water
        near, far = self._depth_mm[0] * shrink * 0.9, self._depth_mm[1]
        inv_f = 1.0 / self.render_spec.focus_mm
        worst = max(abs(inv_f - 1.0 / near), abs(inv_f - 1.0 / far))
        diameter = max(self.cam.fx, self.cam.fy) * self.render_spec.aperture_mm * worst
        return math.ceil(diameter / 2 + 1.5)

    def render(self, R: np.ndarray, t: np.ndarray, seed: int = 0) -> np.ndarray:
        """Linear image (h, w) float32, white squares at render.white_level, for camera_from_board (R, t)."""
        if self._bands is not None:
            return _band_sum(self._bands, lambda r: r.render(R, t, seed))
        set_board_pose(self.sc, R, t, self.board)
        x0, x1, y0, y1 = self.board.extent_mm
        outline = np.array([[x0, y0, 0], [x1, y0, 0], [x0, y1, 0], [x1, y1, 0]], dtype=float)
        self._set_depths(outline @ R.T + t)
        w, h = self.cam.image_size
        if self.render_spec.mode == "refract":
            img = self._render_adaptive(seed)
        else:
            img = self._render_path(seed)
        return (img * (self.render_spec.white_level / self.white)).reshape(h, w).astype(np.float32)

    def render_uniform(self, R, t, spp: int, seed: int = 0) -> np.ndarray:
        """Brute force: ``spp`` jittered-stratified samples in every pixel (the benchmark's reference)."""
        if self._bands is not None:
            return _band_sum(self._bands, lambda r: r.render_uniform(R, t, spp, seed))
        set_board_pose(self.sc, R, t, self.board)
        w, h = self.cam.image_size
        side = int(round(math.sqrt(spp)))
        if side * side != spp:
            raise ValueError("render_uniform needs a square spp (16, 64, 256, ...)")
        rng = np.random.default_rng(seed)
        v, u = np.mgrid[0:h, 0:w]
        u, v = u.ravel().astype(np.float64), v.ravel().astype(np.float64)
        acc = np.zeros(w * h)
        for s in range(spp):
            i, j = divmod(s, side)
            ju = (i + rng.uniform(0, 1, u.size)) / side - 0.5
            jv = (j + rng.uniform(0, 1, v.size)) / side - 0.5
            lens = rng.uniform(0, 1, (2, u.size)) if self.thin_lens else None
            acc += self._trace(pixel_directions(self.cam, u + ju, v + jv), lens_uv=lens)
        img = acc / spp
        return (img * (self.render_spec.white_level / self.white)).reshape(h, w).astype(np.float32)

    def _render_adaptive(self, seed: int) -> np.ndarray:
        import cv2

        w, h = self.cam.image_size
        base = self._trace(self._centre_dirs)
        scatter = self._scatter if self.medium is not None else None
        img = base.reshape(h, w).astype(np.float32)
        kernel = np.ones((3, 3), np.uint8)
        # A straight edge crossing a pixel separates the 3x3 neighbourhood's centres (the pixel lies in
        # their convex hull), so a flat neighbourhood means a flat pixel.
        spread = cv2.dilate(img, kernel) - cv2.erode(img, kernel)
        edge_mask = spread > _EDGE_THRESHOLD * self.white
        blur = self.defocus_radius_px()
        if blur:
            # Defocus spreads an edge over the blur circle: every pixel that close to one is mixed.
            edge_mask = cv2.dilate(edge_mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * blur + 1,) * 2)) > 0
        edge = np.flatnonzero(edge_mask.ravel())
        n = self.render_spec.edge_spp
        if edge.size == 0 or n == 1:
            return base
        # A random shift per pixel (Cranley-Patterson) decorrelates the pattern's error between
        # neighbouring pixels, so the detector's smoothing averages it away.
        rng = np.random.default_rng([seed, 0x5EED])
        shift = rng.uniform(0.0, 1.0, (edge.size, 2))
        lens_shift = rng.uniform(0.0, 1.0, (edge.size, 2)) if self.thin_lens else None
        first = min(n, _EDGE_PROBE_SPP)
        probe = self._edge_samples(edge, shift, 0, first, lens_shift)  # (first, E)
        total = probe.sum(axis=0)
        # Pixels whose probe samples all agree lie on one side of the edge: the probe mean is final.
        # Not so under defocus: a few pupil samples can all miss the far side of a blurred edge.
        if self.thin_lens:
            mixed = np.arange(edge.size)
        else:
            mixed = np.flatnonzero(probe.max(axis=0) - probe.min(axis=0) > _EDGE_THRESHOLD * self.white)
        if n > first and mixed.size:
            total[mixed] += self._edge_samples(
                edge[mixed], shift[mixed], first, n, None if lens_shift is None else lens_shift[mixed]
            ).sum(axis=0)
        counts = np.full(edge.size, float(first))
        counts[mixed] = n
        out = base.copy()
        out[edge] = total / counts
        if scatter is not None:
            out[edge] += scatter[edge]
        return out

    def _edge_samples(self, pixels: np.ndarray, shift: np.ndarray, s0: int, s1: int, lens_shift=None) -> np.ndarray:
        """Radiance of R2 samples s0..s1-1 (shifted per pixel) inside ``pixels``: (s1 - s0, len(pixels)).

        With a thin lens the samples are 4-D (pixel position and pupil point): the R4 sequence,
        its own shift per pixel for the pupil's two coordinates.
        """
        import drjit as dr
        import mitsuba as mi

        F64 = dr.float64_array_t(mi.Float)
        U32 = mi.UInt32
        w = self.cam.image_size[0]
        if lens_shift is None:
            g = 1.32471795724474602596
            alphas = (1 / g, 1 / (g * g))
        else:
            g = 1.16730397826141868425  # x^5 = x + 1: Roberts' R_d constant for d = 4
            alphas = tuple(g ** -(i + 1) for i in range(4))
        a1, a2 = alphas[0], alphas[1]
        E = pixels.size
        pu, pv = F64((pixels % w).astype(np.float64)), F64((pixels // w).astype(np.float64))
        su, sv = F64(shift[:, 0]), F64(shift[:, 1])
        per_batch = max(1, _MAX_RAYS // E)
        out = np.empty((s1 - s0, E))
        for b0 in range(s0, s1, per_batch):
            k = min(per_batch, s1 - b0)
            # Sizes and offsets as opaque values: as literals they would make a new kernel per view.
            E_op, b0_op = dr.opaque(U32, E), dr.opaque(U32, b0)
            idx = dr.arange(U32, k * E)
            pix = idx % E_op
            sample = F64(idx // E_op + b0_op)
            xu = 0.5 + sample * a1 + dr.gather(F64, su, pix)
            xv = 0.5 + sample * a2 + dr.gather(F64, sv, pix)
            ou = xu - dr.floor(xu) - 0.5
            ov = xv - dr.floor(xv) - 0.5
            u = dr.gather(F64, pu, pix) + ou
            v = dr.gather(F64, pv, pix) + ov
            lens = None
            if lens_shift is not None:
                lu = 0.5 + sample * alphas[2] + dr.gather(F64, F64(lens_shift[:, 0]), pix)
                lv = 0.5 + sample * alphas[3] + dr.gather(F64, F64(lens_shift[:, 1]), pix)
                lens = (mi.Float(lu - dr.floor(lu)), mi.Float(lv - dr.floor(lv)))
            # Direct light only: the pixel-centre scattered light is added once (see _render_adaptive).
            rays = pixel_directions(self.cam, u, v)
            out[b0 - s0 : b0 - s0 + k] = self._trace(rays, lens_uv=lens, scatter=False).reshape(k, E)
        return out

    def _render_path(self, seed: int) -> np.ndarray:
        import mitsuba as mi

        w, h = self.cam.image_size
        spp = self.render_spec.spp
        per_batch = max(1, _MAX_RAYS // (w * h))
        # Mitsuba's volumetric path tracer where there is water to scatter in; its plain one otherwise.
        kind = "volpath" if self.medium is not None else "path"
        integrator = mi.load_dict({"type": kind, "max_depth": self.render_spec.max_depth})
        rng = np.random.default_rng([seed, 0xA7])
        v, u = np.mgrid[0:h, 0:w]
        u, v = u.ravel().astype(np.float64), v.ravel().astype(np.float64)
        acc = np.zeros(w * h)
        for s0 in range(0, spp, per_batch):
            k = min(per_batch, spp - s0)
            sampler = mi.load_dict({"type": "independent"})
            sampler.seed(int(rng.integers(0, 2**31)), k * w * h)
            jitter = rng.uniform(-0.5, 0.5, (2, k * w * h))
            dirs = pixel_directions(self.cam, np.tile(u, k) + jitter[0], np.tile(v, k) + jitter[1])
            lens = rng.uniform(0, 1, (2, k * w * h)) if self.thin_lens else None
            L = self._trace(dirs, (integrator, sampler), lens_uv=lens)
            acc += L.reshape(k, w * h).sum(axis=0)
        return acc / spp


# --------------------------------------------------------------------------- sphere bar


def _sphere_transform(centre_cam: np.ndarray, radius_mm: float) -> np.ndarray:
    M = np.eye(4) * radius_mm
    M[3, 3] = 1.0
    M[:3, 3] = centre_cam
    return M


class SphereRenderer(Renderer):
    """Renders the ball bar's spheres, under water, for one camera; reuse it across postures.

    Each sphere is a uniform ``area`` emitter (a matte sphere under uniform all-round light looks
    the same) in front of a black background: the outline is a pure silhouette edge, box-filtered
    by the same adaptive supersampling as the board's squares, at the board's white level.
    """

    N_SPHERES = 2

    def __init__(self, cam: CameraSpec, render: RenderSpec, water: WaterSpec | None = None,
                 lights: tuple[LightSpec, ...] = ()):
        import mitsuba as mi

        select_variant()
        self.cam, self.set_name, self.board, self.render_spec = cam, "water", None, render
        self.medium = make_medium(cam, "water", water, lights)
        self._bands = _band_renderers(cam, "water", render, lambda c, r: SphereRenderer(c, r, water, lights))
        if self._bands is not None:
            return
        self.lighting = None  # the spheres stay even emitters
        port = optics.port_for_set(cam.port, "water")
        shapes = {"type": "scene"}
        for i in range(self.N_SPHERES):
            shapes[f"sphere{i}"] = {
                "type": "sphere",
                # Placed far behind the camera until the first posture is set.
                "to_world": mi.ScalarTransform4f(_sphere_transform(np.array([0.0, 0.0, -1e6 * (i + 1)]), 1.0)),
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}},
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            }
        port_shapes, n_interfaces = _port_shapes(cam, port, self.medium if render.mode == "path" else None)
        shapes.update(port_shapes)
        scene = mi.load_dict(shapes)
        params = mi.traverse(scene)
        self._sphere_keys = [f"sphere{i}.to_world" for i in range(self.N_SPHERES)]
        self.sc = _Scene(scene, params, "", n_interfaces)
        self._init_rays()

    def render_spheres(self, centres_cam: np.ndarray, radii_mm: np.ndarray, seed: int = 0) -> np.ndarray:
        """Linear image (h, w) float32, spheres at render.white_level, for sphere centres in this camera's frame."""
        import mitsuba as mi

        if self._bands is not None:
            return _band_sum(self._bands, lambda b: b.render_spheres(centres_cam, radii_mm, seed))
        for key, c, r in zip(self._sphere_keys, np.asarray(centres_cam, float), np.asarray(radii_mm, float)):
            self.sc.params[key] = mi.Transform4f(_sphere_transform(c, float(r)))
        self.sc.params.update()
        centres = np.asarray(centres_cam, float)
        self._set_depths(centres, float(np.max(radii_mm)))
        w, h = self.cam.image_size
        img = self._render_adaptive(seed) if self.render_spec.mode == "refract" else self._render_path(seed)
        return (img * (self.render_spec.white_level / self.white)).reshape(h, w).astype(np.float32)


# --------------------------------------------------------------------------- sensor effects


@functools.lru_cache(maxsize=2)
def vignetting_profile(shape: tuple[int, int], strength: float) -> np.ndarray:
    """Relative illumination 1 - strength (r / r_corner)^2 about the image centre: the even
    polynomial vignetting model's first term (Goldman 2010, IEEE TPAMI 32(12)), ``strength`` lost at the corners.

    Remembered (read-only) for the last two image sizes: a capture's images share it, and building
    it anew cost 0.1-0.2 s a 3-megapixel image, a third of the tank sensor's time.
    """
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    r2 = ((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    profile = 1.0 - strength * r2
    profile.setflags(write=False)
    return profile


def apply_sensor(img: np.ndarray, render: RenderSpec, rng: np.random.Generator) -> np.ndarray:
    """An EMVA 1288-style camera on the linear image; returns stored values in [0, 1].

    In order: vignetting and PSF blur (optics), exposure; photo-electrons (full_well_e / gain per
    full scale) plus dark signal, with shot noise (Poisson) and read noise (Gaussian) when render.noise;
    saturation at the full well; gain to digital numbers, i.e. quantisation to bit_depth (the system
    gain K = gain (2^bit_depth - 1) / full_well_e DN per electron); then the output encoding (gamma) and
    a JPEG round trip. Every step is skipped at its off value, so old specs give the same bits.
    """
    import cv2

    out = img.astype(np.float64)
    if render.vignetting > 0:
        out = out * vignetting_profile(out.shape, render.vignetting)
    if render.psf_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), render.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if render.exposure != 1.0:
        out = out * render.exposure
    # Electrons per full scale: the gain amplifies, so fewer electrons fill the digital range.
    full_scale_e = render.full_well_e / render.gain if render.gain != 1.0 else render.full_well_e
    if render.noise:
        mean_e = np.clip(out, 0, None) * full_scale_e
        if render.dark_signal_e > 0:
            mean_e = mean_e + render.dark_signal_e
        electrons = rng.poisson(mean_e).astype(np.float64)
        if render.read_noise_e > 0:
            electrons += rng.normal(0.0, render.read_noise_e, out.shape)
        out = electrons / full_scale_e
    elif render.dark_signal_e > 0:
        out = out + render.dark_signal_e / full_scale_e
    levels = (1 << render.bit_depth) - 1
    out = np.clip(out, 0.0, 1.0)
    if render.gamma != 1.0:
        out = out ** (1.0 / render.gamma)
    out = np.round(out * levels) / levels
    if render.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", np.round(out * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, render.jpeg_quality])
        if not ok:
            raise RenderError(f"render.jpeg_quality = {render.jpeg_quality}: OpenCV could not encode the JPEG")
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float64) / 255.0
    return out
