"""What is in front of the camera: tracers (single emitters) and particles (glare-point emitters).

Both turn into :class:`Emitters`, the renderer's input: point sources in the particle's medium
with a position (m), a complex amplitude and a group (the particle they belong to).

Particles: the laser travels in the x-z plane at ``theta_0`` to the line of sight, along
``(sin theta_0, 0, -cos theta_0)`` (z points away from the camera), so the scattering angle of a
particle grows with x (``OpticalSystem.scattering_angle_at``) and the direction e_theta in which
the viewing direction turns as theta grows is -x. Each bubble or droplet contributes its glare
points (:mod:`ipicl.scattering`, positions ``w`` along e_theta in radii) at ``x_p - w d / 2``,
in the plane through the particle centre, with the glare-point amplitude times the phase of the
illuminating wave at the particle, ``k n (x sin theta_0 - z cos theta_0)`` (~1e5 rad), which is
reduced modulo 2 pi in float64 here.
"""

from dataclasses import dataclass
import math

import numpy as np

__all__ = ["Tracers", "Particles", "Emitters"]


def _column(name, value, n=None, dtype=np.float64):
    if isinstance(value, float) and dtype is np.float64:
        # a scalar (an optimiser's parameter): the checks below reduce to this one
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite (no NaN or inf)")
        arr = np.array([value], dtype=np.float64)
        return arr if n is None or n == 1 else np.repeat(arr, n)
    arr = np.atleast_1d(np.asarray(value))
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {arr.shape}")
    if arr.dtype.kind not in "biufc":
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    if np.dtype(dtype).kind != "c" and arr.dtype.kind == "c":
        raise ValueError(f"{name} must be real, got complex values")
    arr = arr.astype(dtype)
    if n is not None and arr.size not in (1, n):
        raise ValueError(f"{name} has {arr.size} values, expected 1 or {n}")
    if n is not None and arr.size == 1:
        arr = np.repeat(arr, n)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


