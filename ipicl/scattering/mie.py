"""Lorenz-Mie scattering by a homogeneous sphere with a real relative refractive index.

Convention: Bohren & Huffman (B&H), time factor exp(-i omega t), outgoing Riccati-Hankel function
xi_n = psi_n - i chi_n.  Wiscombe's MIEV0 and ``miepython`` use the complex conjugate of these
amplitudes.  All arithmetic is float64/complex128: single precision is too coarse for the
D_n recurrence near n ~ m x (numerics.md B.3 item 8).

Stable algorithms (numerics.md B.3):

* number of terms from Wiscombe (1980),
* D_n(m x) = psi_n'/psi_n by downward recurrence started with Lentz's (1976) continued fraction
  (the B&H zero start is wrong by up to several 100 % at x ~ 2500),
* psi_n(x) by Miller's downward recurrence, chi_n(x) upward (its stable direction),
* angular functions pi_n, tau_n by the upward recurrence of Wiscombe / Maetzler.
"""

import math

import numpy as np

from . import _validate

__all__ = [
    "wiscombe_terms",
    "mie_coefficients",
    "mie_S1S2",
    "mie_efficiencies",
    "amplitude_sums",
]


def wiscombe_terms(x):
    """Number of partial waves needed for the Mie series (Wiscombe, Appl. Opt. 19, 1505 (1980)).

    Parameters
    ----------
    x : float
        Size parameter, > 0.

    Returns
    -------
    int
        Highest order N of the series (orders 1..N are summed).

    Examples
    --------
    >>> from ipicl.scattering.mie import wiscombe_terms
    >>> wiscombe_terms(2500.0)
    2557
    """
    x = _validate.size_parameter(x)
    # Rounded rather than truncated: one more term where truncation would drop a fraction
    # (matches the term counts of numerics.md B.3, e.g. 2557 at x = 2500, 121 at x = 100).
    if x <= 8.0:
        return int(round(x + 4.0 * x ** (1.0 / 3.0) + 1.0))
    if x < 4200.0:
        return int(round(x + 4.05 * x ** (1.0 / 3.0) + 2.0))
    return int(round(x + 4.0 * x ** (1.0 / 3.0) + 2.0))


def _lentz_dn(z, n):
    """D_n(z) for real z from Lentz's continued fraction (Appl. Opt. 15, 668 (1976))."""
    zinv = 2.0 / z
    alpha = (n + 0.5) * zinv
    aj = -(n + 1.5) * zinv
    alpha_j1 = aj + 1.0 / alpha
    alpha_j2 = aj
    ratio = alpha_j1 / alpha_j2
    product = alpha * ratio
    while abs(abs(ratio) - 1.0) > 1e-12:
        aj = zinv - aj
        alpha_j1 = 1.0 / alpha_j1 + aj
        alpha_j2 = 1.0 / alpha_j2 + aj
        ratio = alpha_j1 / alpha_j2
        zinv = -zinv
        product *= ratio
    return -n / z + product


def log_derivative_psi(z, n_max):
    """Logarithmic derivative D_n(z) = psi_n'(z)/psi_n(z) for real z, n = 0..n_max.

    Downward recurrence D_{n-1} = n/z - 1/(D_n + n/z) started at n_max with Lentz's
    continued fraction, which is exact there (no guessed start value).

    Parameters
    ----------
    z : float
        Real argument, > 0.
    n_max : int
        Highest order, >= 1.

    Returns
    -------
    ndarray of float64, shape (n_max + 1,)

    Examples
    --------
    >>> import math
    >>> from ipicl.scattering.mie import log_derivative_psi
    >>> d = log_derivative_psi(2.0, 5)
    >>> bool(abs(d[0] - 1.0 / math.tan(2.0)) < 1e-12)   # D_0 = cot z
    True
    """
    z = float(z)
    out = [0.0] * (n_max + 1)
    d = _lentz_dn(z, n_max)
    out[n_max] = d
    for n in range(n_max, 0, -1):
        q = n / z
        d = q - 1.0 / (d + q)
        out[n - 1] = d
    return np.array(out)


def log_derivative_xi(z, n_max):
    """Logarithmic derivative D3_n(z) = xi_n'(z)/xi_n(z) of xi = psi - i chi, real z, n = 0..n_max.

    Upward recurrence D3_n = -n/z + 1/(n/z - D3_{n-1}) from D3_0 = i, stable for real z.

    Parameters
    ----------
    z : float
        Real argument, > 0.
    n_max : int
        Highest order.

    Returns
    -------
    ndarray of complex128, shape (n_max + 1,)

    Examples
    --------
    >>> from ipicl.scattering.mie import log_derivative_xi
    >>> complex(log_derivative_xi(3.0, 2)[0])
    1j
    """
    z = float(z)
    out = [0j] * (n_max + 1)
    d = 1j
    out[0] = d
    for n in range(1, n_max + 1):
        q = n / z
        d = -q + 1.0 / (q - d)
        out[n] = d
    return np.array(out, dtype=np.complex128)


