"""Glare points of one particle, and the cached batched emitter table the renderer calls.

Model (paper section 3.1, numerics.md C.1/B.4): positions and phases of the glare points come
from geometric optics (GO, :mod:`.geometric`); their magnitudes from the Debye series.  Each
glare point j of order p gets

    S_j = S_GO,j * C_p(x, theta),
    C_p^2 = <|S_Debye^(p)|^2>_theta / <sum_{rays i of order p} |S_GO,i|^2>_theta,

where <.>_theta is a Hann-weighted average over a window of +-4 pi / x (at most +-0.1 rad)
around theta.  The average removes the interference between two rays of the same order
(bubbles, p = 2, q = +-1) and the ripple from the particle edge, so that C_p is the smooth
Debye-to-GO correction of the order's intensity; the order's Debye intensity is shared between
its rays in proportion to their GO intensities.  For p = 0 the Debye term is taken without the
diffraction part (1/2 for every partial wave n + 1/2 <= x) and, for bubbles, with the physical
total-reflection branch (Mie coefficients for n > m x; raw Debye p = 0 has the wrong phase and
magnitude there, numerics.md B.4).
"""

from dataclasses import dataclass
import functools
import math

import numpy as np

from .._parallel import one_blas_thread
from . import _validate
from .debye import _remove_diffraction, debye_coefficients
from .geometric import _families, _family_columns, _go_amplitudes, _traced, go_amplitudes, trace_rays
from .mie import amplitude_sums

__all__ = ["GlarePoints", "glare_points", "emitter_table", "clear_cache", "order_corrections"]

_WINDOW_PERIODS = 4.0
_WINDOW_MAX = 0.1
_WINDOW_SAMPLES = 33
_LOG_X_STEP = math.log(2.0) / 8.0
_THETA_GRID = np.linspace(0.0, math.pi, 181)
# Next to an edge of a ray family (the critical angle, grazing refraction, a rainbow) GO -> 0 and
# C_p grows without bound within a degree: there the 1 deg grid interpolates C_p wrongly by up to
# an order of magnitude, so a finer grid covers +-_EDGE_ZONE around each edge.
_EDGE_ZONE = math.radians(3.0)
_EDGE_STEP = math.radians(0.05)


@dataclass(frozen=True)
class GlarePoints:
    """Glare points of one particle at one scattering angle (1-D arrays of length G).

    Attributes
    ----------
    order, k, q : ndarray of int
        Ray order p, and the integers of theta' = 2 pi k + q theta.
    w : ndarray of float
        Position along e_theta (the scattering-plane direction perpendicular to the viewing
        direction, see :mod:`.geometric`), normalised by the radius: the emitter sits at
        x_p + w d / 2 in the plane through the particle centre.
    amplitude : ndarray of complex128
        Complex amplitude (B&H convention, dimensionless like S1/S2): GO path and focal phase,
        magnitude from the Debye term of the order at this angle and polarisation.
    size_parameter : float
        x = pi d n_medium / lambda_0.
    theta : float
        Scattering angle (radians).
    """

    order: np.ndarray
    k: np.ndarray
    q: np.ndarray
    w: np.ndarray
    amplitude: np.ndarray
    size_parameter: float
    theta: float


def _system_parameters(system):
    try:
        wavelength = system.wavelength
        n_medium = system.n_medium
        m = system.relative_index
        pol = system.polarisation
    except AttributeError as err:
        raise ValueError(
            "system must have wavelength, n_medium, relative_index, scattering_angle and polarisation"
        ) from err
    wavelength = _validate.positive(wavelength, "system.wavelength (metres)")
    n_medium = _validate.positive(n_medium, "system.n_medium")
    m = _validate.relative_index(m, "system.relative_index")
    pol = _validate.polarisation(pol, "system.polarisation")
    return wavelength, n_medium, m, pol


