"""Input checks shared by the scattering modules: one place for the messages."""

import math

import numpy as np

__all__ = []


def relative_index(m, name="m"):
    """Return m as a float, or raise ValueError unless it is finite, > 0 and != 1."""
    try:
        value = float(m)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number > 0 and != 1, got {m!r}") from None
    if not math.isfinite(value) or value <= 0.0 or value == 1.0:
        raise ValueError(f"{name} must be a finite real number > 0 and != 1 (tested range 0.5-2.0), got {m!r}")
    return value


def size_parameter(x, name="x"):
    """Return x as a float, or raise ValueError unless it is finite and > 0."""
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number > 0, got {x!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be finite and > 0 (tested up to 20000), got {x!r}")
    return value


def angles(theta, name="theta"):
    """Return theta as a 1-D float64 array (radians), or raise ValueError unless all lie in [0, pi]."""
    try:
        values = np.atleast_1d(np.asarray(theta, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be real angles in radians, in [0, pi]") from None
    if values.ndim != 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {values.shape}")
    # one pass: NaN fails both comparisons, +-inf one of them
    if not ((values >= 0.0) & (values <= np.pi)).all():
        raise ValueError(f"{name} must be finite and in [0, pi] radians")
    return values


def diameters(d, name="d"):
    """Return d as a 1-D float64 array (metres), or raise ValueError unless all are finite and > 0."""
    try:
        values = np.atleast_1d(np.asarray(d, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be real diameters in metres, > 0") from None
    if values.ndim != 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {values.shape}")
    if not ((values > 0.0) & (values < np.inf)).all():
        raise ValueError(f"{name} must be finite and > 0 metres")
    return values


def orders(p, name="orders"):
    """Return the Debye/ray orders as a sorted tuple of distinct ints >= 0."""
    if type(p) is tuple and p and all(type(v) is int for v in p) and p[0] >= 0 and all(
            a < b for a, b in zip(p, p[1:])):
        # already in the returned form (every internal caller passes one): skip the set and sort
        return p
    try:
        values = tuple(sorted({int(v) for v in np.atleast_1d(p)}))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be integers >= 0, got {p!r}") from None
    if not values or values[0] < 0 or any(float(v) != int(v) for v in np.atleast_1d(p)):
        raise ValueError(f"{name} must be a non-empty set of integers >= 0, got {p!r}")
    return values


def polarisation(pol, name="polarisation"):
    """Return 'perpendicular' or 'parallel', or raise ValueError."""
    if pol not in ("perpendicular", "parallel"):
        raise ValueError(f"{name} must be 'perpendicular' (S1) or 'parallel' (S2), got {pol!r}")
    return pol


def positive(value, name):
    """Return value as a float, or raise ValueError unless it is finite and > 0."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number > 0, got {value!r}") from None
    if not math.isfinite(out) or out <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return out
