"""Debye series expansion of the Mie coefficients (Hovenac & Lock, JOSA A 9, 781 (1992)).

Each partial wave n splits into a diffracted and externally reflected part (order p = 0) and the
parts that cross the sphere after p - 1 internal reflections (p >= 1):

    a_n = 1/2 [1 - R22_n - sum_{p>=1} T21T12_n R11_n^(p-1)]  (likewise b_n),

evaluated in the ratio form of numerics.md B.2 with log-domain Riccati-Hankel functions
(B.3 item 5), so that nothing overflows for bubbles at x = 10^4 where |xi_n(m x)|^2 > 1e308.

Bubbles (m < 1): for partial waves with m x < n the transmitted wave is evanescent and the raw
Debye p = 0 term sits on the unphysical (growing) branch of total internal reflection; its phase
is wrong and the p-series cannot be summed in double precision (numerics.md B.4).  With
``reflection="physical"`` (the default) those partial waves are given the exact Mie coefficient as
their p = 0 term and no p >= 1 part; ``reflection="raw"`` keeps the textbook Debye terms.
"""

import numpy as np
from scipy.special import erfc

from . import _validate
from .mie import amplitude_sums, log_derivative_xi, mie_coefficients, wiscombe_terms

__all__ = ["debye_coefficients", "debye_S1S2", "debye_tail_S1S2"]

_REFLECTION_MODES = ("physical", "raw")


def _log_xi(z, d3):
    """ln xi_n(z), n = 1..N, from xi_0 = -i exp(i z) and xi_{n-1}/xi_n = D3_n + n/z."""
    n = np.arange(1, d3.size, dtype=np.float64)
    steps = np.log(d3[1:] + n / z)
    return np.log(-1j) + 1j * z - np.cumsum(steps)


def _fresnel_like(kappa, d3x, d3y, lx, ly):
    """Partial-wave R22, R11 and T21*T12 for one polarisation type (kappa = m: a_n, 1/m: b_n)."""
    d2x = np.conj(d3x)
    d2y = np.conj(d3y)
    den = d2y - kappa * d3x
    # xi2/xi1 of a real argument has unit modulus: only the accumulated phase matters.
    r22 = np.exp(-2j * lx.imag) * (kappa * d2x - d2y) / den
    r11 = np.exp(2j * ly.imag) * (kappa * d3x - d3y) / den
    t = -4.0 * kappa * np.exp(-2.0 * lx - 2.0 * np.conj(ly)) / den**2
    return r22, r11, t


def debye_coefficients(m, x, p_max, reflection="physical", n_terms=None):
    """Debye-series partial-wave coefficients of orders p = 0..p_max and the remaining tail.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    x : float
        Size parameter pi d n_medium / lambda_0, > 0.
    p_max : int
        Highest Debye order returned explicitly, >= 0.
    reflection : {"physical", "raw"}
        For m < 1, "physical" replaces the partial waves n > m x by their exact Mie coefficient
        in p = 0 (evanescent transmission, physical total-reflection branch) and sets their
        p >= 1 parts and tail to zero; "raw" keeps the textbook Debye terms there.  No effect
        for m > 1.
    n_terms : int, optional
        Number of partial waves; default :func:`~ipicl.scattering.mie.wiscombe_terms` (x).

    Returns
    -------
    a, b : ndarray of complex128, shape (p_max + 1, n_terms)
        a[p, n-1] = a_n^(p), b[p, n-1] = b_n^(p) (B&H convention); a^(0) includes the
        diffraction part 1/2.
    a_tail, b_tail : ndarray of complex128, shape (n_terms,)
        Sum over all p > p_max, -1/2 T21T12 R11^p_max / (1 - R11), so that
        a.sum(0) + a_tail equals the Mie a_n.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering import debye_coefficients, mie_coefficients
    >>> a, b, a_tail, b_tail = debye_coefficients(1.333, 50.0, 2)
    >>> a_mie, b_mie = mie_coefficients(1.333, 50.0)
    >>> bool(np.max(np.abs(a.sum(0) + a_tail - a_mie)) < 1e-10)
    True
    """
    m = _validate.relative_index(m)
    x = _validate.size_parameter(x)
    if reflection not in _REFLECTION_MODES:
        raise ValueError(f"reflection must be one of {_REFLECTION_MODES}, got {reflection!r}")
    p_max = int(p_max)
    if p_max < 0:
        raise ValueError(f"p_max must be an integer >= 0, got {p_max!r}")
    n_max = wiscombe_terms(x) if n_terms is None else int(n_terms)
    y = m * x
    d3x = log_derivative_xi(x, n_max)
    d3y = log_derivative_xi(y, n_max)
    lx = _log_xi(x, d3x)
    ly = _log_xi(y, d3y)
    d3x = d3x[1:]
    d3y = d3y[1:]
    out = []
    for kappa in (m, 1.0 / m):
        r22, r11, t = _fresnel_like(kappa, d3x, d3y, lx, ly)
        coef = np.empty((p_max + 1, n_max), dtype=np.complex128)
        coef[0] = 0.5 * (1.0 - r22)
        term = -0.5 * t
        for p in range(1, p_max + 1):
            coef[p] = term
            term = term * r11
        tail = term / (1.0 - r11)
        out.append((coef, tail))
    (a, a_tail), (b, b_tail) = out
    if m < 1.0 and reflection == "physical":
        evanescent = np.arange(1, n_max + 1) > y
        if np.any(evanescent):
            a_mie, b_mie = mie_coefficients(m, x, n_terms=n_max)
            a[0, evanescent] = a_mie[evanescent]
            b[0, evanescent] = b_mie[evanescent]
            a[1:, evanescent] = 0.0
            b[1:, evanescent] = 0.0
            a_tail[evanescent] = 0.0
            b_tail[evanescent] = 0.0
    return a, b, a_tail, b_tail


