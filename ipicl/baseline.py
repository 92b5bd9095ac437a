"""The FFT + bounding-box (FFT+BB) sizing baseline of the paper (section 3.3).

z comes from the box's PI diameter (``system.z_from_d_pi``); the PI is averaged along its stripes
(the fringes run along the rows: the scattering plane is x-z), the 1-D signal is zero-padded ten
times and Fourier transformed, the fringe peak is located to sub-bin precision (parabola through
the log-magnitude of the three highest bins) and the diameter follows from paper eq. 1-2::

    f [cycles/m] = (d / 2) dw / (lambda |B_tot(z)|)   =>   d = 2 f lambda |B_tot(z)| / dw

with ``dw`` the separation (normalised by the radius) of the glare-point pair of the strongest
fringes, the largest ``|a_i| |a_j|``, at the system's scattering angle: with two glare points the
only pair, with more (bubbles below about 83 deg, water droplets from about 138 to 165 deg) not
necessarily the widest one. Four kernels (upper, middle and lower third of the PI, and the full
PI) give four frequencies; the spread pairs the highest frequency with the depth one pixel of PI
diameter (``dz``) further from focus and the lowest with the depth ``dz`` nearer, as in the paper.
"""

from dataclasses import dataclass

import numpy as np

from .box import Box

__all__ = ["fft_bb", "FFTBBResult", "fringe_frequency"]


@dataclass(frozen=True)
class FFTBBResult:
    """Diameter from FFT+BB.

    Attributes
    ----------
    d : float
        Diameter from the full kernel at the box's z (m), finite.
    spread : float
        Half-width of the diameter interval spanned by the four kernels and z +- dz (m), finite.
    z : float
        Depth used, from the box's PI diameter and the side of focus (m).
    frequencies : tuple of float
        Fringe frequency of the upper, middle, lower and full kernels (cycles per pixel); nan for
        a partial kernel without a fringe peak (the full kernel always has one).
    """

    d: float
    spread: float
    z: float
    frequencies: tuple

    def __iter__(self):
        return iter((self.d, self.spread))


def fringe_frequency(signal, pad=10, min_cycles=1.0):
    """Dominant frequency of a 1-D signal (cycles per sample), sub-bin by a log-parabola fit.

    Parameters
    ----------
    signal : ndarray of shape (N,)
    pad : int
        Zero-padding factor.
    min_cycles : float
        Peaks below this many cycles over the signal length are the envelope, not fringes.

    Returns
    -------
    float, or nan when the signal holds no peak above ``min_cycles`` (shorter than 4 samples,
    flat or zero).

    Raises
    ------
    ValueError
        If ``signal`` holds NaN or inf, or ``pad`` is not an integer >= 1.

    Examples
    --------
    >>> import numpy as np
    >>> round(fringe_frequency(np.cos(2 * np.pi * 0.1234 * np.arange(80))), 3)
    0.123
    """
    _check_pad(pad)
    sig = np.asarray(signal, dtype=np.float64)
    if not np.all(np.isfinite(sig)):
        raise ValueError("signal must be finite (no NaN or inf samples)")
    n = sig.size
    if n < 4:
        return float("nan")
    # removing the mean leaves round-off of order n eps max|signal| in the spectrum: a flat
    # signal's highest bin is that noise, not a fringe
    floor = 1e-12 * n * float(np.abs(sig).max())
    sig = (sig - sig.mean()) * np.hanning(n)
    spec = np.abs(np.fft.rfft(sig, n * pad))
    freqs = np.fft.rfftfreq(n * pad)
    lo = int(np.ceil(min_cycles / n * n * pad))
    if lo >= spec.size - 1:
        return float("nan")
    k = lo + int(np.argmax(spec[lo:]))
    if spec[k] <= floor:
        return float("nan")
    if k <= 0 or k >= spec.size - 1:
        return float(freqs[k])
    y0, y1, y2 = np.log(np.maximum(spec[k - 1:k + 2], 1e-300))
    den = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return float((k + np.clip(shift, -0.5, 0.5)) / (n * pad))


def _check_pad(pad):
    if isinstance(pad, bool) or not isinstance(pad, (int, np.integer)) or pad < 1:
        raise ValueError(f"pad must be an integer >= 1, got {pad!r}")