def _riccati_psi(x, n_max):
    """psi_n(x), n = 0..n_max, by Miller's downward recurrence (stable for every n)."""
    n_start = int(max(n_max, x)) + 25 + int(1.5 * math.sqrt(x))
    vals = [0.0] * (n_start + 2)
    vals[n_start] = 1e-50
    for n in range(n_start, 0, -1):
        v = (2 * n + 1) / x * vals[n] - vals[n + 1]
        vals[n - 1] = v
        if abs(v) > 1e200:
            for j in range(n - 1, n_start + 1):
                vals[j] *= 1e-200
    psi = np.array(vals[: n_max + 1])
    psi0 = math.sin(x)
    psi1 = psi0 / x - math.cos(x)
    # sin and cos are never both small, so one of the two seeds normalises well.
    if abs(psi1) > abs(psi0):
        return psi * (psi1 / psi[1])
    return psi * (psi0 / psi[0])


def _riccati_chi(x, n_max):
    """chi_n(x) = -x y_n(x), n = 0..n_max, by upward recurrence (its dominant direction)."""
    vals = [0.0] * (n_max + 1)
    vals[0] = math.cos(x)
    if n_max >= 1:
        vals[1] = math.cos(x) / x + math.sin(x)
    for n in range(1, n_max):
        vals[n + 1] = (2 * n + 1) / x * vals[n] - vals[n - 1]
    return np.array(vals)


def mie_coefficients(m, x, n_terms=None):
    """Mie coefficients a_n, b_n (B&H 4.88) for a sphere of real relative index m.

    Parameters
    ----------
    m : float
        Relative refractive index n_particle / n_medium, > 0 and != 1.
    x : float
        Size parameter 2 pi a n_medium / lambda_0 (a: radius in metres, lambda_0: vacuum
        wavelength in metres), > 0.
    n_terms : int, optional
        Number of orders; default :func:`wiscombe_terms` (x).

    Returns
    -------
    a, b : ndarray of complex128, shape (n_terms,)
        a[n-1] = a_n, b[n-1] = b_n, B&H convention (conjugate of Wiscombe / miepython).

    Examples
    --------
    >>> from ipicl.scattering import mie_coefficients
    >>> a, b = mie_coefficients(1.5, 1.0)
    >>> a.shape
    (6,)
    >>> bool(abs(a[0].real - abs(a[0]) ** 2) < 1e-12)   # lossless sphere: Re a_n = |a_n|^2
    True
    """
    m = _validate.relative_index(m)
    x = _validate.size_parameter(x)
    if n_terms is not None and (not np.isreal(n_terms) or float(n_terms) != int(n_terms) or n_terms < 1):
        raise ValueError(f"n_terms must be an integer >= 1, got {n_terms!r}")
    n_max = wiscombe_terms(x) if n_terms is None else int(n_terms)
    d_y = log_derivative_psi(m * x, n_max)[1:]
    psi = _riccati_psi(x, n_max)
    xi = psi - 1j * _riccati_chi(x, n_max)
    n_over_x = np.arange(1, n_max + 1) / x
    t_a = d_y / m + n_over_x
    t_b = d_y * m + n_over_x
    a = (t_a * psi[1:] - psi[:-1]) / (t_a * xi[1:] - xi[:-1])
    b = (t_b * psi[1:] - psi[:-1]) / (t_b * xi[1:] - xi[:-1])
    return a, b