def _window(x):
    half = min(_WINDOW_PERIODS * math.pi / x, _WINDOW_MAX)
    u = np.linspace(-1.0, 1.0, _WINDOW_SAMPLES + 2)[1:-1]
    weights = np.cos(0.5 * np.pi * u) ** 2
    return half * u, weights / weights.sum()


def order_corrections(m, x, theta, orders=(0, 1, 2), polarisation="perpendicular"):
    """Debye-to-GO magnitude correction C_p(x, theta) of each order (see module docstring).

    Parameters
    ----------
    m : float
        Relative refractive index, > 0 and != 1.
    x : float
        Size parameter pi d n_medium / lambda_0, > 0.
    theta : float or array_like, shape (M,)
        Scattering angles (radians), in [0, pi].
    orders : sequence of int
        Orders p >= 0.
    polarisation : {"perpendicular", "parallel"}
        S1 or S2.

    Returns
    -------
    ndarray of float, shape (len(orders), M)
        C_p >= 0; NaN where no ray of order p exists within the averaging window.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.scattering.glare import order_corrections
    >>> c = order_corrections(1.333, 2000.0, np.radians(45.0), (0, 1))
    >>> bool(np.all(np.abs(c - 1.0) < 0.05))
    True
    """
    m = _validate.relative_index(m)
    x = _validate.size_parameter(x)
    theta = _validate.angles(theta)
    orders = _validate.orders(orders)
    pol = _validate.polarisation(polarisation)
    offsets, weights = _window(x)
    folded = np.arccos(np.cos(theta[:, None] + offsets[None, :])).ravel()
    a, b, _, _ = debye_coefficients(m, x, orders[-1])
    a_sel = a[list(orders)]
    b_sel = b[list(orders)]
    if orders[0] == 0:
        a_sel[0], b_sel[0] = _remove_diffraction(a_sel[0], b_sel[0], x)
    s1, s2 = amplitude_sums(a_sel, b_sel, folded)
    debye = s1 if pol == "perpendicular" else s2
    shape = (len(orders), theta.size, offsets.size)
    num = (np.abs(debye).reshape(shape) ** 2 * weights).sum(axis=-1)
    rays = trace_rays(m, folded, orders)
    go = np.abs(go_amplitudes(m, x, rays, pol)) ** 2
    p_of_family = rays.p
    den = np.stack([go[p_of_family == p].sum(axis=0) for p in orders]).reshape(shape)
    den = (den * weights).sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0.0, np.sqrt(num / den), np.nan)


def glare_points(system, d, theta=None, orders=(0, 1, 2)):
    """Glare points (positions, complex amplitudes) of one sphere, directly evaluated.

    Parameters
    ----------
    system : object
        Duck-typed optical system with ``wavelength`` (vacuum, metres), ``n_medium``,
        ``relative_index`` (m = n_particle / n_medium), ``scattering_angle`` (radians) and
        ``polarisation`` ("perpendicular" -> S1, "parallel" -> S2).
    d : float
        Particle diameter in metres, with a size parameter ``pi d n_medium / wavelength`` in
        [10, 20000].
    theta : float, optional
        Scattering angle in radians in [0, pi]; default ``system.scattering_angle``.
    orders : sequence of int
        Ray orders p to include (default reflection, refraction, one internal reflection).

    Returns
    -------
    GlarePoints
        Every real GO ray of the requested orders at theta.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> from ipicl.scattering import glare_points
    >>> bubble = SimpleNamespace(wavelength=532e-9, n_medium=1.333, relative_index=1 / 1.333,
    ...                          scattering_angle=np.radians(60.0), polarisation="perpendicular")
    >>> gp = glare_points(bubble, 100e-6)
    >>> gp.order.tolist(), np.round(gp.w, 4).tolist()
    ([0, 1, 2, 2], [0.866, 0.7308, 0.7463, -0.544])
    """
    wavelength, n_medium, m, pol = _system_parameters(system)
    d = _validate.diameters(d)
    if d.size != 1:
        raise ValueError("d must be a single diameter in metres; use emitter_table for many")
    theta = _validate.angles(system.scattering_angle if theta is None else theta)
    if theta.size != 1:
        raise ValueError("theta must be a single angle in radians in [0, pi]")
    orders = _validate.orders(orders)
    x = math.pi * float(d[0]) * n_medium / wavelength
    _check_size(np.array([x]), wavelength, n_medium)
    rays = trace_rays(m, theta, orders)
    go = go_amplitudes(m, x, rays, pol)[:, 0]
    corr = order_corrections(m, x, theta, orders, pol)[:, 0]
    corr = np.nan_to_num(corr, nan=0.0)
    index = {p: i for i, p in enumerate(orders)}
    amp = go * corr[[index[p] for p in rays.p]]
    keep = rays.exists[:, 0]
    return GlarePoints(
        order=rays.p[keep],
        k=rays.k[keep],
        q=rays.q[keep],
        w=rays.w[keep, 0],
        amplitude=amp[keep].astype(np.complex128),
        size_parameter=x,
        theta=float(theta[0]),
    )


