"""The FFT + bounding-box (FFT+BB) sizing baseline of the paper (section 3.3).

z comes from the box's PI diameter (``system.z_from_d_pi``); the PI is averaged along its stripes
(the fringes run along the rows: the scattering plane is x-z), the 1-D signal is zero-padded ten
times and Fourier transformed, the fringe peak is located to sub-bin precision (parabola through
the log-magnitude of the three highest bins) and the diameter follows from paper eq. 1-2::

    f [cycles/m] = (d / 2) dw / (lambda |B_tot(z)|)   =>   d = 2 f lambda |B_tot(z)| / dw

with ``dw`` the largest glare-point separation at the system's scattering angle. Four kernels
(upper, middle and lower third of the PI, and the full PI) give four frequencies; the spread pairs
the highest frequency with ``z + dz`` and the lowest with ``z - dz``, ``dz`` the depth change of
one pixel of PI diameter, as in the paper.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["fft_bb", "FFTBBResult", "fringe_frequency"]


@dataclass(frozen=True)
class FFTBBResult:
    """Diameter from FFT+BB.

    Attributes
    ----------
    d : float
        Diameter from the full kernel at the box's z (m).
    spread : float
        Half-width of the diameter interval spanned by the four kernels and z +- dz (m).
    z : float
        Depth used, from the box's PI diameter (m).
    frequencies : tuple of float
        Fringe frequency of the upper, middle, lower and full kernels (cycles per pixel).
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
    float, or nan when the signal holds no peak above ``min_cycles``.

    Examples
    --------
    >>> import numpy as np
    >>> round(fringe_frequency(np.cos(2 * np.pi * 0.1234 * np.arange(80))), 3)
    0.123
    """
    sig = np.asarray(signal, dtype=np.float64)
    n = sig.size
    if n < 4:
        return float("nan")
    sig = (sig - sig.mean()) * np.hanning(n)
    spec = np.abs(np.fft.rfft(sig, n * pad))
    freqs = np.fft.rfftfreq(n * pad)
    lo = int(np.ceil(min_cycles / n * n * pad))
    if lo >= spec.size - 1:
        return float("nan")
    k = lo + int(np.argmax(spec[lo:]))
    if k <= 0 or k >= spec.size - 1 or spec[k] <= 0:
        return float(freqs[k])
    y0, y1, y2 = np.log(np.maximum(spec[k - 1:k + 2], 1e-300))
    den = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return float((k + np.clip(shift, -0.5, 0.5)) / (n * pad))


def fft_bb(image, system, box, pad=10, orders=(0, 1, 2)):
    """Diameter of one particle from its fringe frequency and the depth given by its box.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Observed frame.
    system : OpticalSystem
    box : Box
        Detection: centre and PI diameter in pixels.
    pad : int
        Zero-padding factor of the FFT (the paper used 10).
    orders : tuple of int
        Scattering orders forming glare points (sets ``dw``).

    Returns
    -------
    FFTBBResult
        Unpacks as ``d, spread`` (metres).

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
    from .scattering.geometric import fringe_separation

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image must be finite (no NaN or inf pixels)")
    rows, cols = img.shape
    if not (0 <= box.x_px < cols and 0 <= box.y_px < rows):
        raise ValueError(f"box centre ({box.x_px}, {box.y_px}) lies outside the image of shape {img.shape}")
    dw = float(fringe_separation(system.relative_index, system.scattering_angle, orders))
    if dw <= 0:
        raise ValueError("fewer than two glare points at this scattering angle: no fringes to size from")
    z = system.z_from_d_pi(box.d_px * system.pixel_pitch)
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
    z_lo = max(z - dz, 0.05 * z)
    d_hi = diameter(max(valid), z + dz)
    d_lo = diameter(min(valid), z_lo)
    return FFTBBResult(d=d, spread=0.5 * (d_hi - d_lo), z=z, frequencies=tuple(freqs))
