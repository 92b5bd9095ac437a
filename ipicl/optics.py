"""Paraxial optics of an IPI/DPTV camera: ray-transfer matrices and the optical system.

Convention (stated once, used everywhere): rays are ``(height, reduced angle)`` with the reduced
angle ``n * u`` (``n`` the refractive index where the ray is, ``u`` its real angle in radians).
Then free propagation over a thickness ``t`` in a medium of index ``n`` is ``[[1, t/n], [0, 1]]``,
a flat interface is the identity, and ``B`` elements are *reduced* distances (sum of ``t/n``).
The Huygens-Fresnel (Collins) integral and the fringe relation of the paper (eq. 1, 14) take these
reduced ``B`` together with the *vacuum* wavelength. Using real-angle matrices instead would make
``B`` differ by the index of the particle's medium (a factor 1.333 in water).

Coordinates: ``x``, ``y`` transverse, ``z`` along the optical axis measured from the focal plane,
positive away from the camera, all in metres. The aperture sits at the thin lens.
"""

from dataclasses import dataclass, field
import math
import numbers

import numpy as np

__all__ = [
    "propagation",
    "interface",
    "thin_lens",
    "Layer",
    "OpticalSystem",
    "aliasing_limit",
]


def propagation(thickness, n=1.0):
    """Ray-transfer matrix of free propagation, reduced-angle convention.

    Parameters
    ----------
    thickness : float or ndarray
        Geometric distance travelled (m).
    n : float
        Refractive index of the medium.

    Returns
    -------
    ndarray of shape (..., 2, 2)

    Examples
    --------
    >>> float(propagation(0.1, 1.333)[0, 1])  # reduced distance t/n
    0.07501875468867217
    """
    t = np.asarray(thickness, dtype=np.float64)
    m = np.zeros(t.shape + (2, 2))
    m[..., 0, 0] = 1.0
    m[..., 1, 1] = 1.0
    m[..., 0, 1] = t / n
    return m


def interface(n1, n2):
    """Flat interface from index ``n1`` to ``n2``: the identity for reduced angles.

    Parameters
    ----------
    n1, n2 : float
        Refractive indices before and after the interface.

    Returns
    -------
    ndarray of shape (2, 2)

    Examples
    --------
    >>> interface(1.333, 1.5)
    array([[1., 0.],
           [0., 1.]])
    """
    _positive("n1", n1)
    _positive("n2", n2)
    return np.eye(2)


def thin_lens(focal_length):
    """Ray-transfer matrix of a thin lens in air.

    Parameters
    ----------
    focal_length : float
        Focal length (m), non-zero.

    Returns
    -------
    ndarray of shape (2, 2)

    Examples
    --------
    >>> thin_lens(0.1)
    array([[  1.,   0.],
           [-10.,   1.]])
    """
    f = float(focal_length)
    if not math.isfinite(f) or f == 0.0:
        raise ValueError(f"focal_length must be finite and non-zero (m), got {focal_length!r}")
    return np.array([[1.0, 0.0], [-1.0 / f, 1.0]])