class _CorrectionTable:
    """C_p on a global grid ln x = j * _LOG_X_STEP times an even grid of angles (radians, by
    default _THETA_GRID), grown on demand."""

    def __init__(self, m, pol, orders, theta_grid=_THETA_GRID):
        self.m = m
        self.pol = pol
        self.orders = orders
        self.theta_grid = theta_grid
        self.j0 = 0
        self.values = np.empty((0, len(orders), theta_grid.size))

    @one_blas_thread
    def _rows(self, j_lo, j_hi):
        """Rows j_lo to j_hi - 1, on one BLAS thread: a cached row is reused by every later fit,
        whose results must not depend on the threads of the process that happened to fill it."""
        return np.stack([self._row(j) for j in range(j_lo, j_hi)])

    def _row(self, j):
        c = order_corrections(self.m, math.exp(j * _LOG_X_STEP), self.theta_grid, self.orders, self.pol)
        idx = np.arange(self.theta_grid.size)
        for row in c:
            # Undefined where the order has no ray nearby: hold the nearest defined value so that
            # interpolation next to the edge of existence is not pulled towards zero.
            ok = np.isfinite(row)
            row[:] = np.interp(idx, idx[ok], row[ok]) if ok.any() else 0.0
        return c

    def ensure(self, x_min, x_max):
        j_lo = math.floor(math.log(x_min) / _LOG_X_STEP)
        j_hi = math.ceil(math.log(x_max) / _LOG_X_STEP)
        j_hi = max(j_hi, j_lo + 1)
        n = self.values.shape[0]
        if n == 0:
            self.j0 = j_lo
            self.values = self._rows(j_lo, j_hi + 1)
            return
        if j_lo < self.j0:
            low = self._rows(j_lo, self.j0)
            self.values = np.concatenate([low, self.values])
            self.j0 = j_lo
        top = self.j0 + self.values.shape[0] - 1
        if j_hi > top:
            high = self._rows(top + 1, j_hi + 1)
            self.values = np.concatenate([self.values, high])

    def lookup(self, x, theta):
        """Bilinear interpolation in (ln x, theta): ndarray shape (len(orders), N)."""
        u = np.log(x) / _LOG_X_STEP - self.j0
        # np.minimum/np.maximum: np.clip's wrapper costs more than the lookup on one particle
        i = np.minimum(np.maximum(np.floor(u).astype(int), 0), self.values.shape[0] - 2)
        fu = (u - i)[:, None]
        grid = self.theta_grid
        v = (theta - grid[0]) / (grid[1] - grid[0])
        j = np.minimum(np.maximum(np.floor(v).astype(int), 0), grid.size - 2)
        fv = (v - j)[:, None]
        val = self.values
        lower = val[i, :, j] * (1.0 - fv) + val[i, :, j + 1] * fv
        upper = val[i + 1, :, j] * (1.0 - fv) + val[i + 1, :, j + 1] * fv
        return (lower * (1.0 - fu) + upper * fu).T