@dataclass(frozen=True, eq=False)
class Emitters:
    """Point emitters, the renderer's input.

    Parameters
    ----------
    x, y, z : ndarray of shape (E,)
        Position (m): transverse, and distance from the focal plane (positive away from the camera).
    amplitude : ndarray of shape (E,), complex
        Complex source amplitude (dimensionless: a glare point's scattering amplitude S).
    group : ndarray of shape (E,), int
        Index of the particle (or tracer) each emitter belongs to.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    amplitude: np.ndarray
    group: np.ndarray

    def __post_init__(self):
        x = _column("x", self.x)
        n = x.size
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", _column("y", self.y, n))
        object.__setattr__(self, "z", _column("z", self.z, n))
        object.__setattr__(self, "amplitude", _column("amplitude", self.amplitude, n, np.complex128))
        group = np.atleast_1d(np.asarray(self.group))
        if group.size and (group.dtype.kind not in "iu" and not np.all(np.mod(group, 1) == 0)):
            raise ValueError("group must hold integers (particle indices)")
        object.__setattr__(self, "group", _column("group", group, n, np.int64))

    @classmethod
    def _built(cls, x, y, z, amplitude, group):
        """Emitters of arrays the package has just built: 1-D, one length, float64 / complex128 /
        int64 and finite by construction, so neither checked nor copied (the renderer's hot path)."""
        em = object.__new__(cls)
        for name, value in zip(("x", "y", "z", "amplitude", "group"), (x, y, z, amplitude, group)):
            object.__setattr__(em, name, value)
        return em

    def __len__(self):
        return self.x.size

    def emitters(self, system):
        """Identity: already emitters."""
        return self


@dataclass(frozen=True, eq=False)
class Tracers:
    """Single point emitters (DPTV tracer particles).

    Parameters
    ----------
    x, y : float or ndarray of shape (N,)
        Transverse position (m).
    z : float or ndarray of shape (N,)
        Distance from the focal plane (m), positive away from the camera.
    amplitude : complex or ndarray of shape (N,)
        Complex source amplitude (default 1).

    Examples
    --------
    >>> import ipicl
    >>> t = ipicl.Tracers([0.0, 1e-3], [0.0, 0.0], [2e-3, 4e-3])
    >>> len(t)
    2
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    amplitude: object = 1.0

    def __post_init__(self):
        x = _column("x", self.x)
        n = x.size
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", _column("y", self.y, n))
        object.__setattr__(self, "z", _column("z", self.z, n))
        object.__setattr__(self, "amplitude", _column("amplitude", self.amplitude, n, np.complex128))

    def __len__(self):
        return self.x.size

    def __getitem__(self, index):
        index = np.atleast_1d(np.arange(len(self))[index])
        return Tracers(self.x[index], self.y[index], self.z[index], self.amplitude[index])

    def emitters(self, system):
        """One emitter per tracer, group = tracer index."""
        return Emitters(self.x, self.y, self.z, self.amplitude, np.arange(len(self)))


def line_of_sight_phase(system, x, z, d, w):
    """Phase (rad, in [0, 2 pi)) of each glare point for the tilt of the particle's line of sight.

    The glare points' amplitudes are those of the scattering angle of the chief ray, and their
    offsets ``w d / 2`` lie across that ray; the emitters sit in the plane across the optical
    axis, which the chief ray crosses at ``atan(x / (n B_1(z)))``. The path difference of the tilt,
    ``k x w d / (2 B_1)`` (``k`` of vacuum, ``B_1`` reduced), puts their far field back on the
    scattering amplitude's: without it the aperture field of a particle 1 mm off the axis
    correlated 0.37-0.89 with Lorenz-Mie's (0.98 on the axis); with it 0.97-0.99
    (``tests/test_models_audit.py``).

    Parameters
    ----------
    system : OpticalSystem
    x, z, d : ndarray of shape (N,)
        Particle centres along the scattering-plane direction and from the focal plane, and
        diameters (m).
    w : ndarray of shape (N, G)
        Glare-point positions along e_theta (radii), as ``scattering.emitter_table`` gives them.

    Returns
    -------
    ndarray of shape (N, G)
    """
    k = 2 * np.pi / system.wavelength
    scale = k * x * d / (2 * system.b1(z))
    return np.mod(scale[:, None] * w, 2 * np.pi)


def illumination_phase(system, x, z):
    """Phase (rad, in [0, 2 pi)) of the illuminating wave at (x, z): ``k n (x sin theta_0 - z cos theta_0)``.

    Reduced modulo 2 pi in float64 (the argument is ~1e5 rad).

    Parameters
    ----------
    system : OpticalSystem
    x, z : float or ndarray of shape (N,)
        Particle centre (m): along the scattering-plane direction, and from the focal plane.

    Returns
    -------
    float or ndarray of shape (N,)
    """
    k_n = 2 * np.pi / system.wavelength * system.n_medium
    th0 = system.scattering_angle
    return np.mod(k_n * (x * np.sin(th0) - z * np.cos(th0)), 2 * np.pi)


@dataclass(frozen=True, eq=False)
class Particles:
    """Spherical bubbles or droplets.

    Parameters
    ----------
    x, y : float or ndarray of shape (N,)
        Centre, transverse (m); the scattering plane is x-z.
    z : float or ndarray of shape (N,)
        Centre, distance from the focal plane (m), positive away from the camera.
    d : float or ndarray of shape (N,)
        Diameter (m), > 0.

    Examples
    --------
    >>> import ipicl
    >>> p = ipicl.Particles(0.0, 0.0, 4e-3, 100e-6)
    >>> float(p.d[0])
    0.0001
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    d: np.ndarray

    def __post_init__(self):
        n = max(np.size(v) for v in (self.x, self.y, self.z, self.d))
        for name in ("x", "y", "z", "d"):
            object.__setattr__(self, name, _column(name, getattr(self, name), n))
        if (self.d <= 0).any():
            raise ValueError("d must be > 0 (particle diameter in metres)")

    @classmethod
    def _built(cls, params):
        """Particles of the rows (x, y, z, d) of a float64 array (N, 4) the package has just made
        and bounded (an optimiser's candidates): finite with d > 0 by construction, not checked."""
        params = np.asarray(params, dtype=np.float64).reshape(-1, 4)
        out = object.__new__(cls)
        for k, name in enumerate(("x", "y", "z", "d")):
            object.__setattr__(out, name, np.ascontiguousarray(params[:, k]))
        return out

    def __len__(self):
        return self.x.size

    def __getitem__(self, index):
        index = np.atleast_1d(np.arange(len(self))[index])
        return Particles(self.x[index], self.y[index], self.z[index], self.d[index])

    def emitters(self, system, orders=(0, 1, 2), threshold=1e-3):
        """Glare points of every particle as emitters (group = particle index).

        Parameters
        ----------
        system : OpticalSystem
        orders : tuple of int
            Scattering orders p that form glare points.
        threshold : float
            Glare points weaker than this fraction of the particle's strongest are skipped.

        Returns
        -------
        Emitters
        """
        from .scattering import emitter_table

        if len(self) == 0:
            empty = np.zeros(0)
            return Emitters(empty, empty, empty, empty.astype(np.complex128), empty.astype(np.int64))
        theta = system.scattering_angle_at(self.x, self.z)
        try:
            w, amp, valid = emitter_table(system, self.d, theta, orders=orders, threshold=threshold)
        except ValueError:
            # emitter_table checks the angles (on every render); which particle, and why, only here
            bad = (theta < 0) | (theta > np.pi)
            if not bad.any():
                raise
            k = int(np.argmax(bad))
            raise ValueError(
                f"particle {k} at x = {float(self.x[k])!r} m, z = {float(self.z[k])!r} m is seen at a scattering "
                f"angle of {float(theta[k])!r} rad, outside [0, pi]: with this system's scattering_angle "
                f"({system.scattering_angle!r} rad) x must keep theta_0 + atan(x / (n B_1(z))) in [0, pi]") from None
        amp = amp * np.exp(1j * (illumination_phase(system, self.x, self.z)[:, None] + line_of_sight_phase(
            system, self.x, self.z, self.d, w)))
        rows, cols = np.nonzero(valid)
        # finite: the particle's checked parameters, |w| <= 1 and amplitudes that emitter_table keeps finite
        return Emitters._built(
            self.x[rows] - w[rows, cols] * self.d[rows] / 2,
            self.y[rows],
            self.z[rows],
            amp[rows, cols],
            rows.astype(np.int64),
        )
