"""Numerical stability of the scattering model under stress (issue 7): no NaN/inf anywhere in the accepted
range, conservation laws, symmetry at 0 and 180 deg, agreement with miepython, continuity of the
emitter table.  Hypothesis example counts are bounded in the default run; ``-m slow`` runs more.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ipicl import presets
from ipicl.scattering import (debye_S1S2, debye_tail_S1S2, emitter_table, glare_points, mie_efficiencies,
                              mie_S1S2)

FAST = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LONG = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: relative indices: bubbles (m < 1) and droplets (m > 1) over 0.5-2.0, away from m = 1
m_values = st.one_of(st.floats(0.5, 0.98), st.floats(1.02, 2.0))
#: size parameters log-uniform in [0.1, 3000] (the default run; 20 000 has its own tests)
x_values = st.floats(math.log(0.1), math.log(3000.0)).map(math.exp)
# glare points are geometric optics: from size parameter 10 (glare._X_MIN)
glare_x_values = st.floats(math.log(10.0), math.log(3000.0)).map(math.exp)


def special_angles(m):
    """0, 180 deg, the critical angle (bubbles) or p = 1 edge (droplets), Brewster, primary rainbow."""
    out = [0.0, math.pi, math.pi - 2 * math.atan(m)]  # Brewster angle of the external reflection
    if m < 1:
        out.append(2 * math.acos(m))  # critical angle theta_c
    else:
        out.append(2 * math.acos(1 / m))  # p = 1 grazing edge
        if m < 2.0:  # primary rainbow (p = 2): cos i = sqrt((m^2 - 1) / 3), theta = pi + 2 i - 4 r
            inc = math.acos(math.sqrt((m * m - 1) / 3))
            out.append(math.pi + 2 * inc - 4 * math.asin(math.sin(inc) / m))
    return np.clip(np.array(out), 0.0, math.pi)


def angle_set(m, extra):
    return np.concatenate([special_angles(m), np.linspace(0, math.pi, 7), np.atleast_1d(extra)])


def check_mie(m, x, theta):
    s1, s2 = mie_S1S2(m, x, theta)
    assert np.all(np.isfinite(s1)) and np.all(np.isfinite(s2))
    q_ext, q_sca, q_back, g = mie_efficiencies(m, x)
    assert np.all(np.isfinite([q_ext, q_sca, q_back, g]))
    # optical theorem: Q_ext = 4 Re S(0) / x^2, and Q_ext = Q_sca for a real index (no absorption)
    s0 = mie_S1S2(m, x, [0.0, math.pi])
    assert 4 * s0[0][0].real / x ** 2 == pytest.approx(q_ext, rel=1e-9)
    assert q_sca == pytest.approx(q_ext, rel=1e-8)
    # S1 = S2 forward, S1 = -S2 backward (B&H), up to rounding of the largest terms
    scale = max(abs(s0[0][0]), 1e-300)
    assert abs(s0[0][0] - s0[1][0]) <= 1e-10 * scale
    assert abs(s0[0][1] + s0[1][1]) <= 1e-9 * max(abs(s0[0][1]), 1e-300) + 1e-12 * scale
    return s1, s2


@FAST
@given(m=m_values, x=x_values, extra=st.floats(0.0, math.pi))
def test_mie_finite_and_conservative(m, x, extra):
    check_mie(m, x, angle_set(m, extra))


@pytest.mark.slow
@LONG
@given(m=m_values, x=st.floats(math.log(0.1), math.log(20000.0)).map(math.exp), extra=st.floats(0.0, math.pi))
def test_mie_finite_and_conservative_long(m, x, extra):
    check_mie(m, x, angle_set(m, extra))


@pytest.mark.parametrize("m", [1 / 1.333, 1.333])
def test_mie_x20000(m):
    s1, s2 = check_mie(m, 20000.0, angle_set(m, 1.0))
    q_ext, *_ = mie_efficiencies(m, 20000.0)
    assert q_ext == pytest.approx(2.0, abs=0.01)  # extinction paradox


@pytest.mark.slow
@pytest.mark.parametrize("m", [0.5, 2.0])
def test_mie_x20000_extreme_index(m):
    check_mie(m, 20000.0, angle_set(m, 1.0))


@pytest.mark.parametrize("m", [0.5, 0.75, 1.333, 2.0])
def test_rayleigh_limit(m):
    """x = 0.1: Q_sca = (8/3) x^4 |(m^2 - 1) / (m^2 + 2)|^2 (1 + O(x^2))."""
    x = 0.1
    _, q_sca, _, _ = mie_efficiencies(m, x)
    assert q_sca == pytest.approx(8 / 3 * x ** 4 * ((m * m - 1) / (m * m + 2)) ** 2, rel=0.05)


@FAST
@given(m=m_values, x=st.floats(math.log(0.1), math.log(200.0)).map(math.exp))
def test_mie_scattering_integral(m, x):
    """Q_sca from integrating |S1|^2 + |S2|^2 over angles (independent of the coefficient sums)."""
    theta = np.linspace(0.0, math.pi, 4001)
    s1, s2 = mie_S1S2(m, x, theta)
    integrand = (np.abs(s1) ** 2 + np.abs(s2) ** 2) * np.sin(theta)
    q_int = np.trapezoid(integrand, theta) / x ** 2
    _, q_sca, _, _ = mie_efficiencies(m, x)
    assert q_int == pytest.approx(q_sca, rel=1e-3)


miepython = pytest.importorskip("miepython")


@FAST
@given(m=m_values, x=st.floats(math.log(0.1), math.log(1000.0)).map(math.exp), extra=st.floats(0.0, math.pi))
def test_mie_matches_miepython_random(m, x, extra):
    theta = angle_set(m, extra)
    n_terms = miepython.core.wiscombe_terms(x)
    s1, s2 = mie_S1S2(m, x, theta, n_terms=n_terms)
    r1, r2 = miepython.S1_S2(m, x, np.cos(theta), norm="wiscombe")
    for got, ref in ((s1, np.conj(r1)), (s2, np.conj(r2))):
        assert np.max(np.abs(got - ref)) <= 1e-7 * np.abs(ref).max() + 1e-14


def check_debye(m, x, theta):
    s1, s2 = debye_S1S2(m, x, theta, [0, 1, 2])
    t1, t2 = debye_tail_S1S2(m, x, theta, 2)
    for arr in (s1, s2, t1, t2):
        assert np.all(np.isfinite(arr))
    for arr in debye_S1S2(m, x, theta, 0, diffraction=False):
        assert np.all(np.isfinite(arr))
    m1, m2 = mie_S1S2(m, x, theta)
    scale = max(np.abs(m1).max(), np.abs(m2).max())
    assert np.max(np.abs(s1.sum(0) + t1 - m1)) <= 1e-7 * scale
    assert np.max(np.abs(s2.sum(0) + t2 - m2)) <= 1e-7 * scale


@FAST
@given(m=m_values, x=x_values, extra=st.floats(0.0, math.pi))
def test_debye_finite_and_sums_to_mie(m, x, extra):
    check_debye(m, x, angle_set(m, extra))


@pytest.mark.parametrize("m", [1 / 1.333, 1.333])
def test_debye_x20000(m):
    check_debye(m, 20000.0, angle_set(m, 1.0))


class _System:
    def __init__(self, m, n_medium=1.0, polarisation="perpendicular", theta=1.0):
        self.wavelength = 532e-9
        self.n_medium = n_medium
        self.relative_index = m
        self.polarisation = polarisation
        self.scattering_angle = theta


@FAST
@given(m=m_values, x=glare_x_values, extra=st.floats(0.0, math.pi),
       pol=st.sampled_from(["perpendicular", "parallel"]))
def test_glare_points_finite(m, x, extra, pol):
    system = _System(m, polarisation=pol)
    d = x * system.wavelength / (math.pi * system.n_medium)
    for theta in angle_set(m, extra):
        gp = glare_points(system, d, float(theta))
        assert np.all(np.isfinite(gp.amplitude)) and np.all(np.isfinite(gp.w))
        assert np.all(np.abs(gp.w) <= 1.0 + 1e-12)


@pytest.fixture(scope="module", params=["bubble", "droplet"])
def table_system(request):
    return presets.bubble_tank() if request.param == "bubble" else presets.single_lens()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_emitter_table_finite(table_system, data):
    n = data.draw(st.integers(1, 40))
    d = np.exp(data.draw(st.lists(st.floats(math.log(10e-6), math.log(300e-6)), min_size=n, max_size=n)))
    theta = np.array(data.draw(st.lists(st.floats(0.0, math.pi), min_size=n, max_size=n)))
    theta[: min(n, 4)] = special_angles(table_system.relative_index)[: min(n, 4)]
    w, amp, valid = emitter_table(table_system, d, theta)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(amp))
    assert np.all(np.abs(amp[valid]) > 0)
    assert np.all(amp[~valid] == 0)
    assert valid[:, 0].all()  # every particle has at least one glare point


def test_emitter_table_continuous_in_d(table_system):
    """|S| / x of every glare point changes by < 5 % per 1 % step in d (GO: |S| ~ x C_p, C_p smooth)."""
    d = np.geomspace(10e-6, 300e-6, 343)
    x = math.pi * d * table_system.n_medium / table_system.wavelength
    for deg in (30, 60, 99, 120, 150):
        _, amp, _ = emitter_table(table_system, d, np.full(d.size, math.radians(deg)), threshold=0.0)
        mag = np.abs(amp) / x[:, None]
        big = np.maximum(mag[1:], mag[:-1])
        jump = np.abs(np.diff(mag, axis=0))[big > 0] / big[big > 0]
        assert jump.max() < 0.05, f"theta = {deg} deg: jump {jump.max():.3f}"


def test_emitter_table_continuous_in_theta(table_system):
    """Total |S| changes by < 5 % per 0.05 deg except within 1 deg of the caustics (glories at 0 and
    180 deg, the critical angle / p = 1 edge, the rainbow), where glare points appear or merge."""
    m = table_system.relative_index
    deg = np.arange(0.0, 180.0001, 0.05)
    _, amp, _ = emitter_table(table_system, np.full(deg.size, 100e-6), np.radians(deg), threshold=0.0)
    total = np.sqrt((np.abs(amp) ** 2).sum(axis=1))
    jump = np.abs(np.diff(total)) / np.maximum(total[1:], total[:-1])
    mid = 0.5 * (deg[1:] + deg[:-1])
    caustics = np.degrees(special_angles(m))
    caustics = np.delete(caustics, 2)  # Brewster is not a caustic: r_par -> 0 is continuous
    away = np.all(np.abs(mid[:, None] - caustics[None, :]) > 1.0, axis=1)
    assert jump[away].max() < 0.05, f"largest jump {jump[away].max():.3f} at {mid[away][np.argmax(jump[away])]:.2f} deg"
    assert np.all(np.isfinite(total)) and np.all(total > 0)