# largest size parameter the Mie/Debye oracles validate (tests/test_scattering_*)
_X_MAX = 20000.0

# smallest size parameter of the glare-point picture: geometric optics needs a sphere many
# wavelengths across (below, the Debye-over-GO correction grows as 1 / x and a femtometre
# sphere would shine like a micrometre one)
_X_MIN = 10.0


def _check_size(x, wavelength, n_medium):
    """Raise ValueError unless every size parameter ``x`` lies in [_X_MIN, _X_MAX]."""
    per_x = wavelength / (math.pi * n_medium)
    if x.max() > _X_MAX:
        raise ValueError(f"d gives a size parameter pi d n / lambda up to {x.max():.4g}; "
                         f"the model is validated up to {_X_MAX:g} (d <= {_X_MAX * per_x:.4g} m)")
    if x.min() < _X_MIN:
        raise ValueError(f"d gives a size parameter pi d n / lambda down to {x.min():.4g}; glare points are "
                         f"geometric optics, from {_X_MIN:g} (d >= {_X_MIN * per_x:.4g} m)")

_TABLES = {}


def clear_cache():
    """Drop every cached correction table (they are rebuilt lazily).

    Examples
    --------
    >>> from ipicl.scattering import clear_cache
    >>> clear_cache()
    """
    _TABLES.clear()
    _emitter_table_memo.cache_clear()


def emitter_table(system, d, theta, orders=(0, 1, 2), threshold=1e-3):
    """Glare points of N particles at once: positions and amplitudes, padded to a common width.

    Positions and phases come from the exact GO formulas for each particle; the Debye magnitude
    correction C_p is interpolated bilinearly in (ln x, theta) from a table cached per
    (relative_index, polarisation, orders) and grown lazily to cover the requested sizes
    (grid: 8 points per octave of x, 1 degree in theta, 0.05 degree within 3 degrees of an edge
    of a ray family: the critical angle, grazing refraction, a rainbow).

    Parameters
    ----------
    system : object
        Duck-typed optical system, see :func:`glare_points`.
    d : array_like of float, shape (N,)
        Particle diameters in metres, each with a size parameter ``pi d n_medium / wavelength``
        in [10, 20000].
    theta : float or array_like of float, shape (N,)
        Scattering angle of each particle in radians, in [0, pi].
    orders : sequence of int
        Ray orders p to include.
    threshold : float
        Glare points weaker than threshold times the particle's strongest |amplitude| are
        marked invalid; >= 0.

    Returns
    -------
    w : ndarray of float64, shape (N, G)
        Normalised positions (emitter at x_p + w d / 2 along e_theta); 0 for padding.
    amplitude : ndarray of complex128, shape (N, G)
        B&H-convention amplitudes; 0 for padding.
    valid : ndarray of bool, shape (N, G)
        False for padding and for glare points below the threshold.  G is the largest number
        of valid glare points of any particle; valid entries come first in each row.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> from ipicl.scattering import emitter_table
    >>> droplet = SimpleNamespace(wavelength=532e-9, n_medium=1.0, relative_index=1.333,
    ...                           scattering_angle=np.radians(60.0), polarisation="perpendicular")
    >>> w, amp, valid = emitter_table(droplet, [50e-6, 60e-6], np.radians([60.0, 62.0]))
    >>> w.shape, bool(valid.all())
    ((2, 2), True)
    """
    wavelength, n_medium, m, pol = _system_parameters(system)
    d = _validate.diameters(d)
    theta = _validate.angles(theta)
    if theta.size == 1 and d.size > 1:
        theta = np.full(d.size, theta[0])
    if theta.size != d.size:
        raise ValueError(f"theta must have one angle per diameter: {theta.size} angles for {d.size} diameters")
    orders = _validate.orders(orders)
    threshold = float(threshold)
    if not math.isfinite(threshold) or threshold < 0.0:
        raise ValueError(f"threshold must be finite and >= 0, got {threshold!r}")
    x = (math.pi * n_medium / wavelength) * d
    if x.size == 0:
        return np.zeros((0, 0)), np.zeros((0, 0), np.complex128), np.zeros((0, 0), bool)
    _check_size(x, wavelength, n_medium)
    if x.size <= 8:
        # an optimiser evaluates the same particle in several functionals: memoise small calls
        out = _emitter_table_memo(m, pol, orders, threshold, x.tobytes(), theta.tobytes())
        return tuple(a.copy() for a in out)
    return _emitter_table(m, pol, orders, threshold, x, theta)