def amplitude_sums(a, b, theta):
    """Angular sums S1 = sum f_n (a_n pi_n + b_n tau_n), S2 = sum f_n (a_n tau_n + b_n pi_n).

    f_n = (2n+1)/(n(n+1)).  Works for any set of partial-wave coefficients (Mie, one Debye
    order, a windowed subset), and for several coefficient sets at once.

    Parameters
    ----------
    a, b : array_like of complex, shape (N,) or (K, N)
        Coefficients of orders n = 1..N (last axis).
    theta : array_like of float, shape (M,)
        Scattering angles in radians.

    Returns
    -------
    S1, S2 : ndarray of complex128, shape (M,) or (K, M)

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering.mie import amplitude_sums
    >>> s1, s2 = amplitude_sums(np.array([1.0]), np.array([0.0]), np.array([0.0, np.pi]))
    >>> np.round(s1.real, 12).tolist()
    [1.5, 1.5]
    """
    a = np.asarray(a, dtype=np.complex128)
    b = np.asarray(b, dtype=np.complex128)
    squeeze = a.ndim == 1
    a2 = np.atleast_2d(a)
    b2 = np.atleast_2d(b)
    mu = np.cos(np.atleast_1d(np.asarray(theta, dtype=np.float64)))
    n_coef = a2.shape[1]
    n_ang = mu.size
    n = np.arange(1, n_coef + 1, dtype=np.float64)
    f = (2.0 * n + 1.0) / (n * (n + 1.0))
    fa = a2 * f
    fb = b2 * f
    # Real and imaginary parts as one real matrix, so the angular functions stay real in the product.
    ca = np.concatenate([fa.real, fa.imag])
    cb = np.concatenate([fb.real, fb.imag])
    k = a2.shape[0]
    s1 = np.zeros((2 * k, n_ang))
    s2 = np.zeros((2 * k, n_ang))
    chunk = int(min(n_coef, max(16, 2_000_000 // max(n_ang, 1))))
    pi_blk = np.empty((chunk, n_ang))
    tau_blk = np.empty((chunk, n_ang))
    pi_prev = np.zeros(n_ang)
    pi_cur = np.ones(n_ang)
    t = np.empty(n_ang)
    for start in range(0, n_coef, chunk):
        stop = min(start + chunk, n_coef)
        for row, nn in enumerate(range(start + 1, stop + 1)):
            np.multiply(mu, pi_cur, out=t)
            pi_blk[row] = pi_cur
            tau_row = tau_blk[row]
            np.multiply(t, nn, out=tau_row)
            tau_row -= (nn + 1) * pi_prev
            pi_next = t * ((2 * nn + 1) / nn)
            pi_next -= ((nn + 1) / nn) * pi_prev
            pi_prev = pi_cur
            pi_cur = pi_next
        rows = stop - start
        s1 += ca[:, start:stop] @ pi_blk[:rows] + cb[:, start:stop] @ tau_blk[:rows]
        s2 += ca[:, start:stop] @ tau_blk[:rows] + cb[:, start:stop] @ pi_blk[:rows]
    out1 = s1[:k] + 1j * s1[k:]
    out2 = s2[:k] + 1j * s2[k:]
    if squeeze:
        return out1[0], out2[0]
    return out1, out2


def mie_S1S2(m, x, theta, n_terms=None):
    """Full Lorenz-Mie scattering amplitudes S1 (E perpendicular) and S2 (E parallel).

    Parameters
    ----------
    m : float
        Relative refractive index n_particle / n_medium, > 0 and != 1 (tested 0.5-2.0).
    x : float
        Size parameter pi d n_medium / lambda_0, > 0 (tested up to 20000).
    theta : float or array_like of float, shape (M,)
        Scattering angles in radians, in [0, pi].
    n_terms : int, optional
        Number of partial waves; default :func:`wiscombe_terms` (x).

    Returns
    -------
    S1, S2 : ndarray of complex128, shape (M,)
        B&H convention (exp(-i omega t)); ``miepython.S1_S2(m, x, cos(theta), norm='wiscombe')``
        returns the complex conjugate.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering import mie_S1S2
    >>> s1, s2 = mie_S1S2(1.5, 10.0, np.pi)
    >>> np.round(s1.conj(), 3)     # Wiscombe's MIEV0 test value 4.322 + 4.868i
    array([4.322+4.868j])
    """
    theta = _validate.angles(theta)
    a, b = mie_coefficients(m, x, n_terms=n_terms)
    return amplitude_sums(a, b, theta)


def mie_efficiencies(m, x):
    """Extinction, scattering and backscattering efficiencies and asymmetry parameter.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    x : float
        Size parameter, > 0.

    Returns
    -------
    q_ext, q_sca, q_back, g : float
        Q_back follows Wiscombe / miepython: |2 S1(180 deg) / x|^2.

    Examples
    --------
    >>> from ipicl.scattering import mie_efficiencies
    >>> q_ext, q_sca, q_back, g = mie_efficiencies(0.75, 10.0)
    >>> round(q_sca, 6), round(g, 6)
    (2.232265, 0.896473)
    """
    a, b = mie_coefficients(m, x)
    x = float(x)
    n = np.arange(1, a.size + 1, dtype=np.float64)
    q_ext = 2.0 / x**2 * float(np.sum((2 * n + 1) * (a.real + b.real)))
    q_sca = 2.0 / x**2 * float(np.sum((2 * n + 1) * (np.abs(a) ** 2 + np.abs(b) ** 2)))
    sign = np.where(n % 2 == 0, 1.0, -1.0)
    q_back = float(np.abs(np.sum((2 * n + 1) * sign * (a - b))) ** 2) / x**2
    nn = n[:-1]
    cross = nn * (nn + 2) / (nn + 1) * (a[:-1] * np.conj(a[1:]) + b[:-1] * np.conj(b[1:])).real
    own = (2 * n + 1) / (n * (n + 1)) * (a * np.conj(b)).real
    g = 4.0 / (x**2 * q_sca) * float(np.sum(cross) + np.sum(own))
    return q_ext, q_sca, q_back, g