def _remove_diffraction(a0, b0, x):
    """Reflection-only p = 0 coefficients: drop the 1/2 of the partial waves that hit the sphere.

    The cut at impact parameter n + 1/2 = x is tapered over the width x^(1/3) of the edge
    region; a sharp cut makes the result jump by a whole partial wave whenever x crosses
    n + 1/2 (a sawtooth in x of ~10 % at x ~ 100 for the p = 0 glare point).
    """
    n = np.arange(1, a0.shape[-1] + 1)
    width = max(1.0, 0.5 * x ** (1.0 / 3.0))
    hit = 0.5 * erfc((n + 0.5 - x) / width)
    return a0 - 0.5 * hit, b0 - 0.5 * hit


def debye_S1S2(m, x, theta, p, reflection="physical", diffraction=True):
    """Scattering amplitudes of single Debye orders.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    x : float
        Size parameter pi d n_medium / lambda_0, > 0.
    theta : float or array_like of float, shape (M,)
        Scattering angles in radians, in [0, pi].
    p : int or sequence of int
        Debye order(s) >= 0 (0: diffraction + external reflection, 1: transmission,
        2: one internal reflection, ...).
    reflection : {"physical", "raw"}
        Treatment of the evanescent partial waves of bubbles, see :func:`debye_coefficients`.
    diffraction : bool
        If False, remove the diffraction (1/2 for every partial wave with n + 1/2 <= x, tapered
        over the edge region of width ~x^(1/3)) from p = 0, leaving the reflected wave (the
        p = 0 glare point).

    Returns
    -------
    S1, S2 : ndarray of complex128, shape (M,) for an int p, (len(p), M) for a sequence
        B&H convention.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering import debye_S1S2
    >>> s1, s2 = debye_S1S2(1.333, 100.0, np.radians([30.0, 60.0]), [0, 1, 2])
    >>> s1.shape
    (3, 2)
    """
    theta = _validate.angles(theta)
    orders = np.atleast_1d(p)
    checked = _validate.orders(orders, name="p")
    a, b, _, _ = debye_coefficients(m, x, checked[-1], reflection=reflection)
    rows = [int(v) for v in orders]
    a_sel = a[rows].copy()
    b_sel = b[rows].copy()
    if not diffraction:
        for i, pv in enumerate(rows):
            if pv == 0:
                a_sel[i], b_sel[i] = _remove_diffraction(a_sel[i], b_sel[i], float(x))
    s1, s2 = amplitude_sums(a_sel, b_sel, theta)
    if np.ndim(p) == 0:
        return s1[0], s2[0]
    return s1, s2


def debye_tail_S1S2(m, x, theta, p_max, reflection="physical"):
    """Amplitudes of all Debye orders p > p_max together (closed-form geometric tail).

    Parameters
    ----------
    m, x : float
        Relative refractive index and size parameter, as in :func:`debye_S1S2`.
    theta : float or array_like of float, shape (M,)
        Scattering angles in radians, in [0, pi].
    p_max : int
        Last explicit order, >= 0.
    reflection : {"physical", "raw"}
        See :func:`debye_coefficients`.

    Returns
    -------
    S1, S2 : ndarray of complex128, shape (M,)
        With ``debye_S1S2(m, x, theta, range(p_max + 1))`` summed over p this gives the Mie
        amplitudes (for bubbles with ``reflection="physical"``).

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering import debye_S1S2, debye_tail_S1S2, mie_S1S2
    >>> th = np.radians([20.0, 70.0])
    >>> s1p, _ = debye_S1S2(1.333, 80.0, th, [0, 1, 2])
    >>> t1, _ = debye_tail_S1S2(1.333, 80.0, th, 2)
    >>> s1, _ = mie_S1S2(1.333, 80.0, th)
    >>> bool(np.allclose(s1p.sum(0) + t1, s1, rtol=1e-9))
    True
    """
    theta = _validate.angles(theta)
    _, _, a_tail, b_tail = debye_coefficients(m, x, int(p_max), reflection=reflection)
    return amplitude_sums(a_tail, b_tail, theta)
