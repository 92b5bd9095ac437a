"""Geometric optics: closed forms and table of numerics.md C.2, GO vs Debye ray by ray (C.4)."""

import numpy as np
import pytest

from ipicl.scattering import debye_coefficients, debye_S1S2, fringe_separation, geometric
from ipicl.scattering.geometric import fresnel_coefficients, go_amplitudes, ray_families, trace_rays
from ipicl.scattering.mie import amplitude_sums

DROPLET = 1.333
BUBBLE = 1 / 1.333
THETA_C = 2 * np.arccos(BUBBLE)  # 82.787 deg: bubble critical angle = droplet p = 1 limit


def _w(m, deg, p, q=None):
    rays = trace_rays(m, np.radians(deg), (p,))
    rows = [i for i, f in enumerate(rays.families) if q is None or f.q == q]
    return [rays.w[i, 0] for i in rows if rays.exists[i, 0]]


def _p1_closed_form(m, theta):
    return m * np.sin(theta / 2) / np.sqrt(m * m - 2 * m * np.cos(theta / 2) + 1)


@pytest.mark.parametrize("m", [DROPLET, BUBBLE, 1.5, 0.6])
def test_reflection_glare_point_is_cos_half_theta(m):
    theta = np.linspace(0.0, np.pi, 37)
    rays = trace_rays(m, theta, (0,))
    assert rays.exists.all()
    assert np.allclose(rays.w[0], np.cos(theta / 2), atol=1e-14)


@pytest.mark.parametrize("deg", [5.0, 30.0, 45.0, 60.0, 70.0, 80.0, 82.0])
def test_refraction_glare_point_closed_forms(deg):
    theta = np.radians(deg)
    assert np.allclose(_w(DROPLET, deg, 1), [-_p1_closed_form(DROPLET, theta)], atol=1e-10)
    assert np.allclose(_w(BUBBLE, deg, 1), [+_p1_closed_form(BUBBLE, theta)], atol=1e-10)


@pytest.mark.parametrize("m", [DROPLET, BUBBLE])
def test_refraction_vanishes_above_82_79_deg(m):
    assert abs(np.degrees(THETA_C) - 82.787) < 1e-3
    below = trace_rays(m, np.array([THETA_C - 1e-4]), (1,))
    above = trace_rays(m, np.linspace(THETA_C + 1e-4, np.pi - 1e-3, 50), (1,))
    assert below.exists.any()
    assert not above.exists.any()


def test_bubble_glare_points_merge_at_critical_angle():
    w0 = _w(BUBBLE, np.degrees(THETA_C), 0)[0]
    w1 = _w(BUBBLE, np.degrees(THETA_C), 1)[0]
    assert abs(w0 - BUBBLE) < 1e-9 and abs(w1 - BUBBLE) < 1e-6


# numerics.md C.2 table: theta, droplet w1, bubble w1, bubble p = 2 (q = +1), (q = -1).
C2_TABLE = [
    (30, -0.7681, 0.5762, 0.7274, -0.6291),
    (45, -0.9106, 0.6831, 0.7390, -0.5897),
    (60, -0.9742, 0.7308, 0.7463, -0.5440),
    (70, -0.9928, 0.7448, 0.7490, -0.5100),
    (80, -0.9997, 0.7500, 0.7501, -0.4734),
    (90, None, None, None, -0.4342),
    (120, None, None, None, -0.3029),
]


@pytest.mark.parametrize("deg, dw1, bw1, bw2p, bw2m", C2_TABLE)
def test_numerics_glare_point_table(deg, dw1, bw1, bw2p, bw2m):
    for got, ref in ((_w(DROPLET, deg, 1), dw1), (_w(BUBBLE, deg, 1), bw1),
                     (_w(BUBBLE, deg, 2, q=1), bw2p), (_w(BUBBLE, deg, 2, q=-1), bw2m)):
        if ref is None:
            assert got == []
        else:
            assert len(got) == 1 and abs(got[0] - ref) < 6e-5


@pytest.mark.parametrize("deg, dw", [(30, 1.7341), (45, 1.8345), (60, 1.8402), (70, 1.8120), (80, 1.7657)])
def test_droplet_fringe_separation(deg, dw):
    assert abs(fringe_separation(DROPLET, np.radians(deg)) - dw) < 6e-5


