"""Geometric optics of a sphere: van de Hulst rays, glare-point positions, GO amplitudes.

Notation (van de Hulst 1957, ch. 12; numerics.md C.1): tau = pi/2 - incidence angle,
tau' = pi/2 - refraction angle, cos(tau) = m cos(tau').  A ray of order p (p = 0: external
reflection, p >= 1: p - 1 internal reflections) is deviated by theta' = 2 tau - 2 p tau' and is
seen at the scattering angle theta where theta' = 2 pi k + q theta, q = +-1, k integer.

Glare-point position: w = q cos(tau), normalised by the radius, along the unit vector
e_theta = d s/d theta in the scattering plane (s: observation direction; for incidence along +z
and s = (sin theta, 0, cos theta), e_theta = (cos theta, 0, -sin theta)).  With this orientation
the phase of every GO amplitude obeys d arg(S)/d theta = -x w, so point emitters placed at
w * d / 2 in the plane through the particle centre perpendicular to s reproduce the angular
fringes of the rays (B&H time factor exp(-i omega t)).
"""

from dataclasses import dataclass, field
from functools import lru_cache
import functools
import math

import numpy as np

from . import _validate

__all__ = [
    "RayFamily",
    "Rays",
    "ray_families",
    "trace_rays",
    "fresnel_coefficients",
    "go_amplitudes",
    "fringe_separation",
]

# Below this |d theta'/d tau| (at a rainbow caustic) the divergence factor is capped: GO is
# infinite there and meaningless in its neighbourhood anyway (Airy theory applies).
_MIN_DEFLECTION_RATE = 1e-3
_TABLE_POINTS = 2049
_NEWTON_STEPS = 3


@dataclass(frozen=True)
class RayFamily:
    """One continuous family of rays: order p, branch integers (k, q) and sign s of d theta'/d tau.

    Attributes
    ----------
    p, k, q, s : int
        Order, integer of theta' = 2 pi k + q theta, side (+1/-1), sign of d theta'/d tau.
    tau_range : tuple of float
        Interval of tau (radians) of the monotonic branch the family lives on.
    theta_range : tuple of float
        Interval of scattering angles (radians) where the family has a real ray.
    """

    p: int
    k: int
    q: int
    s: int
    tau_range: tuple
    theta_range: tuple
    _tp_table: np.ndarray = field(repr=False, compare=False, default=None)
    _tau_table: np.ndarray = field(repr=False, compare=False, default=None)


@dataclass(frozen=True)
class Rays:
    """Rays of several families traced at M scattering angles (arrays of shape (F, M)).

    Attributes
    ----------
    families : tuple of RayFamily
        The F families, in the row order of the arrays.
    theta : ndarray, shape (M,)
        Scattering angles (radians).
    exists : ndarray of bool, shape (F, M)
        True where the family has a real ray at theta.
    tau, tau_prime : ndarray, shape (F, M)
        Ray angles (radians); tau' = 0 for p = 0 and where no ray exists.
    w : ndarray, shape (F, M)
        Glare-point position q cos(tau), normalised by the radius (0 where no ray exists).
    dtheta_dtau : ndarray, shape (F, M)
        d theta'/d tau.
    divergence : ndarray, shape (F, M)
        Divergence factor D = sin(tau) cos(tau) / (sin(theta) |d theta'/d tau|), 1/4 for p = 0.
    """

    families: tuple
    theta: np.ndarray
    exists: np.ndarray
    tau: np.ndarray
    tau_prime: np.ndarray
    w: np.ndarray
    dtheta_dtau: np.ndarray
    divergence: np.ndarray

    @property
    def p(self):
        """Order of each family, ndarray of int, shape (F,)."""
        return np.array([f.p for f in self.families], dtype=int)

    @property
    def k(self):
        """Integer k of each family, shape (F,)."""
        return np.array([f.k for f in self.families], dtype=int)

    @property
    def q(self):
        """Side q = +-1 of each family, shape (F,)."""
        return np.array([f.q for f in self.families], dtype=int)

    @property
    def s(self):
        """Sign of d theta'/d tau of each family, shape (F,)."""
        return np.array([f.s for f in self.families], dtype=int)


def _deviation(m, p, tau):
    """theta'(tau) = 2 tau - 2 p tau' (refracted orders, cos tau <= m for bubbles)."""
    return 2.0 * tau - 2.0 * p * np.arccos(np.clip(np.cos(tau) / m, -1.0, 1.0))


