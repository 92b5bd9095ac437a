"""Glare points and the cached emitter table (positions from GO, magnitudes from Debye)."""

import time
from types import SimpleNamespace

import numpy as np
import pytest

from ipicl.scattering import clear_cache, debye_S1S2, emitter_table, glare_points
from ipicl.scattering.geometric import go_amplitudes, trace_rays

WAVELENGTH = 532e-9


def _system(m, n_medium, deg=60.0, pol="perpendicular"):
    return SimpleNamespace(wavelength=WAVELENGTH, n_medium=n_medium, relative_index=m,
                           scattering_angle=np.radians(deg), polarisation=pol)


DROPLET = _system(1.333, 1.0)
BUBBLE = _system(1 / 1.333, 1.333)


def test_bubble_glare_points_at_60_deg():
    gp = glare_points(BUBBLE, 100e-6)
    assert gp.order.tolist() == [0, 1, 2, 2]
    assert np.allclose(gp.w, [np.cos(np.radians(30.0)), 0.7308, 0.7463, -0.5440], atol=6e-5)
    assert gp.amplitude.dtype == np.complex128
    assert abs(gp.size_parameter - np.pi * 100e-6 * 1.333 / WAVELENGTH) < 1e-9


def test_amplitude_phase_is_go_and_magnitude_is_debye():
    d, theta = 200e-6, np.radians(45.0)
    x = np.pi * d / WAVELENGTH
    gp = glare_points(DROPLET, d, theta, orders=(0, 1))
    go = go_amplitudes(1.333, x, trace_rays(1.333, theta, (0, 1)))[:, 0]
    go = go[np.abs(go) > 0]
    assert np.allclose(np.angle(gp.amplitude / go), 0.0, atol=1e-12)
    # Single-ray order: the magnitude is the (window-averaged) Debye p = 1 magnitude.
    s1, _ = debye_S1S2(1.333, x, theta, 1)
    assert abs(abs(gp.amplitude[gp.order == 1][0]) / abs(s1[0]) - 1.0) < 0.02


@pytest.mark.parametrize("deg", [30.0, 45.0, 60.0])
def test_bubble_reflection_amplitude_is_total_reflection(deg):
    # Below the critical angle |r| = 1, so |S_0| = x sqrt(D) = x / 2 (numerics.md B.4, C.2);
    # the raw Debye p = 0 term would have the wrong magnitude and phase here.
    d = 300e-6
    gp = glare_points(BUBBLE, d, np.radians(deg))
    x = gp.size_parameter
    assert abs(abs(gp.amplitude[gp.order == 0][0]) / (x / 2) - 1.0) < 0.05


def test_parallel_polarisation_uses_s2():
    par = glare_points(_system(1.333, 1.0, pol="parallel"), 200e-6, np.radians(73.75), orders=(0,))
    perp = glare_points(DROPLET, 200e-6, np.radians(73.75), orders=(0,))
    assert abs(par.amplitude[0]) < 0.05 * abs(perp.amplitude[0])  # Brewster angle of reflection


def test_emitter_table_shapes_padding_and_threshold():
    d = np.array([20e-6, 100e-6, 250e-6])
    theta = np.radians([30.0, 100.0, 150.0])
    w, amp, valid = emitter_table(DROPLET, d, theta, threshold=0.0)
    assert w.shape == amp.shape == valid.shape
    assert valid.sum(axis=1).tolist() == [2, 1, 3]
    assert np.all(w[~valid] == 0.0) and np.all(amp[~valid] == 0.0)
    for row in valid:  # valid entries first
        assert not np.any(np.diff(row.astype(int)) > 0)
    strict = emitter_table(DROPLET, d, theta, threshold=0.9)[2]
    assert strict.sum(axis=1).min() >= 1 and strict.sum() < valid.sum()


@pytest.mark.parametrize("system", [DROPLET, BUBBLE])
def test_single_particle_table_equals_its_row_of_a_batch(system):
    # one particle takes a shortcut (no sorting, the single-angle ray trace): same glare points
    rng = np.random.default_rng(4)
    d = rng.uniform(20e-6, 300e-6, 40)
    theta = rng.uniform(0.1, 3.0, 40)
    w, amp, valid = emitter_table(system, d, theta)
    for i in range(d.size):
        w1, amp1, valid1 = emitter_table(system, d[i:i + 1], theta[i:i + 1])
        n = int(valid[i].sum())
        assert w1.shape == amp1.shape == valid1.shape == (1, n) and valid1.all()
        assert np.allclose(w1[0], w[i, :n], rtol=1e-11, atol=1e-14)
        assert np.allclose(amp1[0], amp[i, :n], rtol=1e-11, atol=1e-14 * np.abs(amp[i, :n]).max())