def test_fringe_separation_vectorised_and_bubbles_need_p2():
    theta = np.radians([30.0, 60.0, 99.0])
    sep01 = fringe_separation(BUBBLE, theta, orders=(0, 1))
    sep012 = fringe_separation(BUBBLE, theta)
    assert sep01.shape == (3,)
    assert abs(sep01[0] - 0.3897) < 6e-5
    assert sep01[2] == 0.0  # only the reflection exists at 99 deg without p = 2
    # With p = 2 the dominant separation is p0 - p2(q = -1): 0.8660 + 0.5440 at 60 deg.
    assert abs(sep012[1] - 1.4100) < 1e-4
    assert abs(sep012[2] - (np.cos(np.radians(49.5)) - _w(BUBBLE, 99.0, 2, q=-1)[0])) < 1e-12
    assert sep012[2] > 1.0


def test_droplet_rainbow_and_dark_band():
    cos_tau = np.sqrt((4 - DROPLET**2) / 3)  # d theta'/d tau = 0 for p = 2
    rainbow = np.degrees(4 * np.arccos(cos_tau / DROPLET) - 2 * np.arccos(cos_tau))
    assert abs(rainbow - 137.92) < 0.01
    assert _w(DROPLET, rainbow - 0.01, 2) == []
    assert len(_w(DROPLET, rainbow + 0.01, 2)) == 2
    assert _w(DROPLET, 120.0, 2) == []
    assert len(_w(DROPLET, 145.0, 2)) == 2


def test_families_are_unique_at_poles():
    for m in (DROPLET, BUBBLE):
        rays = trace_rays(m, np.array([0.0, np.pi]), (0, 1, 2, 3))
        for col in range(2):
            taus = [(f.p, round(rays.tau[i, col], 9)) for i, f in enumerate(rays.families) if rays.exists[i, col]]
            assert len(taus) == len(set(taus))


def test_fresnel_total_reflection_branch():
    tau = np.radians(np.linspace(0.0, 40.0, 9))  # cos tau > m: totally reflected for the bubble
    rp, rl = fresnel_coefficients(BUBBLE, tau)
    assert np.allclose(np.abs(rp), 1.0) and np.allclose(np.abs(rl), 1.0)
    root = np.sqrt(np.cos(tau) ** 2 - BUBBLE**2)
    assert np.allclose(rp, (np.sin(tau) - 1j * root) / (np.sin(tau) + 1j * root))


@pytest.mark.parametrize("m, brewster_deg", [(DROPLET, 73.75), (BUBBLE, 106.25)])
def test_brewster_angle_of_reflection(m, brewster_deg):
    _, rl = fresnel_coefficients(m, np.radians(brewster_deg) / 2)
    _, rl_off = fresnel_coefficients(m, np.radians(brewster_deg + 10.0) / 2)
    assert abs(rl) < 2e-4 and abs(rl_off) > 0.02


@pytest.mark.parametrize("m", [DROPLET, BUBBLE])
def test_phase_gradient_is_minus_x_w(m):
    # Emitters at w d/2 along e_theta reproduce the angular phase of every ray.
    x, h = 3000.0, 1e-6
    theta0 = np.radians(47.0)
    rays = trace_rays(m, np.array([theta0 - h, theta0 + h]), (0, 1, 2))
    s = go_amplitudes(m, x, rays)
    ok = rays.exists.all(axis=1)
    # Totally reflected rays are excluded: arg r_TIR varies with the angle (Goos-Haenchen shift).
    if m < 1:
        ok &= rays.p > 0
    slope = np.angle(s[ok, 1] / s[ok, 0]) / (2 * h)
    centre = trace_rays(m, np.array([theta0]), (0, 1, 2))
    assert ok.sum() >= 2
    assert np.allclose(slope, -x * centre.w[ok, 0], rtol=1e-6)