@functools.lru_cache(maxsize=512)
def _emitter_table_memo(m, pol, orders, threshold, x_bytes, theta_bytes):
    return _emitter_table(m, pol, orders, threshold, np.frombuffer(x_bytes), np.frombuffer(theta_bytes))


@functools.lru_cache(maxsize=64)
def _order_rows(m, orders):
    """Row of ``orders`` (the correction table's order axis) of each ray family, read-only."""
    rows = np.array([orders.index(int(p)) for p in _family_columns(m, orders)[0][:, 0]])
    rows.setflags(write=False)
    return rows


def _edge_tables(m, pol, orders):
    """Fine correction tables around every edge of the families' angle ranges inside (0, pi)."""
    edges = sorted({t for fam in _families(m, orders) for t in fam.theta_range if 0.0 < t < math.pi})
    tables = []
    for edge in edges:
        lo, hi = max(0.0, edge - _EDGE_ZONE), min(math.pi, edge + _EDGE_ZONE)
        grid = np.linspace(lo, hi, int(math.ceil((hi - lo) / _EDGE_STEP)) + 1)
        tables.append(_CorrectionTable(m, pol, orders, grid))
    return tables


def _emitter_table(m, pol, orders, threshold, x, theta):
    key = (m, pol, orders)
    table = _TABLES.get(key)
    if table is None:
        table = _TABLES[key] = (_CorrectionTable(m, pol, orders), _edge_tables(m, pol, orders))
    coarse, fine = table
    coarse.ensure(float(x.min()), float(x.max()))
    corr = coarse.lookup(x, theta)
    for edge in fine:
        near = (theta >= edge.theta_grid[0]) & (theta <= edge.theta_grid[-1])
        if near.any():
            edge.ensure(float(x[near].min()), float(x[near].max()))
            corr[:, near] = edge.lookup(x[near], theta[near])
    rays = _traced(m, theta, orders)
    go = _go_amplitudes(m, x[None, :], rays, pol, *_family_columns(m, orders)[1:])
    amp = go * corr[_order_rows(m, orders)]
    mag = np.abs(amp)
    strongest = mag.max(axis=0)
    valid = rays.exists & (mag > 0.0) & (mag >= threshold * strongest)
    if x.size == 1:
        # one particle (every evaluation of a fit): the valid rays in their order, no sorting
        keep = np.flatnonzero(valid[:, 0])
        return rays.w[keep, 0][None, :], amp[keep, 0][None, :], np.ones((1, keep.size), bool)
    order = np.argsort(~valid, axis=0, kind="stable")
    g = int(valid.sum(axis=0).max()) if valid.size else 0
    order = order[:g]
    valid_c = np.take_along_axis(valid, order, axis=0)
    w_c = np.where(valid_c, np.take_along_axis(rays.w, order, axis=0), 0.0)
    amp_c = np.where(valid_c, np.take_along_axis(amp, order, axis=0), 0.0)
    return np.ascontiguousarray(w_c.T), np.ascontiguousarray(amp_c.T), np.ascontiguousarray(valid_c.T)