def _beat_separation(system, orders):
    """Separation |w_i - w_j| (normalised by the radius) of the glare-point pair of largest |a_i| |a_j|.

    A pair's fringes have contrast |a_i| |a_j|, so its beat is the FFT peak; 0 where fewer than
    two glare points exist.
    """
    from .scattering import emitter_table

    # the magnitude ratios are GO's times a Debye correction that varies slowly with x, and the
    # box gives no diameter: a nominal 100 um picks the same pair as any d from 20 to 300 um at
    # every angle of both presets (checked in 5 deg steps)
    w, amp, valid = emitter_table(system, [100e-6], system.scattering_angle, orders)
    w, mag = w[0, valid[0]], np.abs(amp[0, valid[0]])
    if w.size < 2:
        return 0.0
    i, j = np.triu_indices(w.size, 1)
    k = int(np.argmax(mag[i] * mag[j]))
    return float(abs(w[i[k]] - w[j[k]]))


def fft_bb(image, system, box, pad=10, orders=(0, 1, 2), side=1):
    """Diameter of one particle from its fringe frequency and the depth given by its box.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Observed frame.
    system : OpticalSystem
    box : Box
        Detection: centre and PI diameter in pixels.
    pad : int
        Zero-padding factor of the FFT, >= 1 (the paper used 10).
    orders : tuple of int
        Scattering orders forming glare points (sets ``dw``).
    side : {1, -1}
        Side of focus the particle is on, as in ``system.z_from_d_pi``: 1 beyond the focal plane
        (z > 0, away from the camera), -1 in front (z < 0). A PI diameter does not tell them apart.

    Returns
    -------
    FFTBBResult
        Unpacks as ``d, spread`` (metres); both finite.

    Raises
    ------
    ValueError
        On a bad argument, when fewer than two glare points exist at the system's scattering angle,
        or when no fringe peak is found in the box.

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> z, d = 5e-3, 120e-6
    >>> img = ipicl.render(s, ipicl.Particles(0.0, 0.0, z, d), shape=(128, 128))
    >>> col, row = s.to_pixels(0.0, 0.0, z, (128, 128))
    >>> box = ipicl.Box(float(col), float(row), s.d_pi(z) / s.pixel_pitch)
    >>> d_fft, spread = ipicl.baseline.fft_bb(img, s, box)
    >>> abs(d_fft - d) < 3e-6
    True
    """
    if not isinstance(box, Box):
        raise ValueError(f"box must be an ipicl.Box, got {type(box).__name__}")
    _check_pad(pad)
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image must be finite (no NaN or inf pixels)")
    rows, cols = img.shape
    if not (0 <= box.x_px < cols and 0 <= box.y_px < rows):
        raise ValueError(f"box centre ({box.x_px}, {box.y_px}) lies outside the image of shape {img.shape}")
    dw = _beat_separation(system, orders)
    if dw <= 0:
        raise ValueError("fewer than two glare points at this scattering angle: no fringes to size from")
    z = system.z_from_d_pi(box.d_px * system.pixel_pitch, side)
    dz = system.dz_per_pixel(z)
    r = 0.5 * box.d_px
    rr, cc = np.mgrid[:rows, :cols]
    inside = (rr - box.y_px) ** 2 + (cc - box.x_px) ** 2 <= (0.9 * r) ** 2
    c_lo = max(0, int(np.ceil(box.x_px - 0.9 * r)))
    c_hi = min(cols, int(np.floor(box.x_px + 0.9 * r)) + 1)
    edges = box.y_px + 0.9 * r * np.array([-1.0, -1 / 3, 1 / 3, 1.0])
    kernels = [(edges[0], edges[1]), (edges[1], edges[2]), (edges[2], edges[3]), (edges[0], edges[3])]
    freqs = []
    for lo, hi in kernels:
        sel = inside & (rr >= lo) & (rr <= hi)
        counts = sel[:, c_lo:c_hi].sum(axis=0)
        sums = np.where(sel, img, 0)[:, c_lo:c_hi].sum(axis=0)
        ok = counts > 0
        freqs.append(fringe_frequency(sums[ok] / counts[ok], pad) if ok.sum() >= 4 else float("nan"))
    scale = 2 * system.wavelength / (system.pixel_pitch * dw)

    def diameter(f, zz):
        return scale * f * abs(float(system.b_tot(zz)))

    d = diameter(freqs[3], z)
    valid = [f for f in freqs if np.isfinite(f)]
    if not valid or not np.isfinite(d):
        raise ValueError("no fringe peak found in the box: the PI is too small, too dim or unfringed")
    # |B_tot| grows with |z| on either side; the nearer depth stops short of focus
    d_hi = diameter(max(valid), z + side * dz)
    d_lo = diameter(min(valid), z - side * min(dz, 0.95 * abs(z)))
    return FFTBBResult(d=d, spread=0.5 * (d_hi - d_lo), z=z, frequencies=tuple(freqs))