@pytest.mark.parametrize("m", [DROPLET, BUBBLE])
@pytest.mark.parametrize("deg", [30.0, 45.0, 60.0])
def test_go_matches_debye_single_refraction_ray(m, deg):
    # numerics.md C.4: p = 1 ray, x = 5000: |ratio| 1.000, phase error <= 0.005 pi/2 (droplet);
    # tolerances with margin for the bubble, whose p = 1 ray is closer to its edge of existence.
    x = 5000.0
    theta = np.radians([deg])
    rays = trace_rays(m, theta, (1,))
    d1, d2 = debye_S1S2(m, x, theta, 1)
    for got, pol in ((d1, "perpendicular"), (d2, "parallel")):
        ratio = got[0] / go_amplitudes(m, x, rays, pol).sum()
        assert abs(abs(ratio) - 1.0) < 0.025
        assert abs(np.angle(ratio)) < 0.02 * np.pi / 2


@pytest.mark.parametrize("deg", [30.0, 45.0])
def test_go_matches_debye_bubble_p2_pair_ray_by_ray(deg):
    # The two p = 2 rays of a bubble isolated by Hann windows in n around n = x |w| (C.4).  At
    # 60 deg and above the q = +1 ray (w -> m) enters the critical-angle zone where GO fails.
    m, x = BUBBLE, 5000.0
    theta = np.radians([deg])
    rays = trace_rays(m, theta, (2,))
    a, b, _, _ = debye_coefficients(m, x, 2)
    n = np.arange(1, a.shape[1] + 1)
    checked = 0
    for i in np.flatnonzero(rays.exists[:, 0]):
        centre = x * abs(rays.w[i, 0]) - 0.5
        win = np.where(np.abs(n - centre) < 150, np.cos(0.5 * np.pi * (n - centre) / 150) ** 2, 0.0)
        s1, _ = amplitude_sums(a[2] * win, b[2] * win, theta)
        one = trace_rays(m, theta, (2,))
        go = go_amplitudes(m, x, one)[i, 0]
        ratio = s1[0] / go
        assert 0.93 < abs(ratio) < 1.07
        assert abs(np.angle(ratio)) < 0.12 * np.pi / 2
        checked += 1
    assert checked == 2


def test_go_amplitudes_finite_everywhere():
    theta = np.linspace(0.0, np.pi, 721)
    for m in (DROPLET, BUBBLE, 1.9, 0.55):
        rays = trace_rays(m, theta, (0, 1, 2, 3))
        for pol in ("perpendicular", "parallel"):
            s = go_amplitudes(m, 1000.0, rays, pol)
            assert np.all(np.isfinite(s))


def test_ray_families_listing():
    fams = ray_families(DROPLET, (2,))
    assert {(f.k, f.q, f.s) for f in fams if f.theta_range[1] > f.theta_range[0]} == {(0, -1, 1), (0, -1, -1)}
    with pytest.raises(ValueError, match="orders"):
        ray_families(DROPLET, (-1,))
    with pytest.raises(ValueError, match="m must be"):
        fringe_separation(1.0, 0.5)


@pytest.mark.parametrize("m", [1 / 1.333, 1.333, 1.5])
def test_single_angle_fast_path_equals_the_vector_path(m):
    """One angle is traced with plain floats (the optimiser's case); it must equal the array path."""
    theta = np.r_[0.0, np.linspace(1e-6, np.pi - 1e-6, 97), np.pi, np.radians([82.79, 60.0, 137.5])]
    orders = (0, 1, 2, 3)
    vec = geometric._trace_rays_array(m, theta, orders)
    for j, th in enumerate(theta):
        one = geometric._trace_rays(m, np.array([th]), orders)
        assert np.array_equal(one.exists[:, 0], vec.exists[:, j])
        for name in ("tau", "tau_prime", "w", "dtheta_dtau", "divergence"):
            a, b = getattr(one, name)[:, 0], getattr(vec, name)[:, j]
            assert np.allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True), (name, th)
    # a small batch (an optimiser's finite differences) is traced one angle at a time
    for j in range(0, theta.size, geometric._SCALAR_ANGLES):
        part = theta[j:j + geometric._SCALAR_ANGLES]
        few, ref = geometric._trace_rays(m, part, orders), geometric._trace_rays_array(m, part, orders)
        assert np.array_equal(few.exists, ref.exists) and np.array_equal(few.theta, part)
        for name in ("tau", "tau_prime", "w", "dtheta_dtau", "divergence"):
            assert np.allclose(getattr(few, name), getattr(ref, name), rtol=1e-12, atol=1e-12), (name, j)