def _finite(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _positive(name, value, unit=""):
    v = _finite(name, value)
    if v <= 0:
        raise ValueError(f"{name} must be > 0{unit}, got {value!r}")
    return v


@dataclass(frozen=True)
class Layer:
    """A flat slab between the particle's medium and the lens (glass wall, air gap, ...).

    Parameters
    ----------
    thickness : float
        Geometric thickness along the axis (m), >= 0.
    n : float
        Refractive index, > 0.
    name : str
        Label for reports.
    """

    thickness: float
    n: float
    name: str = ""

    def __post_init__(self):
        t = _finite("Layer.thickness", self.thickness)
        if t < 0:
            raise ValueError(f"Layer.thickness must be >= 0 m, got {self.thickness!r}")
        object.__setattr__(self, "thickness", t)
        object.__setattr__(self, "n", _positive("Layer.n", self.n))


def _pair(name, value):
    if np.ndim(value) == 0:
        v = _positive(name, value, " m")
        return (v, v)
    values = tuple(value)
    if len(values) != 2:
        raise ValueError(f"{name} must be a number or an (x, y) pair, got {value!r}")
    return tuple(_positive(name, v, " m") for v in values)


@dataclass(frozen=True)
class OpticalSystem:
    """A single-lens camera looking through flat layers into the particle's medium.

    The focal plane (z = 0) follows from the thin-lens law: the reduced distance from the focal
    plane to the lens is ``b_f = 1 / (1/f - 1/s)``; the depth of the focal plane inside the
    particle's medium is ``focal_depth = n_medium * (b_f - sum(t_i / n_i))`` and must be > 0.

    Parameters
    ----------
    wavelength : float
        Vacuum wavelength (m), 100 nm to 20 um.
    focal_length : float or (float, float)
        Focal length of the thin lens (m); an (f_x, f_y) pair describes an astigmatic (toric)
        lens. For an astigmatic lens the focal plane is that of the mean power.
    aperture_diameter : float
        Diameter D_a of the circular aperture at the lens (m), at most 2 f (f-number >= 0.5).
    sensor_distance : float
        Lens to sensor distance in air (m), larger than the focal length (a real image).
    pixel_pitch : float
        Sensor pixel pitch (m), 0.1 to 100 um.
    sensor_shape : (int, int)
        Sensor size (rows, columns) in pixels.
    n_medium : float
        Refractive index of the medium the particles are in.
    layers : sequence of Layer
        Slabs from the particle's medium towards the lens (e.g. glass wall, then air).
    scattering_angle : float
        Scattering angle theta_0 on the optical axis (rad), in [0, pi].
    relative_index : float
        Relative refractive index m = n_particle / n_medium (bubbles < 1, droplets > 1), != 1.
    polarisation : {"perpendicular", "parallel"}
        Laser polarisation relative to the scattering plane (x-z plane): perpendicular uses the
        Mie amplitude S1, parallel S2.

    Examples
    --------
    >>> from ipicl.optics import OpticalSystem
    >>> s = OpticalSystem(532e-9, 0.105, 0.105 / 4, 0.200, 6.45e-6, (1024, 1280))
    >>> round(s.focal_depth * 1e3, 2)   # single lens, air: focal plane 221.05 mm
    221.05
    """

    wavelength: float
    focal_length: object
    aperture_diameter: float
    sensor_distance: float
    pixel_pitch: float
    sensor_shape: tuple
    n_medium: float = 1.0
    layers: tuple = ()
    scattering_angle: float = math.radians(90.0)
    relative_index: float = 1.333
    polarisation: str = "perpendicular"
    _b_focus: tuple = field(init=False, repr=False, compare=False)
    _b_layers: float = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        lam = _positive("wavelength", self.wavelength, " m")
        if not 1e-7 <= lam <= 2e-5:
            raise ValueError(f"wavelength must be in [100 nm, 20 um] (vacuum, metres), got {lam!r}")
        object.__setattr__(self, "wavelength", lam)
        f = _pair("focal_length", self.focal_length)
        object.__setattr__(self, "focal_length", f if f[0] != f[1] else f[0])
        da = _positive("aperture_diameter", self.aperture_diameter, " m")
        if da > 2 * min(f):
            raise ValueError(
                f"aperture_diameter must be <= 2 * focal_length = {2 * min(f)!r} m "
                f"(f-number >= 0.5), got {da!r}")
        object.__setattr__(self, "aperture_diameter", da)
        s = _positive("sensor_distance", self.sensor_distance, " m")
        if s <= max(f):
            raise ValueError(
                f"sensor_distance must be > focal_length = {max(f)!r} m for a real image, got {s!r}")
        object.__setattr__(self, "sensor_distance", s)
        p = _positive("pixel_pitch", self.pixel_pitch, " m")
        if not 1e-7 <= p <= 1e-4:
            raise ValueError(f"pixel_pitch must be in [0.1, 100] um (metres), got {p!r}")
        object.__setattr__(self, "pixel_pitch", p)
        shape = _pixel_pair(self.sensor_shape)
        if shape is None:
            raise ValueError(f"sensor_shape must be two positive integers (rows, cols), got {self.sensor_shape!r}")
        object.__setattr__(self, "sensor_shape", tuple(int(v) for v in shape))
        object.__setattr__(self, "n_medium", _positive("n_medium", self.n_medium))
        if isinstance(self.layers, (str, bytes)) or not hasattr(self.layers, "__iter__"):
            raise ValueError(f"layers must be a sequence of Layer objects (medium to lens), got {self.layers!r}")
        layers = tuple(self.layers)
        for layer in layers:
            if not isinstance(layer, Layer):
                raise ValueError(f"layers must hold Layer objects, got {layer!r}")
        object.__setattr__(self, "layers", layers)
        th = _finite("scattering_angle", self.scattering_angle)
        if not 0.0 <= th <= math.pi:
            raise ValueError(f"scattering_angle must be in [0, pi] rad, got {th!r}")
        object.__setattr__(self, "scattering_angle", th)
        m = _positive("relative_index", self.relative_index)
        if abs(m - 1.0) < 1e-6:
            raise ValueError(f"relative_index must differ from 1 (no scattering contrast), got {m!r}")
        object.__setattr__(self, "relative_index", m)
        if not isinstance(self.polarisation, str) or self.polarisation not in ("perpendicular", "parallel"):
            raise ValueError(f"polarisation must be 'perpendicular' or 'parallel', got {self.polarisation!r}")
        b_layers = sum(layer.thickness / layer.n for layer in layers)
        power = 0.5 * (1.0 / f[0] + 1.0 / f[1])
        b_f = 1.0 / (power - 1.0 / s)
        if b_f - b_layers <= 0:
            raise ValueError(
                "layers are thicker than the distance to the focal plane: the focal plane would lie "
                f"outside the particle's medium (reduced distances: focus {b_f!r} m, layers {b_layers!r} m)")
        object.__setattr__(self, "_b_focus", b_f)
        object.__setattr__(self, "_b_layers", b_layers)

    # ---------------------------------------------------------------- matrices
    @property
    def focal_lengths(self):
        """(f_x, f_y) focal lengths (m)."""
        f = self.focal_length
        return (f, f) if np.ndim(f) == 0 else tuple(f)

    @property
    def astigmatic(self):
        """True when the x and y systems differ."""
        fx, fy = self.focal_lengths
        return fx != fy

    @property
    def focal_depth(self):
        """Depth of the focal plane in the particle's medium, from its last interface (m)."""
        return self.n_medium * (self._b_focus - self._b_layers)

    def _check_z(self, z):
        z = np.asarray(z, dtype=np.float64)
        # one pass on the hot path (NaN fails the comparisons); the message is picked on failure
        if not ((z > -self.focal_depth) & (z < np.inf)).all():
            if not np.all(np.isfinite(z)):
                raise ValueError("z must be finite (metres from the focal plane)")
            raise ValueError(
                f"z must be > -focal_depth = {-self.focal_depth!r} m (the particle must be in its medium)")
        return z

    def b1(self, z):
        """Reduced particle-to-lens distance B_1(z) (m), same for x and y.

        Parameters
        ----------
        z : float or ndarray
            Distance from the focal plane (m), positive away from the camera.

        Returns
        -------
        ndarray, shape of ``z``
        """
        z = self._check_z(z)
        return self._b_focus + z / self.n_medium

    def _paraxial(self, z):
        """``B_1(z)`` and ``B_tot(z)`` in x and y from one validation of z (the renderer's hot path).

        ``M1 = thin_lens(f) @ propagation(B_1) = [[1, B_1], [-1/f, 1 - B_1/f]]``, so ``A_1 = 1``
        and ``B_tot = B_1 + s (1 - B_1 / f)`` with ``s`` the sensor distance: the closed forms of
        :meth:`m1` and :meth:`b_tot`.
        """
        z = self._check_z(z)
        b1 = self._b_focus + z / self.n_medium
        s = self.sensor_distance
        fx, fy = self.focal_lengths
        return b1, b1 + s * (1.0 - b1 / fx), b1 + s * (1.0 - b1 / fy)

    def m1(self, z, axis="x"):
        """Particle plane to aperture/lens plane, lens included: ``M_lens @ M_propagation``.

        Parameters
        ----------
        z : float or ndarray
            Distance from the focal plane (m).
        axis : {"x", "y"}

        Returns
        -------
        ndarray of shape (..., 2, 2)
        """
        f = self.focal_lengths[_axis_index(axis)]
        return thin_lens(f) @ propagation(self.b1(z), 1.0)

    def m2(self, axis="x"):
        """Aperture/lens plane to sensor: free propagation in air.

        Returns
        -------
        ndarray of shape (2, 2)
        """
        _axis_index(axis)
        return propagation(self.sensor_distance, 1.0)

    def abcd(self, z, axis="x"):
        """Total ray-transfer matrix, particle plane to sensor, ``M2 @ M1(z)``.

        Parameters
        ----------
        z : float or ndarray
            Distance from the focal plane (m).
        axis : {"x", "y"}

        Returns
        -------
        ndarray of shape (..., 2, 2)

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> bool(abs(s.abcd(0.0)[0, 1]) < 1e-12)   # B_tot = 0 in focus
        True
        """
        return self.m2(axis) @ self.m1(z, axis)

    def b_tot(self, z, axis="x"):
        """B element of the total matrix (m, reduced): the amount of defocus."""
        return self.abcd(z, axis)[..., 0, 1]

    # ---------------------------------------------------------- closed forms
    @property
    def magnification(self):
        """Lateral magnification at focus, A_tot(0) = -s / b_f (negative: the image is inverted)."""
        return -self.sensor_distance / self._b_focus

    @property
    def object_pixel_size(self):
        """Size of one pixel projected into the focal plane (m)."""
        return self.pixel_pitch / abs(self.magnification)

    def d_pi_xy(self, z):
        """Geometric PI diameters on the sensor along x and y, ``D_a |B_tot / B_1|`` (m).

        Returns
        -------
        (ndarray, ndarray), each the shape of ``z``
        """
        b1 = self.b1(z)
        return tuple(self.aperture_diameter * np.abs(self.b_tot(z, a) / b1) for a in ("x", "y"))

    def d_pi(self, z):
        """Geometric particle-image diameter on the sensor (m), paper eq. 4 generalised.

        ``d_PI = D_a |B_tot(z) / B_1(z)|``; for an astigmatic system the mean of the x and y
        diameters.

        Parameters
        ----------
        z : float or ndarray
            Distance from the focal plane (m).

        Returns
        -------
        float or ndarray, metres on the sensor

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> round(float(s.d_pi(4e-3) / s.pixel_pitch))   # pixels at z = 4 mm
        59
        """
        dx, dy = self.d_pi_xy(z)
        out = 0.5 * (dx + dy)
        return out if np.ndim(out) else float(out)

    def z_from_d_pi(self, d_pi, side=1):
        """Invert :meth:`d_pi` on one side of focus.

        Parameters
        ----------
        d_pi : float or ndarray
            PI diameter on the sensor (m), >= 0 and below the largest diameter reachable on that
            side (``D_a * s / b_f`` beyond focus); for an astigmatic system above the mean
            diameter at the farther focus on that side (nearer focus it does not fix z).
        side : {1, -1}
            1: beyond the focal plane (z > 0, away from the camera); -1: in front (z < 0).

        Returns
        -------
        float or ndarray, metres

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> round(s.z_from_d_pi(s.d_pi(4e-3)) * 1e3, 9)
        4.0
        """
        if side not in (1, -1):
            raise ValueError(f"side must be 1 (z > 0) or -1 (z < 0), got {side!r}")
        d = np.asarray(d_pi, dtype=np.float64)
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise ValueError("d_pi must be finite and >= 0 (metres on the sensor)")
        if d.size == 0:
            return d.copy()
        z_edge = self._focus_edge(side)
        d_min, d_max = self.d_pi_range(side)
        if self.astigmatic and np.any(d <= d_min * (1 + 1e-9)):
            foci = self._axis_foci()
            raise ValueError(
                f"d_pi must be > {d_min!r} m on side={side} of this astigmatic system: between "
                f"its x and y foci (z = {foci[0]!r} and {foci[1]!r} m) the mean PI diameter does not fix "
                f"z, got min {float(d.min())!r}")
        if side == 1:
            # d_pi grows towards D_a * s / b_f as z -> infinity; bisection on the monotone branch
            d_max = d_max * (1 - 1e-9)
            if np.any(d >= d_max):
                raise ValueError(f"d_pi must be < {d_max!r} m beyond focus (side=1), got max {d.max()!r}")
            lo = np.full_like(d, z_edge)
            hi = np.full_like(d, z_edge + self.n_medium * self._b_focus)
            while np.any(self.d_pi(hi) < d):
                hi = np.where(self.d_pi(hi) < d, z_edge + 4 * (hi - z_edge), hi)
        else:
            lo = np.full_like(d, _FRONT_WALL * -self.focal_depth)
            hi = np.full_like(d, z_edge)
            if np.any(d > d_max):
                raise ValueError(f"d_pi must be <= {float(d_max)!r} m in front of focus (side=-1)")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            grow = self.d_pi(mid) < d
            if side == 1:
                lo, hi = np.where(grow, mid, lo), np.where(grow, hi, mid)
            else:
                lo, hi = np.where(grow, lo, mid), np.where(grow, mid, hi)
            if np.all(hi - lo <= 1e-15 * np.maximum(1.0, np.abs(hi))):
                break
        out = 0.5 * (lo + hi)
        return float(out) if out.ndim == 0 else out

    def _focus_edge(self, side):
        """Depth (m) from which d_pi is single-valued on ``side``: 0, or for an astigmatic system
        its farther axis focus on that side (between its x and y foci the mean diameter hardly
        changes with z, so it cannot give z there)."""
        if not self.astigmatic:
            return 0.0
        foci = self._axis_foci()
        return max(0.0, *foci) if side == 1 else min(0.0, *foci)

    def d_pi_range(self, side=1):
        """PI diameters (m) that :meth:`z_from_d_pi` turns into depths on one side of focus.

        Parameters
        ----------
        side : {1, -1}
            1: beyond the focal plane (z > 0); -1: in front of it (z < 0).

        Returns
        -------
        (float, float)
            Lowest and highest PI diameter on the sensor (m): from 0 (an astigmatic system: its
            diameter at the farther axis focus on that side, excluded) to ``D_a s / b_f``, which
            the PI approaches as z grows (excluded), or in front of focus to the PI of a particle
            at the medium's wall.

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> low, high = s.d_pi_range()
        >>> low, round(high / s.pixel_pitch, 1)
        (0.0, 4139.5)
        """
        if side not in (1, -1):
            raise ValueError(f"side must be 1 (z > 0) or -1 (z < 0), got {side!r}")
        low = self.d_pi(self._focus_edge(side)) if self.astigmatic else 0.0
        if side == 1:
            return low, self.aperture_diameter * self.sensor_distance / self._b_focus
        return low, self.d_pi(_FRONT_WALL * -self.focal_depth)

    def _axis_foci(self):
        """Depths (m) where the x and the y PI diameters vanish, ``B_tot = 0`` per axis: with
        ``B_tot = B_1 + s (1 - B_1 / f)``, at ``B_1 = s f / (s - f)``."""
        s = self.sensor_distance
        return tuple(self.n_medium * (s * f / (s - f) - self._b_focus) for f in self.focal_lengths)

    def dz_per_pixel(self, z):
        """Change of z per pixel of PI diameter at depth z (m per pixel).

        Parameters
        ----------
        z : float or ndarray
            Distance from the focal plane (m), not at focus.

        Returns
        -------
        float or ndarray
        """
        z = np.asarray(z, dtype=np.float64)
        h = 1e-7
        if np.any(np.abs(z) <= 10 * h):
            raise ValueError("z must be at least 1 um away from focus: d_PI has a kink at z = 0")
        slope = (self.d_pi(z + h) - self.d_pi(z - h)) / (2 * h)
        out = self.pixel_pitch / np.abs(slope)
        return float(out) if np.ndim(out) == 0 else out

    def scattering_angle_at(self, x, z):
        """Scattering angle of a particle off the axis (rad), paper section 3.1.

        ``theta = theta_0 + atan(x / (n_medium * B_1(z)))``: the line of sight to the lens centre
        tilts with ``x``; for a camera in air this is ``theta_0 + atan(x / (z_P2F + z))``.

        Parameters
        ----------
        x : float or ndarray
            Particle position along the scattering-plane direction (m).
        z : float or ndarray
            Distance from the focal plane (m).

        Returns
        -------
        ndarray
        """
        x = np.asarray(x, dtype=np.float64)
        return self.scattering_angle + np.arctan(x / (self.n_medium * self.b1(z)))

    # ------------------------------------------------------- pixel mapping
    def _frame_shape(self, shape):
        if shape is None:
            return self.sensor_shape
        if type(shape) is tuple and len(shape) == 2 and all(type(v) is int and v > 0 for v in shape):
            # the form this returns (the renderer passes it back in): nothing to convert
            return shape
        pair = _pixel_pair(shape)
        if pair is None:
            raise ValueError(f"shape must be two positive integers (rows, cols), got {shape!r}")
        return pair

    def axis_pixel(self, shape=None):
        """Pixel coordinates (col, row) of the optical axis in a frame of ``shape`` (its centre)."""
        rows, cols = self._frame_shape(shape)
        return (0.5 * (cols - 1), 0.5 * (rows - 1))

    def sensor_sign(self):
        """+1 or -1: sensor coordinate = sign * (pixel offset * pitch), so columns grow with +x."""
        return -1.0 if self.magnification < 0 else 1.0

    def to_pixels(self, x, y, z, shape=None):
        """Particle position (m) to the PI centre in pixel coordinates (col, row).

        The PI centre is where the chief ray through the aperture centre meets the sensor,
        ``-B_2 x / B_1(z)``; columns grow with +x and rows with +y, and a frame of a smaller
        ``shape`` is a crop of the sensor centred on the optical axis.

        Parameters
        ----------
        x, y : float or ndarray
            Transverse position (m).
        z : float or ndarray
            Distance from the focal plane (m).
        shape : (int, int), optional
            Frame shape (rows, cols); the sensor's by default.

        Returns
        -------
        (col, row) : ndarrays

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> col, row = s.to_pixels(0.0, 0.0, 2e-3)
        >>> float(col), float(row)
        (695.5, 519.5)
        """
        _check_finite("x", x)
        _check_finite("y", y)
        return self._pixels(x, y, self.b1(z), shape)

    def _pixels(self, x, y, b1, shape=None):
        """:meth:`to_pixels` from ``B_1(z)`` already at hand (the renderer's hot path)."""
        c0, r0 = self.axis_pixel(shape)
        scale = self.sensor_sign() * self.sensor_distance / self.pixel_pitch / b1
        col = c0 - scale * np.asarray(x, dtype=np.float64)
        row = r0 - scale * np.asarray(y, dtype=np.float64)
        return col, row

    def from_pixels(self, col, row, z, shape=None):
        """Inverse of :meth:`to_pixels`: PI centre (col, row) at depth z to particle (x, y) in metres.

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> x, y = s.from_pixels(*s.to_pixels(1e-3, -2e-4, 3e-3), 3e-3)
        >>> round(float(x), 12), round(float(y), 12)
        (0.001, -0.0002)
        """
        _check_finite("col", col)
        _check_finite("row", row)
        c0, r0 = self.axis_pixel(shape)
        scale = self.sensor_sign() * self.sensor_distance / self.pixel_pitch / self.b1(z)
        x = -(np.asarray(col, dtype=np.float64) - c0) / scale
        y = -(np.asarray(row, dtype=np.float64) - r0) / scale
        return x, y

    def describe(self):
        """Derived numbers as (label, value, unit) rows, for reports and ``ipicl system show``."""
        rows = [
            ("focal plane depth in medium", self.focal_depth * 1e3, "mm"),
            ("magnification at focus", self.magnification, ""),
            ("object-space pixel size", self.object_pixel_size * 1e6, "um"),
            ("f-number", min(self.focal_lengths) / self.aperture_diameter, ""),
        ]
        for z in (1e-3, 4e-3, 8e-3):
            rows.append((f"d_PI at z = {z * 1e3:g} mm", self.d_pi(z) / self.pixel_pitch, "px"))
            rows.append((f"dz per px of d_PI at z = {z * 1e3:g} mm", self.dz_per_pixel(z) * 1e6, "um"))
        # set-ups differ by orders of magnitude in depth (a far camera's PIs of 60 px lie 26 mm from
        # focus): the depths of given PI sizes say where this one's particles are
        for z in self.depths_of_pi_sizes():
            n = self.d_pi(z) / self.pixel_pitch
            rows.append((f"z where d_PI = {n:.0f} px", z * 1e3, "mm"))
            rows.append((f"dz per px of d_PI at {n:.0f} px", self.dz_per_pixel(z) * 1e6, "um"))
        return rows

    def depths_of_pi_sizes(self, sizes_px=(16, 64, 256)):
        """Depths beyond focus (m) where the PI is ``sizes_px`` pixels across, for those this system
        reaches (an astigmatic system: only sizes beyond both foci).

        Parameters
        ----------
        sizes_px : sequence of float
            PI diameters (pixels).

        Returns
        -------
        list of float
            z (m), one per reachable size, in the order given.

        Raises
        ------
        ValueError
            If a size is not a finite number > 0.

        Examples
        --------
        >>> from ipicl import presets
        >>> s = presets.bubble_tank()
        >>> [round(s.d_pi(z) / s.pixel_pitch) for z in s.depths_of_pi_sizes()]
        [16, 64, 256]
        """
        sizes = np.atleast_1d(np.asarray(sizes_px, dtype=np.float64))
        if sizes.ndim != 1 or not np.all(np.isfinite(sizes) & (sizes > 0)):
            raise ValueError(f"sizes_px must be finite PI diameters > 0 (pixels), got {sizes_px!r}")
        low, high = self.d_pi_range(1)
        d = sizes * self.pixel_pitch
        # larger than any depth gives, or at or between an astigmatic system's foci: not reached
        reached = d[(d > low * (1 + 1e-9)) & (d < high * (1 - 1e-9))]
        return [float(z) for z in np.atleast_1d(self.z_from_d_pi(reached))]


#: Fraction of the focal depth at which the front of the medium (its wall) is taken: the depth
#: just inside it, where the PI in front of focus is largest.
_FRONT_WALL = 1 - 1e-12


def _pixel_pair(value):
    """``value`` as (int, int) of two positive whole numbers (not bools), or None."""
    try:
        pair = tuple(value)
    except TypeError:
        return None
    if len(pair) != 2:
        return None
    for v in pair:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            return None
        if not (math.isfinite(v) and v > 0 and int(v) == v):
            return None
    return tuple(int(v) for v in pair)


def _check_finite(name, value):
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} must be finite")


