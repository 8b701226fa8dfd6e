"""Rays and the refract-mode tracer: exact pixel directions, transmitted lobes through the port, the
water's attenuation, veil and lamp backscatter, lit surfaces' shading; and path mode's hand-off.

Continuation rays start a small step along their own direction, not along the surface normal as
``spawn_ray`` does: a step along the ray keeps it on the same line, so it cannot bias the corners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from uwbench.scenes.spec_model import WaterSpec

if TYPE_CHECKING:
    from uwbench.scenes.render_scene import _Lighting, _Scene
    from uwbench.scenes.spec_model import CameraSpec, FinishSpec, LightSpec


_CONTINUE_MM = 1e-3  # step along the ray past an interface (scene in mm; faces >= 1e-3 mm apart)
_BACKSCATTER_STEPS = 12  # quadrature nodes per ray (measured: within 0.002 of full scale of 64 nodes, half an 8-bit step)
_WATER_MAX_PATH_MM = 10_000.0  # rays that miss everything: the water beyond 10 m adds < 1e-4 of white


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
    """Radiance leaving lit surfaces towards the camera, at refract-mode hits (board or background, or the
    ball bar's matte spheres: ``lighting.matte_emitters``).

    ``albedo`` is the emitter's texture value at the hit. Each lamp adds albedo / pi x its irradiance
    (inverse square, the cosine at the surface, the spot cone, exp(-c r) over the lamp's leg through
    the water); the laminate adds its GGX glare; ``ambient`` adds albedo x ambient. The background
    sees a lamp only where the board does not shadow it (a shadow ray); a plane board cannot shadow
    itself from lamps on its lit side. An emitter board keeps its radiance unshaded. Matte spheres are
    albedo / pi x irradiance, shadowed (a shadow ray) where the other sphere hides a lamp.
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
    shadowed = on_bg | (hit if lighting.matte_emitters else mi.Bool(False))
    for lamp in medium.lamps_cam:
        E, r, travel = _lamp_irradiance(lamp, si.p)
        wi = -travel
        cos_i = dr.maximum(dr.dot(n, wi), 0.0)
        E_n = E * cos_i * dr.exp(-medium.c * r)
        if lighting.background_ptr is not None or lighting.matte_emitters:
            shadow = scene.ray_test(si.spawn_ray_to(mi.Point3f(*lamp[0])), shadowed)
            E_n = dr.select(shadowed & shadow, 0.0, E_n)
        irr += E_n
        if f is not None and f.kind == "glossy":
            glare += dr.select(on_board & (cos_i > 0) & (cos_o > 0), _ggx_coat(f, n, wi, wo, cos_i, cos_o) * E_n, 0.0)
    lit = albedo * irr / math.pi
    if lighting.matte_emitters:
        return dr.select(hit, lit, 0.0)
    board_lit = lit * (1.0 if f is None else f.albedo) + glare
    out = dr.select(on_bg, lit, dr.select(on_board, board_lit if f is not None else albedo, albedo))
    return dr.select(hit, out, 0.0)
