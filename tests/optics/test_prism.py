"""Ray optics against analytic values: Sellmeier, Snell, Fresnel, Eqs. (1)-(2), the 3-D trace."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prismdepth.optics.prism import (
    RAY_BLOCKED,
    RAY_END_FACE,
    RAY_OK,
    RAY_TIR,
    PinholeCamera,
    Prism,
    PrismPose,
    critical_angle_deg,
    fresnel_transmittance,
    prism_angles_2d,
    refract,
    refractive_index,
    trace_fast,
)


def test_sellmeier_matches_schott_datasheet():
    # N-BK7 catalogue values: n_d, n_F, n_C and the Abbe number.
    n_d, n_f, n_c = refractive_index([587.56, 486.13, 656.27])
    assert n_d == pytest.approx(1.51680, abs=2e-5)
    assert n_f == pytest.approx(1.52238, abs=2e-5)
    assert n_c == pytest.approx(1.51432, abs=2e-5)
    assert (n_d - 1) / (n_f - n_c) == pytest.approx(64.17, abs=0.05)


def test_unknown_material_is_refused():
    with pytest.raises(ValueError, match="unknown prism material 'flint'.*N-BK7"):
        refractive_index(550.0, "flint")


def test_critical_angle():
    # The paper's figure: sin^-1(1/1.5) = 41.8 degrees; N-BK7 at n_d gives 41.245.
    assert critical_angle_deg(1.5) == pytest.approx(41.8103, abs=1e-4)
    assert critical_angle_deg(1.5168) == pytest.approx(41.2452, abs=1e-4)


def test_eq1_eq2_hand_computed():
    # alpha = 45 deg, n = 1.5, theta_i1 = 30 deg, worked by hand:
    # theta_r1 = asin(0.5 / 1.5) = 19.4712, theta_i2 = 45 - 19.4712 = 25.5288,
    # theta_r2 = asin(1.5 sin 25.5288) = 40.2742, delta = 30 + 40.2742 - 45 = 25.2742.
    a = prism_angles_2d(math.radians(30.0), math.radians(45.0), 1.5)
    assert math.degrees(a.theta_r1) == pytest.approx(19.4712, abs=1e-4)
    assert math.degrees(a.theta_i2) == pytest.approx(25.5288, abs=1e-4)
    assert math.degrees(a.theta_r2) == pytest.approx(40.2742, abs=1e-4)
    assert math.degrees(a.deviation) == pytest.approx(25.2742, abs=1e-4)
    # Eq. (1) holds by construction for any angle.
    assert a.theta_r1 + a.theta_i2 == pytest.approx(math.radians(45.0))


def test_grazing_exit_and_tir_band():
    # Grazing exit: theta_i2 = theta_c = 41.8103, so theta_r1 = 3.1897 (the paper's
    # "narrow angular field of 3.2 degrees"), theta_i1 = asin(1.5 sin 3.1897) = 4.7876
    # and delta = 4.7876 + 90 - 45 = 49.7876.
    theta_i1 = math.asin(1.5 * math.sin(math.radians(45.0) - math.asin(1 / 1.5)))
    assert math.degrees(theta_i1) == pytest.approx(4.7876, abs=1e-4)
    a = prism_angles_2d(theta_i1, math.radians(45.0), 1.5)
    assert math.degrees(a.theta_r2) == pytest.approx(90.0, abs=1e-4)
    assert math.degrees(a.deviation) == pytest.approx(49.7876, abs=1e-4)
    # Just inside the band the ray is totally internally reflected.
    inside = prism_angles_2d(theta_i1 - 1e-3, math.radians(45.0), 1.5)
    assert np.isnan(inside.theta_r2) and np.isnan(inside.deviation)


def test_fresnel_normal_incidence_and_reciprocity():
    assert float(fresnel_transmittance(1.0, 1.0, 1.5)) == pytest.approx(0.96)
    theta = math.radians(35.0)
    theta_t = math.asin(math.sin(theta) / 1.5)
    forward = float(fresnel_transmittance(math.cos(theta), 1.0, 1.5))
    backward = float(fresnel_transmittance(math.cos(theta_t), 1.5, 1.0))
    assert forward == pytest.approx(backward, abs=1e-12)
    assert float(fresnel_transmittance(math.cos(math.radians(60)), 1.5, 1.0)) == 0.0  # TIR


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 89.0), st.floats(0.0, 360.0), st.floats(1.0, 1.9), st.floats(1.0, 1.9))
def test_refract_obeys_snell(theta_deg, phi_deg, n1, n2):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    d = np.array([[math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]])
    normal = np.array([0.0, 0.0, -1.0])
    out, tir = refract(d, normal, n1 / n2)
    assert np.linalg.norm(out[0]) == pytest.approx(1.0, abs=1e-12)
    sin_t = math.hypot(out[0, 0], out[0, 1])
    if tir[0]:
        assert n1 * math.sin(t) > n2 * (1 - 1e-12)
        assert out[0, 2] < 0  # reflected
    else:
        assert n1 * math.sin(t) == pytest.approx(n2 * sin_t, abs=1e-9)
        # The refracted ray stays in the plane of incidence.
        assert abs(d[0, 0] * out[0, 1] - d[0, 1] * out[0, 0]) < 1e-9


def _principal_ray(theta_deg: float) -> np.ndarray:
    t = math.radians(theta_deg)
    return np.array([[math.sin(t), 0.0, math.cos(t)]])


@pytest.mark.parametrize("theta_deg", [6.0, 12.0, 20.0, 28.0])
def test_3d_trace_matches_eq2_in_principal_section(theta_deg):
    # A ray in the principal section of an ideally placed prism: the 3-D trace
    # must deviate it by Eq. (2), towards the apex (so the right half looks left).
    prism = Prism(pose=PrismPose(gap_mm=3.0))
    n = float(prism.index(550.0))
    tr = prism.trace(np.zeros(3), _principal_ray(theta_deg), 550.0)
    assert tr.status[0] == RAY_OK and tr.face[0] == 1
    a = prism_angles_2d(math.radians(theta_deg), math.radians(45.0), n)
    exit_angle = math.atan2(tr.direction[0, 0], tr.direction[0, 2])
    assert exit_angle == pytest.approx(math.radians(theta_deg) - float(a.deviation), abs=1e-12)


def test_axis_ray_is_totally_internally_reflected():
    tr = Prism().trace(np.zeros(3), np.array([[0.0, 0.0, 1.0], [0.02, 0.0, 0.9998]]), 550.0)
    assert list(tr.status) == [RAY_TIR, RAY_TIR]
    assert np.all(np.isnan(tr.direction))


def test_rays_outside_the_prism_see_the_mount():
    # A small prism far from the lens cannot cover a 30 degree ray.
    prism = Prism(leg_mm=5.0, pose=PrismPose(gap_mm=20.0))
    tr = prism.trace(np.zeros(3), _principal_ray(30.0), 550.0)
    assert tr.status[0] == RAY_BLOCKED


def test_steep_rays_leave_through_the_ground_end_faces():
    prism = Prism(length_mm=3.0, pose=PrismPose(gap_mm=1.0))
    d = np.array([[0.3, 0.6, 1.0]])
    tr = prism.trace(np.zeros(3), d / np.linalg.norm(d), 550.0)
    assert tr.status[0] == RAY_END_FACE


def _reverse_through_prism(prism: Prism, p_exit, d_exit, n):
    """Send the exit ray back (reversed) through the leg face and the base: a
    second, independent implementation of the path, with plane geometry written
    out for the ideal pose."""
    a = math.radians(prism.angle_deg)
    leg_n = np.array([math.sin(a), 0.0, math.cos(a)])  # right leg, outward
    d = -d_exit[None, :]
    d_in, tir = refract(d, leg_n, 1.0 / n)
    assert not tir[0]
    # Travel to the base plane z = gap.
    s = (prism.pose.gap_mm - p_exit[2]) / d_in[0, 2]
    p_base = p_exit + s * d_in[0]
    d_out, tir = refract(d_in, np.array([0.0, 0.0, 1.0]), n)
    assert not tir[0]
    return p_base, d_out[0]


@pytest.mark.parametrize("theta_deg", [8.0, 15.0, 25.0])
def test_reverse_trace_returns_to_the_pinhole(theta_deg):
    prism = Prism(pose=PrismPose(gap_mm=4.0))
    d = _principal_ray(theta_deg) + np.array([[0.0, 0.05, 0.0]])  # a little out of the section
    d /= np.linalg.norm(d)
    tr = prism.trace(np.zeros(3), d, 600.0)
    assert tr.status[0] == RAY_OK
    p_base, d_back = _reverse_through_prism(prism, tr.origin_mm[0], tr.direction[0], float(prism.index(600.0)))
    # The reversed ray leaves the base along the original camera ray, back through the origin.
    closest = p_base - np.dot(p_base, d_back) * d_back
    assert np.linalg.norm(closest) < 1e-9
    assert np.allclose(d_back, -d[0], atol=1e-12)


@pytest.mark.parametrize("pose", [
    PrismPose(),
    PrismPose(gap_mm=2.0, apex_offset_mm=0.4, roll_deg=1.5, yaw_deg=-2.0, pitch_deg=0.7),
    PrismPose(gap_mm=12.0, apex_offset_mm=-1.0, roll_deg=-3.0, yaw_deg=4.0),
])
def test_compiled_trace_matches_numpy_twin(pose, rng):
    prism = Prism(leg_mm=12.0, length_mm=10.0, pose=pose)
    d = rng.normal(size=(20000, 3)) * np.array([0.5, 0.5, 0.0]) + np.array([0.0, 0.0, 1.0])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lam = rng.uniform(440.0, 660.0, size=d.shape[0])
    ref = prism.trace(np.zeros(3), d, lam)
    fast = trace_fast(prism, d, lam)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.face, ref.face)
    ok = ref.status == RAY_OK
    assert ok.sum() > 1000 and (~ok).sum() > 100  # both kinds of ray exercised
    np.testing.assert_allclose(fast.origin_mm[ok], ref.origin_mm[ok], atol=1e-10)
    np.testing.assert_allclose(fast.direction[ok], ref.direction[ok], atol=1e-12)
    np.testing.assert_allclose(fast.throughput, ref.throughput, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-800.0, 800.0), st.floats(-600.0, 600.0))
def test_pixel_ray_round_trip_with_distortion(u_off, v_off):
    cam = PinholeCamera(1640, 1232, 1357.0, 1357.0, 819.5, 615.5, 0.02, -0.03, 0.001)
    u, v = 819.5 + u_off, 615.5 + v_off
    d = cam.pixel_to_ray(u, v)
    assert np.linalg.norm(d) == pytest.approx(1.0)
    u2, v2 = cam.ray_to_pixel(d)
    assert float(u2[0]) == pytest.approx(u, abs=1e-6)
    assert float(v2[0]) == pytest.approx(v, abs=1e-6)
