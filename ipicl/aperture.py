"""Circular aperture as a sum of complex Gaussians (Wen & Breazeale).

``circ(r / a) ~ sum_n A_n exp(-B_n r^2 / a^2)``. Every Gaussian term keeps the propagation
integral in closed form (paper eq. 15, 17); every ``Re(B_n) > 0``, so every integral converges.
Coefficients: 10-term set of Wen & Breazeale, J. Acoust. Soc. Am. 83, 1752 (1988); 15-term set of
Wen & Breazeale, Computational Acoustics vol. 2 (1990), as reproduced in public code (see
``../shared/reference/numerics.md`` A).
"""

import numpy as np

__all__ = ["gaussian_expansion", "profile", "TERMS"]

_WB10 = (
    (11.428 + 0.95175j, 4.0697 + 0.22726j),
    (0.06002 - 0.08013j, 1.1531 - 20.933j),
    (-4.2743 - 8.5562j, 4.4608 + 5.1268j),
    (1.6576 + 2.7015j, 4.3521 + 14.997j),
    (-5.0418 + 3.2488j, 4.5443 + 10.003j),
    (1.1227 - 0.68854j, 3.8478 + 20.078j),
    (-1.0106 - 0.26955j, 2.5280 - 10.310j),
    (-2.5974 + 3.2202j, 3.3197 - 4.8008j),
    (-0.14840 - 0.31193j, 1.9002 - 15.820j),
    (-0.20850 - 0.23851j, 2.6340 + 25.009j),
)

_WB15 = (
    (-2.9716 + 8.6187j, 4.1869 - 5.1560j),
    (-3.4811 + 0.9687j, 3.8398 - 10.8004j),
    (-1.3982 - 0.8128j, 3.4355 - 16.3582j),
    (0.0773 - 0.3303j, 2.4618 - 27.7134j),
    (2.8798 + 1.6109j, 5.4699 + 28.6319j),
    (0.1259 - 0.0957j, 1.9833 - 33.2885j),
    (-0.2641 - 0.6723j, 2.9335 - 22.0151j),
    (18.0190 + 7.8291j, 6.3036 + 36.7772j),
    (0.0518 + 0.0182j, 1.3046 - 38.4650j),
    (-16.9438 - 9.9384j, 6.5889 + 37.0680j),
    (0.3708 + 5.4522j, 5.5518 + 22.4255j),
    (-6.6929 + 4.0722j, 5.4013 + 16.7326j),
    (-9.3638 - 4.9998j, 5.1498 + 11.1249j),
    (1.5872 - 15.4212j, 4.9665 + 5.6855j),
    (19.0024 + 3.6850j, 4.6296 + 0.3055j),
)

TERMS = (10, 15)
"""Available expansion sizes."""


def gaussian_expansion(terms=10):
    """Wen-Breazeale coefficients of the circular aperture.

    Parameters
    ----------
    terms : {10, 15}
        Number of Gaussian terms: 10 (cheaper, ripple 7 % inside) or 15 (closer to the step
        beyond the edge, ripple concentrated near the edge).

    Returns
    -------
    A, B : ndarray of shape (terms,), complex128
        ``circ(t) ~ sum A_n exp(-B_n t^2)`` with ``t = r / a``.

    Examples
    --------
    >>> A, B = gaussian_expansion(10)
    >>> round(float(abs(A.sum())), 4)
    0.9876
    """
    A, B = _expansion(terms)
    return A.copy(), B.copy()


def _read_only(table):
    table = np.array(table)
    a, b = table[:, 0].copy(), table[:, 1].copy()
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


_ARRAYS = {10: _read_only(_WB10), 15: _read_only(_WB15)}


def _expansion(terms):
    """:func:`gaussian_expansion`'s arrays, shared and read-only: the renderer asks on every call."""
    if terms not in TERMS:
        raise ValueError(f"terms must be one of {TERMS}, got {terms!r}")
    return _ARRAYS[10 if terms == 10 else 15]


def profile(t, terms=10):
    """The expansion evaluated at normalised radius ``t = r / a``.

    Parameters
    ----------
    t : float or ndarray
        Radius over aperture radius (dimensionless).
    terms : {10, 15}

    Returns
    -------
    complex ndarray, shape of ``t``

    Examples
    --------
    >>> round(float(abs(profile(0.5))), 3)
    0.98
    """
    A, B = gaussian_expansion(terms)
    t = np.asarray(t, dtype=np.float64)
    return np.sum(A * np.exp(-B * t[..., None] ** 2), axis=-1)