def _axis_index(axis):
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    return 0 if axis == "x" else 1


def aliasing_limit(system, z=None, d=None, orders=(0, 1, 2)):
    """Where the fringes of a PI reach the sensor's Nyquist limit.

    Two glare points ``d/2 * dw`` apart give fringes of ``d dw / (2 lambda |B_tot(z)|)`` cycles
    per metre on the sensor (paper eq. 1-2, reduced ``B``, vacuum wavelength); aliasing starts when
    that exceeds ``1 / (2 pitch)``. ``dw`` is the largest glare-point separation at the system's
    scattering angle.

    Parameters
    ----------
    system : OpticalSystem
    z : float or ndarray, optional
        Depth (m): returns the largest diameter (m) without aliasing there.
    d : float or ndarray, optional
        Diameter (m): returns the smallest |z| (m, beyond focus) without aliasing for it.
    orders : tuple of int
        Scattering orders that form glare points.

    Returns
    -------
    float or ndarray

    Examples
    --------
    >>> from ipicl import presets
    >>> from ipicl.optics import aliasing_limit
    >>> s = presets.bubble_tank()
    >>> d = aliasing_limit(s, z=4e-3)
    >>> abs(aliasing_limit(s, d=d) - 4e-3) < 1e-9
    True
    """
    from .scattering.geometric import fringe_separation

    if (z is None) == (d is None):
        raise ValueError("give exactly one of z (metres) or d (metres)")
    dw = float(fringe_separation(system.relative_index, system.scattering_angle, orders))
    if dw <= 0:
        raise ValueError("fewer than two glare points at this scattering angle: no fringes, no aliasing limit")
    nyquist = 1.0 / (2.0 * system.pixel_pitch)
    if z is not None:
        bt = np.abs(system.b_tot(z))
        out = 2.0 * system.wavelength * bt * nyquist / dw
        return float(out) if np.ndim(out) == 0 else out
    dd = np.asarray(d, dtype=np.float64)
    if not np.all(np.isfinite(dd)) or np.any(dd <= 0):
        raise ValueError("d must be finite and > 0 (metres)")
    bt_needed = dd * dw / (2.0 * system.wavelength * nyquist)
    # beyond focus B_tot(z) = B_tot(0) + slope * z with slope = (1 - s/f_x) / n_medium < 0
    slope = (1.0 - system.sensor_distance / system.focal_lengths[0]) / system.n_medium
    out = (bt_needed + float(system.b_tot(0.0))) / (-slope)
    return float(out) if np.ndim(out) == 0 else out
