"""Full Mie: miepython (conjugated), Wiscombe MIEV0 / MIEX / B&H / scattnlay oracles (numerics.md B.6)."""

import numpy as np
import pytest

from ipicl.scattering import mie_coefficients, mie_efficiencies, mie_S1S2, wiscombe_terms
from ipicl.scattering.mie import amplitude_sums, log_derivative_psi

miepython = pytest.importorskip("miepython")

ANGLES = np.radians([0.0, 5.0, 17.0, 30.0, 45.0, 60.0, 73.0, 82.0, 90.0, 107.0, 120.0, 150.0, 173.0, 180.0])


def _compare_with_miepython(m, x):
    # Same number of terms as miepython (it truncates Wiscombe's count), so that the check is
    # about the algorithm, not the last term; miepython is the complex conjugate of B&H.
    n_terms = miepython.core.wiscombe_terms(x)
    s1, s2 = mie_S1S2(m, x, ANGLES, n_terms=n_terms)
    r1, r2 = miepython.S1_S2(m, x, np.cos(ANGLES), norm="wiscombe")
    r1, r2 = np.conj(r1), np.conj(r2)
    for got, ref in ((s1, r1), (s2, r2)):
        # Per value where |S| is not tiny (>= 1e-3 of the largest), and relative to max |S| for all.
        big = np.abs(ref) >= 1e-3 * np.abs(ref).max()
        assert np.max(np.abs(got - ref)[big] / np.abs(ref)[big]) < 1e-7
        assert np.max(np.abs(got - ref)) < 1e-7 * np.abs(ref).max()


@pytest.mark.parametrize("m", [0.75, 1 / 1.333, 1.333, 1.5])
@pytest.mark.parametrize("x", [10.0, 100.0, 1000.0, 2500.0, 5000.0])
def test_mie_matches_miepython(m, x):
    _compare_with_miepython(m, x)


@pytest.mark.parametrize("m", [0.75, 1 / 1.333, 1.333, 1.5])
def test_mie_matches_miepython_x10000(m):
    _compare_with_miepython(m, 10000.0)


def test_mie_default_terms_close_to_miepython_at_x10000():
    s1, _ = mie_S1S2(1.333, 10000.0, np.radians([45.0]))
    r1, _ = miepython.S1_S2(1.333, 10000.0, np.cos(np.radians([45.0])), norm="wiscombe")
    assert abs(s1[0] - np.conj(r1[0])) < 1e-7 * abs(r1[0])


def test_x_20000_is_finite_and_energy_consistent():
    q_ext, q_sca, q_back, g = mie_efficiencies(1.333, 20000.0)
    assert np.isfinite([q_ext, q_sca, q_back, g]).all()
    assert abs(q_ext - q_sca) < 1e-9  # no absorption
    assert 1.9 < q_ext < 2.1  # extinction paradox limit


@pytest.mark.parametrize(
    "m, x, s1_180, q_sca, g",
    [
        # Wiscombe MIEV0 cases as encoded in miepython tests (Wiscombe convention: conj of B&H).
        (0.75, 10.0, -1.07857 - 3.60881e-2j, 2.232265, 0.896473),
        (0.75, 1000.0, 1.70578e1 + 4.84251e2j, 1.997908, 0.844944),
    ],
)
def test_wiscombe_miev0_m075(m, x, s1_180, q_sca, g):
    s1, _ = mie_S1S2(m, x, np.pi)
    assert abs(np.conj(s1[0]) - s1_180) < 1e-5 * abs(s1_180)
    _, qs, _, gg = mie_efficiencies(m, x)
    assert abs(qs - q_sca) < 1e-6
    assert abs(gg - g) < 1e-6


@pytest.mark.parametrize(
    "x, s1_180, q_sca, q_back",
    [
        (10.0, 4.322 + 4.868j, 2.8820, None),
        (100.0, 40.77 + 51.75j, 2.0944, None),
        (1000.0, None, 2.0139, 4 * 2.576e6 / 1000.0**2),
        (5000.0, None, 2.0086, 4 * 2.378e8 / 5000.0**2),
    ],
)
def test_wiscombe_miev0_m15(x, s1_180, q_sca, q_back):
    _, qs, qb, _ = mie_efficiencies(1.5, x)
    assert abs(qs - q_sca) < 0.6e-4
    if s1_180 is not None:
        s1, _ = mie_S1S2(1.5, x, np.pi)
        assert abs(np.conj(s1[0]) - s1_180) < 0.6e-2
    if q_back is not None:
        assert abs(qb - q_back) < 1e-3 * q_back


def test_wiscombe_s11_table_m15_x1000():
    # Wiscombe (1979) NCAR TN-140, App. A22, via MIEX-Python test_miex.py: S11 at 0..25 deg.
    ref = np.array([0.253568e12, 0.482785e7, 0.883654e6, 0.163897e7, 0.136169e7, 0.113470e7])
    s1, s2 = mie_S1S2(1.5, 1000.0, np.radians(np.arange(0.0, 26.0, 5.0)))
    s11 = 0.5 * (np.abs(s1) ** 2 + np.abs(s2) ** 2)
    assert np.max(np.abs(s11 - ref) / ref) < 2e-5
    q_ext, _, _, g = mie_efficiencies(1.5, 1000.0)
    assert abs(q_ext - 2.013945) < 1e-6 and abs(g - 0.827882) < 1e-6