def test_emitter_table_matches_direct_evaluation():
    # Interpolation error of the cached magnitude table against direct evaluation, away from
    # caustics (critical angle, rainbow), 10-300 um at 532 nm.
    rng = np.random.default_rng(7)
    for system, lo, hi in ((DROPLET, 30.0, 75.0), (BUBBLE, 30.0, 70.0), (BUBBLE, 95.0, 170.0)):
        n = 12
        d = rng.uniform(10e-6, 300e-6, n)
        theta = np.radians(rng.uniform(lo, hi, n))
        w, amp, valid = emitter_table(system, d, theta, threshold=0.0)
        errs = []
        for i in range(n):
            gp = glare_points(system, d[i], theta[i])
            assert valid[i].sum() == gp.w.size
            for j in np.flatnonzero(valid[i]):
                k = int(np.argmin(np.abs(gp.w - w[i, j])))
                assert abs(gp.w[k] - w[i, j]) < 1e-12
                assert abs(np.angle(amp[i, j] / gp.amplitude[k])) < 1e-9
                errs.append(abs(abs(amp[i, j]) / abs(gp.amplitude[k]) - 1.0))
        assert np.median(errs) < 0.01
        assert np.max(errs) < 0.06


def test_emitter_table_never_returns_nan():
    theta = np.radians([0.0, 1e-9, 82.787, 137.92, 179.999, 180.0])
    d = np.full(theta.size, 50e-6)
    for system in (DROPLET, BUBBLE, _system(1.9, 1.0), _system(0.55, 1.0)):
        w, amp, valid = emitter_table(system, d, np.clip(theta, 0, np.pi))
        assert np.all(np.isfinite(w)) and np.all(np.isfinite(amp))
        assert valid.any(axis=1).all()


def test_cache_grows_to_cover_new_sizes():
    clear_cache()
    emitter_table(DROPLET, [50e-6], [1.0])
    w, amp, _ = emitter_table(DROPLET, [5e-6, 500e-6], [1.0, 1.0])
    gp = glare_points(DROPLET, 500e-6, 1.0)
    assert np.allclose(np.sort(np.abs(amp[1])), np.sort(np.abs(gp.amplitude)), rtol=0.02)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(d=[-1e-6], theta=[1.0]), "d must be"),
        (dict(d=[np.nan], theta=[1.0]), "d must be"),
        (dict(d=[1e-5], theta=[4.0]), "theta must be"),
        (dict(d=[1e-5, 2e-5], theta=[1.0, 1.0, 1.0]), "theta must have one angle"),
        (dict(d=[1e-5], theta=[1.0], threshold=-1.0), "threshold"),
    ],
)
def test_emitter_table_validates(kwargs, match):
    with pytest.raises(ValueError, match=match):
        emitter_table(DROPLET, **kwargs)


@pytest.mark.parametrize(
    "attr, value, match",
    [("relative_index", 1.0, "relative_index"), ("relative_index", -2.0, "relative_index"),
     ("wavelength", 0.0, "wavelength"), ("polarisation", "s", "polarisation"), ("n_medium", np.inf, "n_medium")],
)
def test_system_validation(attr, value, match):
    system = _system(1.333, 1.0)
    setattr(system, attr, value)
    with pytest.raises(ValueError, match=match):
        glare_points(system, 1e-4)


@pytest.mark.perf
def test_emitter_table_speed():
    rng = np.random.default_rng(3)
    d = rng.uniform(10e-6, 300e-6, 10_000)
    theta = np.radians(rng.uniform(30.0, 80.0, 10_000))
    emitter_table(BUBBLE, d, theta)
    start = time.perf_counter()
    emitter_table(BUBBLE, d, theta)
    assert time.perf_counter() - start < 0.1


def test_correction_table_rows_do_not_depend_on_the_callers_blas_threads():
    """A cached row is reused by every later fit: filled under a two-thread BLAS (a render in a
    script) it must equal the row a single-threaded worker computes, bit for bit."""
    from threadpoolctl import threadpool_limits

    from ipicl.scattering.glare import _CorrectionTable

    rows = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            table = _CorrectionTable(1.0 / 1.333, "perpendicular", (0, 1, 2))
            table.ensure(200.0, 2000.0)
            rows.append(table.values.copy())
    assert rows[0].shape == rows[1].shape and rows[0].size > 0
    assert np.array_equal(rows[0], rows[1], equal_nan=True)


@pytest.mark.parametrize("d", [1e-15, 1e-9, 1.2e-6])
def test_spheres_too_small_for_glare_points_are_refused(d):
    # x = pi d n / lambda below 10: the Debye-over-GO correction grows as 1 / x there
    with pytest.raises(ValueError, match="geometric optics, from 10"):
        emitter_table(DROPLET, [d, 50e-6], [1.0, 1.0])
    with pytest.raises(ValueError, match="geometric optics, from 10"):
        glare_points(DROPLET, d, 1.0)