def _deviation_rate(m, p, tau):
    """d theta'/d tau = 2 - 2 p sin(tau) / (m sin(tau')); -inf at grazing refraction (bubbles)."""
    if p == 0:
        return np.full(np.shape(tau), 2.0)
    m_sin_taup = np.sqrt(np.maximum(m * m - np.cos(tau) ** 2, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = 2.0 - 2.0 * p * np.sin(tau) / m_sin_taup
    return np.where(m_sin_taup > 0.0, rate, -np.inf)


def _branches(m, p):
    """Monotonic tau intervals of theta'(tau) for order p >= 1."""
    tau_lo = math.acos(m) if m < 1.0 else 0.0
    tau_hi = math.pi / 2.0
    if p >= 2 and 1.0 < m < p:
        # Rainbow: d theta'/d tau = 0 at cos^2 tau = (p^2 - m^2) / (p^2 - 1).
        tau_r = math.acos(math.sqrt((p * p - m * m) / (p * p - 1.0)))
        return [(tau_lo, tau_r), (tau_r, tau_hi)]
    return [(tau_lo, tau_hi)]


@lru_cache(maxsize=64)
def _families(m, orders):
    families = []
    for p in orders:
        if p == 0:
            families.append(RayFamily(0, 0, 1, 1, (0.0, math.pi / 2.0), (0.0, math.pi)))
            continue
        for tau_a, tau_b in _branches(m, p):
            u = np.linspace(0.0, 1.0, _TABLE_POINTS)
            # Cosine spacing puts the table points where the branch ends are singular.
            tau_tab = tau_a + (tau_b - tau_a) * 0.5 * (1.0 - np.cos(np.pi * u))
            tp_tab = _deviation(m, p, tau_tab)
            s = 1 if tp_tab[-1] > tp_tab[0] else -1
            if s < 0:
                tau_tab = tau_tab[::-1].copy()
                tp_tab = tp_tab[::-1].copy()
            lo, hi = float(tp_tab[0]), float(tp_tab[-1])
            k_min = math.floor((lo - math.pi) / (2.0 * math.pi)) - 1
            k_max = math.ceil((hi + math.pi) / (2.0 * math.pi)) + 1
            for k in range(k_min, k_max + 1):
                for q in (1, -1):
                    if q == 1:
                        th_a, th_b = max(0.0, lo - 2 * math.pi * k), min(math.pi, hi - 2 * math.pi * k)
                        keep = th_a <= th_b
                    else:
                        th_a, th_b = max(0.0, 2 * math.pi * k - hi), min(math.pi, 2 * math.pi * k - lo)
                        keep = th_a < th_b
                    if keep:
                        families.append(
                            RayFamily(p, k, q, s, (tau_a, tau_b), (th_a, th_b), tp_tab, tau_tab)
                        )
    return tuple(families)


def ray_families(m, orders=(0, 1, 2)):
    """All ray families of the given orders that exist somewhere in 0 <= theta <= pi.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    orders : sequence of int
        Ray orders p >= 0.

    Returns
    -------
    tuple of RayFamily

    Examples
    --------
    >>> from ipicl.scattering.geometric import ray_families
    >>> [(f.p, f.k, f.q) for f in ray_families(1 / 1.333, (0, 1, 2))]   # (2, -1, 1): only at 180 deg
    [(0, 0, 1), (1, 0, 1), (2, -1, 1), (2, 0, 1), (2, 0, -1)]
    """
    return _families(_validate.relative_index(m), _validate.orders(orders))


def _solve_tau(m, fam, target):
    """tau on the family's branch with theta'(tau) = target (table start + safeguarded Newton)."""
    tau = np.interp(target, fam._tp_table, fam._tau_table)
    lo, hi = fam.tau_range
    f = _deviation(m, fam.p, tau) - target
    for _ in range(_NEWTON_STEPS):
        rate = _deviation_rate(m, fam.p, tau)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.isfinite(rate) & (rate != 0.0), f / rate, 0.0)
        trial = np.clip(tau - step, lo, hi)
        f_trial = _deviation(m, fam.p, trial) - target
        better = np.abs(f_trial) < np.abs(f)
        tau = np.where(better, trial, tau)
        f = np.where(better, f_trial, f)
    return tau


def trace_rays(m, theta, orders=(0, 1, 2)):
    """Trace every ray family of the given orders at the scattering angles theta.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    theta : float or array_like, shape (M,)
        Scattering angles in radians, in [0, pi].
    orders : sequence of int
        Ray orders p >= 0.

    Returns
    -------
    Rays
        Arrays of shape (F, M), one row per family of :func:`ray_families`.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering.geometric import trace_rays
    >>> rays = trace_rays(1.333, np.radians(60.0), (0, 1))
    >>> np.round(rays.w[rays.exists[:, 0], 0], 4).tolist()     # numerics.md C.2: +0.8660, -0.9742
    [0.866, -0.9742]
    """
    return _traced(_validate.relative_index(m), _validate.angles(theta), _validate.orders(orders))


def _traced(m, theta, orders):
    """:func:`trace_rays` of validated arguments: m a float, theta 1-D float64, orders a sorted tuple."""
    if theta.size <= 8:
        # an optimiser revisits the same angles (x fixed while z and d move): memoise small calls
        return _trace_rays_memo(m, orders, theta.tobytes())
    return _trace_rays(m, theta, orders)


def _family_constants(m, p, k, q, s):
    """What :func:`go_amplitudes` needs of the families' (p, k, q, s) columns (F, 1), with m."""
    return p == 0, np.maximum(p - 1, 0), p * m, 0.5 * np.pi * (p - 2 * k + 0.5 * s - 0.5 * q)


@lru_cache(maxsize=64)
def _family_columns(m, orders):
    """p and :func:`_family_constants` of the families of ``_families(m, orders)``, read-only."""
    fams = _families(m, orders)
    cols = [np.array([getattr(f, name) for f in fams], dtype=int)[:, None] for name in "pkqs"]
    out = (cols[0],) + _family_constants(m, *cols)
    for c in out:
        c.setflags(write=False)
    return out


@functools.lru_cache(maxsize=1024)
def _trace_rays_memo(m, orders, theta_bytes):
    return _trace_rays(m, np.frombuffer(theta_bytes, dtype=np.float64).copy(), orders)


def _deviation1(m, p, tau):
    """:func:`_deviation` for one float (an optimiser traces one angle at a time)."""
    return 2.0 * tau - 2.0 * p * math.acos(min(max(math.cos(tau) / m, -1.0), 1.0))


def _deviation_rate1(m, p, tau):
    """:func:`_deviation_rate` for one float."""
    if p == 0:
        return 2.0
    m_sin_taup = math.sqrt(max(m * m - math.cos(tau) ** 2, 0.0))
    return 2.0 - 2.0 * p * math.sin(tau) / m_sin_taup if m_sin_taup > 0.0 else -math.inf


def _solve_tau1(m, fam, target):
    """:func:`_solve_tau` for one float: the same start and safeguarded Newton steps."""
    tau = float(np.interp(target, fam._tp_table, fam._tau_table))
    lo, hi = fam.tau_range
    f = _deviation1(m, fam.p, tau) - target
    for _ in range(_NEWTON_STEPS):
        rate = _deviation_rate1(m, fam.p, tau)
        step = f / rate if math.isfinite(rate) and rate != 0.0 else 0.0
        trial = min(max(tau - step, lo), hi)
        f_trial = _deviation1(m, fam.p, trial) - target
        if abs(f_trial) < abs(f):
            tau, f = trial, f_trial
    return tau


def _trace_ray1(m, theta, orders):
    """:func:`_trace_rays` for a single angle in plain floats: ~5x faster than size-1 arrays."""
    fams = _families(m, orders)
    n_f = len(fams)
    exists = np.zeros((n_f, 1), dtype=bool)
    tau = np.zeros((n_f, 1))
    taup = np.zeros((n_f, 1))
    rate = np.full((n_f, 1), 2.0)
    divergence = np.full((n_f, 1), 0.25)
    w = np.zeros((n_f, 1))
    th = float(theta[0])
    sin_theta = math.sin(th)
    at_pole = th == 0.0 or th == math.pi
    for i, fam in enumerate(fams):
        ok = fam.theta_range[0] <= th <= fam.theta_range[1] and not (fam.q < 0 and at_pole)
        exists[i, 0] = ok
        if fam.p == 0:
            t = 0.5 * th
        else:
            t = _solve_tau1(m, fam, 2.0 * math.pi * fam.k + fam.q * th) if ok else 0.5 * (
                fam.tau_range[0] + fam.tau_range[1])
            taup[i, 0] = math.acos(min(max(math.cos(t) / m, -1.0), 1.0))
            r = _deviation_rate1(m, fam.p, t)
            rate[i, 0] = r
            abs_rate = max(abs(r), _MIN_DEFLECTION_RATE)
            cos_t = math.cos(t)
            if sin_theta < 1e-9 and cos_t < 1e-9:
                dv = math.sin(t) / abs_rate ** 2
            else:
                dv = math.sin(t) * cos_t / (max(sin_theta, 1e-12) * abs_rate)
            divergence[i, 0] = dv if math.isfinite(dv) else 0.0
        tau[i, 0] = t
        w[i, 0] = fam.q * math.cos(t) if ok else 0.0
    return Rays(fams, theta, exists, tau, taup, w, rate, divergence)


#: Up to this many angles are traced one at a time in plain floats (:func:`_trace_ray1`): an
#: optimiser's batch of finite-difference candidates costs a tenth of the array path that way.
_SCALAR_ANGLES = 8


def _trace_rays(m, theta, orders):
    if theta.size == 1:
        return _trace_ray1(m, theta, orders)
    if theta.size <= _SCALAR_ANGLES:
        one = [_trace_ray1(m, theta[j:j + 1], orders) for j in range(theta.size)]
        return Rays(one[0].families, theta, *(np.hstack([getattr(r, name) for r in one]) for name in
                                              ("exists", "tau", "tau_prime", "w", "dtheta_dtau", "divergence")))
    return _trace_rays_array(m, theta, orders)


def _trace_rays_array(m, theta, orders):
    """:func:`_trace_rays` vectorised over the angles (many angles: tables, sweeps)."""
    fams = _families(m, orders)
    n_f, n_t = len(fams), theta.size
    exists = np.zeros((n_f, n_t), dtype=bool)
    tau = np.zeros((n_f, n_t))
    taup = np.zeros((n_f, n_t))
    rate = np.full((n_f, n_t), 2.0)
    divergence = np.full((n_f, n_t), 0.25)
    w = np.zeros((n_f, n_t))
    sin_theta = np.sin(theta)
    at_pole = (theta == 0.0) | (theta == np.pi)
    for i, fam in enumerate(fams):
        ok = (theta >= fam.theta_range[0]) & (theta <= fam.theta_range[1])
        if fam.q < 0:
            # At 0 and pi the q = -1 ray coincides with a q = +1 ray; keep one of them.
            ok &= ~at_pole
        exists[i] = ok
        if fam.p == 0:
            tau[i] = 0.5 * theta
        else:
            target = 2.0 * np.pi * fam.k + fam.q * theta
            t = np.where(ok, _solve_tau(m, fam, target), 0.5 * (fam.tau_range[0] + fam.tau_range[1]))
            tau[i] = t
            taup[i] = np.arccos(np.clip(np.cos(t) / m, -1.0, 1.0))
            r = _deviation_rate(m, fam.p, t)
            rate[i] = r
            abs_rate = np.maximum(np.abs(r), _MIN_DEFLECTION_RATE)
            cos_t = np.cos(t)
            with np.errstate(divide="ignore", invalid="ignore"):
                dv = np.sin(t) * cos_t / (np.maximum(sin_theta, 1e-12) * abs_rate)
                # Central ray at theta = 0 or pi: sin(theta) ~ |rate| cos(tau), so D -> sin(tau)/rate^2.
                central = np.sin(t) / abs_rate**2
            dv = np.where((sin_theta < 1e-9) & (cos_t < 1e-9), central, dv)
            divergence[i] = np.where(np.isfinite(dv), dv, 0.0)
        w[i] = np.where(ok, fam.q * np.cos(tau[i]), 0.0)
    return Rays(fams, theta, exists, tau, taup, w, rate, divergence)


def fresnel_coefficients(m, tau):
    """Fresnel reflection coefficients for external incidence, physical total-reflection branch.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    tau : array_like
        Complement of the incidence angle (radians), in [0, pi/2].

    Returns
    -------
    r_perp, r_par : ndarray of complex128
        r_perp = (sin tau - m sin tau') / (sin tau + m sin tau'),
        r_par = (m sin tau - sin tau') / (m sin tau + sin tau').  For m < 1 and cos tau > m
        (total reflection) m sin tau' = +i sqrt(cos^2 tau - m^2), the physical branch in the
        B&H convention (|r| = 1).

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering.geometric import fresnel_coefficients
    >>> rp, rl = fresnel_coefficients(1.5, np.pi / 2)      # normal incidence
    >>> print(round(float(rp.real), 6), round(float(rl.real), 6))
    -0.2 0.2
    """
    m = _validate.relative_index(m)
    tau = np.asarray(tau, dtype=np.float64)
    sin_t = np.sin(tau)
    return _fresnel(m, tau, sin_t, "perpendicular"), _fresnel(m, tau, sin_t, "parallel")


def _fresnel(m, tau, sin_t, pol):
    """One of :func:`fresnel_coefficients` for a validated float m, float64 tau and its sine."""
    arg = m * m - np.cos(tau) ** 2
    ms = np.where(arg >= 0.0, np.sqrt(np.abs(arg)) + 0j, 1j * np.sqrt(np.abs(arg)))
    if pol == "perpendicular":
        return (sin_t - ms) / (sin_t + ms)
    return (m * m * sin_t - ms) / (m * m * sin_t + ms)


def go_amplitudes(m, x, rays, polarisation="perpendicular"):
    """Geometric-optics scattering amplitude of every traced ray (numerics.md C.1).

    S = x eps sqrt(D) exp(-i [delta_p + pi/2 + (pi/2)(p - 2k + s/2 - q/2)]), with
    delta_p = 2 x (sin tau - p m sin tau'), eps_0 = r, eps_p = (1 - r^2)(-r)^(p-1).

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    x : float or ndarray broadcastable to (F, M)
        Size parameter pi d n_medium / lambda_0.
    rays : Rays
        Output of :func:`trace_rays` for the same m.
    polarisation : {"perpendicular", "parallel"}
        E perpendicular to the scattering plane (S1) or parallel to it (S2).

    Returns
    -------
    ndarray of complex128, shape (F, M)
        B&H convention (exp(-i omega t)); 0 where the ray does not exist.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering.geometric import trace_rays, go_amplitudes
    >>> rays = trace_rays(1.333, np.radians(30.0), (1,))
    >>> s = go_amplitudes(1.333, 1000.0, rays)
    >>> round(float(abs(s[rays.exists]).max()), 1)
    1018.6
    """
    m = _validate.relative_index(m)
    pol = _validate.polarisation(polarisation)
    return _go_amplitudes(m, x, rays, pol, *_family_constants(
        m, rays.p[:, None], rays.k[:, None], rays.q[:, None], rays.s[:, None]))


def _go_amplitudes(m, x, rays, pol, reflection, power, pm, branch):
    """:func:`go_amplitudes` of validated m and pol, with the families' :func:`_family_constants`."""
    sin_t = np.sin(rays.tau)
    r = _fresnel(m, rays.tau, sin_t, pol)
    eps = np.where(reflection, r, (1.0 - r * r) * (-r) ** power)
    x = np.asarray(x, dtype=np.float64)
    delta = 2.0 * x * (sin_t - pm * np.sin(rays.tau_prime))
    phase = delta + 0.5 * np.pi + branch
    amp = x * eps * np.sqrt(rays.divergence) * np.exp(-1j * phase)
    return np.where(rays.exists, amp, 0.0)


def fringe_separation(m, theta, orders=(0, 1, 2)):
    """Largest separation |w_i - w_j| between two glare points that exist at theta.

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    theta : float or array_like, shape (M,)
        Scattering angles in radians, in [0, pi].
    orders : sequence of int
        Ray orders taken into account.

    Returns
    -------
    float or ndarray of float, shape (M,)
        Separation normalised by the particle radius (multiply by d/2 for metres); 0 where
        fewer than two glare points exist.  The angular fringe period is
        2 lambda / (d n_medium Delta w) for vacuum wavelength lambda.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering import fringe_separation
    >>> round(float(fringe_separation(1.333, np.radians(45.0))), 4)     # numerics.md C.2
    1.8345
    """
    rays = trace_rays(m, theta, orders)
    w_hi = np.where(rays.exists, rays.w, -np.inf).max(axis=0)
    w_lo = np.where(rays.exists, rays.w, np.inf).min(axis=0)
    count = rays.exists.sum(axis=0)
    sep = np.where(count >= 2, w_hi - w_lo, 0.0)
    if np.ndim(theta) == 0:
        return float(sep[0])
    return sep
