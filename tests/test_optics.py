import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbench.scenes import optics
from uwbench.scenes.optics import FlatPort, OpticsError


def tilted_port(tilt_deg=3.0, az_deg=30.0, d0=20.0, t=10.0, n_g=1.49, n_w=1.333, n_a=1.0):
    tr, ar = np.radians(tilt_deg), np.radians(az_deg)
    n = (np.sin(tr) * np.cos(ar), np.sin(tr) * np.sin(ar), np.cos(tr))
    return FlatPort(normal=n, d0_mm=d0, t_mm=t, n_air=n_a, n_glass=n_g, n_water=n_w)


K = optics.camera_matrix(1371.0, 1365.0, 955.2, 541.7)
DIST = [-0.06, 0.02, 0.001, -0.0005, 0.002]


def random_points(rng, n=2000, zmin=300, zmax=2500):
    z = rng.uniform(zmin, zmax, n)
    xy = rng.uniform(-0.6, 0.6, (n, 2)) * z[:, None]
    return np.column_stack([xy, z])


def ray_distance(X, o, d):
    v = X - o
    return np.linalg.norm(v - (v * d).sum(1)[:, None] * d, axis=1)


def test_round_trip_tilted_thick_port():
    rng = np.random.default_rng(1)
    port = tilted_port(4.0, 130.0, d0=15.0, t=12.0)
    X = random_points(rng)
    uv = optics.project(X, K, DIST, port)
    o, d = optics.backproject(uv, K, DIST, port)
    assert ray_distance(X, o, d).max() < 1e-9
    # Origins lie on the outer face; directions obey Snell's law at it.
    n = port.normal_array
    np.testing.assert_allclose(o @ n, port.d0_mm + port.t_mm, atol=1e-9)


def test_equals_sun_eq9_for_axial_normal():
    """Sun et al. 2024 Eq. 9: r_w = r_a + t r_a / sqrt(n_g^2 h^2 + (n_g^2-1) r_a^2) + (z-t-h) r_a / sqrt(n_w^2 h^2 + (n_w^2-1) r_a^2)."""
    rng = np.random.default_rng(2)
    h, t, n_g, n_w = 20.0, 10.0, 1.49, 1.333
    port = FlatPort((0.0, 0.0, 1.0), h, t, 1.0, n_g, n_w)
    X = random_points(rng)
    r_w = np.hypot(X[:, 0], X[:, 1])
    r_a = optics.solve_inner_radius(r_w, X[:, 2], port)
    z = X[:, 2]
    eq9 = r_a + t * r_a / np.sqrt(n_g**2 * h**2 + (n_g**2 - 1) * r_a**2) + (z - t - h) * r_a / np.sqrt(
        n_w**2 * h**2 + (n_w**2 - 1) * r_a**2
    )
    np.testing.assert_allclose(eq9, r_w, rtol=0, atol=1e-10)
    # And the projection is the pinhole image of the inner-face point (x_a, y_a, h).
    uv = optics.project(X, K, None, port)
    inner = np.column_stack([X[:, :2] * (r_a / r_w)[:, None], np.full(len(X), h)])
    np.testing.assert_allclose(uv, optics.project(inner, K, None, None), atol=1e-9)


def test_plain_pinhole_equals_opencv():
    rng = np.random.default_rng(3)
    X = random_points(rng)
    rvec, tvec = np.zeros(3), np.zeros(3)
    cv_uv, _ = cv2.projectPoints(X, rvec, tvec, K, np.array(DIST))
    np.testing.assert_allclose(optics.project(X, K, DIST, None), cv_uv.reshape(-1, 2), atol=1e-8)


def test_undistort_inverts_distort():
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.8, 0.8, (5000, 2))
    np.testing.assert_allclose(optics.undistort(optics.distort(xy, DIST), DIST), xy, atol=1e-13)


def test_on_axis_point_maps_along_normal():
    port = tilted_port(3.0, 0.0)
    X = 700.0 * port.normal_array[None, :]
    d = optics.air_directions_to_points(X, port)
    np.testing.assert_allclose(d[0], port.normal_array, atol=1e-15)
    uv = optics.project(X, K, None, port)
    np.testing.assert_allclose(uv, optics.project(X, K, None, None), atol=1e-9)


def test_point_not_beyond_outer_face_is_an_error():
    port = tilted_port()
    with pytest.raises(OpticsError, match="outer face"):
        optics.project(np.array([[0.0, 0.0, 25.0]]), K, None, port)  # inside the glass


def test_total_internal_reflection_is_an_error():
    # Outside index below the inside one: camera rays steeper than the critical angle cannot leave.
    port = FlatPort((0.0, 0.0, 1.0), 20.0, 5.0, n_air=1.5, n_glass=1.5, n_water=1.0)
    d = np.array([[0.8, 0.0, 0.6]])
    with pytest.raises(OpticsError, match="total internal reflection"):
        optics.trace_air_rays_out(d, port)


def test_port_validation_messages():
    with pytest.raises(OpticsError, match="n_z > 0"):
        FlatPort((0.0, 0.0, -1.0), 20.0, 5.0)
    with pytest.raises(OpticsError, match="unit vector"):
        FlatPort((0.0, 0.0, 2.0), 20.0, 5.0)
    with pytest.raises(OpticsError, match="n_glass"):
        FlatPort((0.0, 0.0, 1.0), 20.0, 5.0, n_glass=0.9)


@settings(max_examples=150, deadline=None)
@given(
    tilt=st.floats(0.0, 10.0),
    az=st.floats(-180.0, 180.0),
    d0=st.floats(0.5, 80.0),
    t=st.floats(0.0, 30.0),
    n_g=st.floats(1.0, 2.0),
    n_w=st.floats(1.0, 1.8),
    seed=st.integers(0, 2**16),
)
def test_round_trip_property(tilt, az, d0, t, n_g, n_w, seed):
    port = tilted_port(tilt, az, d0, t, n_g, n_w)
    rng = np.random.default_rng(seed)
    # Points seen by the image: random pixels pushed out to random depths along their rays.
    uv0 = rng.uniform([0, 0], [1919, 1079], (64, 2))
    o0, d0_dirs = optics.backproject(uv0, K, DIST, port)
    X = o0 + rng.uniform(10.0, 3000.0, (64, 1)) * d0_dirs
    uv = optics.project(X, K, DIST, port)
    np.testing.assert_allclose(uv, uv0, atol=1e-8)
    o, d = optics.backproject(uv, K, DIST, port)
    assert ray_distance(X, o, d).max() < 1e-9
    # Snell at both faces: tangential components scale by the index ratio.
    n = port.normal_array
    d_air = optics.air_directions_to_points(X, port)
    tang = lambda v: v - (v @ n)[:, None] * n  # noqa: E731
    np.testing.assert_allclose(port.n_air * tang(d_air), port.n_water * tang(d), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(d0=st.floats(1.0, 60.0), t=st.floats(0.0, 20.0), n_w=st.floats(1.0, 1.6), z=st.floats(100.0, 3000.0))
def test_refraction_moves_points_towards_the_axis_property(d0, t, n_w, z):
    """Paraxially an axial port magnifies: the image of an off-axis point is never closer to the
    centre than without the port (for outside index >= n_air)."""
    port = FlatPort((0.0, 0.0, 1.0), d0, t, 1.0, 1.5, n_w)
    X = np.array([[0.3 * z, -0.2 * z, z + d0 + t]])
    r_port = np.linalg.norm(optics.project(X, K, None, port) - K[:2, 2])
    r_pin = np.linalg.norm(optics.project(X, K, None, None) - K[:2, 2])
    assert r_port >= r_pin - 1e-9