@pytest.mark.parametrize("x, q_ext, g", [(100.0, 2.094388, 0.818246), (5000.0, 2.008650, 0.829592)])
def test_wiscombe_extinction_m15(x, q_ext, g):
    qe, _, _, gg = mie_efficiencies(1.5, x)
    assert abs(qe - q_ext) < 1e-6 and abs(gg - g) < 1e-6


def test_bohren_huffman_appendix():
    qe, qs, qb, g = mie_efficiencies(1.55, 2 * np.pi * 0.525 / 0.6328)
    assert abs(qe - 3.10543) < 1e-5 and abs(qs - 3.10543) < 1e-5
    assert abs(qb - 2.92534) < 1e-5 and abs(g - 0.63314) < 1e-5


def test_scattnlay_reference():
    qe, qs, qb, g = mie_efficiencies(1.5, 2 * np.pi)
    assert abs(qe - 2.351382357157882) < 1e-11
    assert abs(qs - 2.351382357157882) < 1e-11
    # scattnlay's backscattering differs from miepython's and ours in the 10th digit.
    assert abs(qb - 2.53277025110356) < 1e-9
    assert abs(g - 0.583423159613144) < 1e-11


def test_numerics_table_ipi_sizes():
    # numerics.md B.6 "Full Mie at IPI-relevant sizes": bubble d = 300 um in water.
    m = 1 / 1.333
    x = np.pi * 300e-6 * 1.333 / 532e-9
    s1, s2 = mie_S1S2(m, x, np.radians([30.0, 90.0]))
    ref1 = np.array([-8.300910e02 - 7.538178e02j, 2.818247e01 + 7.193963e02j])
    ref2 = np.array([-1.554734e03 - 7.276455e02j, 6.738230e01 + 2.028614e02j])
    assert np.max(np.abs(s1 - ref1) / np.abs(ref1)) < 2e-6
    assert np.max(np.abs(s2 - ref2) / np.abs(ref2)) < 2e-6


def test_term_count_examples_of_numerics():
    assert wiscombe_terms(2500.0) == 2557
    assert wiscombe_terms(2361.5) == 2417
    assert wiscombe_terms(1771.6) == 1823


def test_lentz_start_is_independent_of_start_order():
    # With the exact (continued-fraction) start, D_n(m x) must not depend on where the downward
    # recurrence starts; n < m x here, where a guessed start never decays (numerics.md B.3).
    y = 1.333 * 2500.0
    d_n = log_derivative_psi(y, 2557)
    d_hi = log_derivative_psi(y, 3057)[:2558]
    # arctan maps the poles of D_n (zeros of psi_n) to +-pi/2, where a_n, b_n do not depend on D.
    assert np.max(np.abs(np.arctan(d_n) - np.arctan(d_hi))) < 1e-10


def test_angular_function_oracles():
    # Forward: pi_n(1) = tau_n(1) = n(n+1)/2, so S1(0) = S2(0) = sum (2n+1)/2 (a_n + b_n).
    a, b = mie_coefficients(1.333, 50.0)
    n = np.arange(1, a.size + 1)
    s1, s2 = mie_S1S2(1.333, 50.0, np.array([0.0, np.pi]))
    fwd = np.sum((2 * n + 1) / 2 * (a + b))
    back = np.sum((2 * n + 1) / 2 * (-1.0) ** (n + 1) * (a - b))
    assert abs(s1[0] - fwd) < 1e-10 * abs(fwd) and abs(s2[0] - fwd) < 1e-10 * abs(fwd)
    assert abs(s1[1] - back) < 1e-10 * abs(fwd) and abs(s2[1] + back) < 1e-10 * abs(fwd)


def test_amplitude_sums_stacks_coefficient_sets():
    a, b = mie_coefficients(1.5, 30.0)
    theta = np.radians([10.0, 100.0])
    s1, s2 = amplitude_sums(np.stack([a, 2 * a]), np.stack([b, 2 * b]), theta)
    r1, r2 = amplitude_sums(a, b, theta)
    assert np.allclose(s1[1], 2 * r1, rtol=1e-14) and np.allclose(s2[0], r2, rtol=1e-14)


@pytest.mark.parametrize(
    "args, match",
    [((1.0, 10.0, 0.1), "m must be"), ((-1.5, 10.0, 0.1), "m must be"), ((1.5, 0.0, 0.1), "x must be"),
     ((1.5, np.inf, 0.1), "x must be"), ((1.5, 10.0, -0.1), "theta"), ((1.5, 10.0, np.nan), "theta")],
)
def test_invalid_inputs_raise(args, match):
    with pytest.raises(ValueError, match=match):
        mie_S1S2(*args)
