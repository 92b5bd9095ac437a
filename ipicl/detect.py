"""Detection of particle images (PIs) in a raw IPI frame, and readers for external detections.

A PI is an out-of-focus disc of roughly uniform size within a frame, crossed by straight
interference fringes, possibly as dim as the noise, often overlapping its neighbours, over a
slowly varying background. The detector looks for the one feature all of them share: a circular
boundary across which the intensity drops from inside to outside.

1. *Fringe filling*: a grey-level morphological closing with a small disc fills the dark fringes
   (narrower than the PI) while keeping the PI's outer boundary where it is, so a PI becomes a
   plain disc and fringes cannot split it.
2. *Edge field*: Gaussian-smoothed gradient, thinned to its ridge along the gradient direction
   (as in Canny), each edge pixel's strength divided by the local clutter level (the block
   median of the gradient magnitude, floored by the quantisation noise) and saturated to [0, 1].
   Saturation makes a dim PI's edge count as much as a bright one's, and lets a bright PI
   overlapping a dim one add at most its share of the dim one's circumference.
3. *Circle score*: for each radius, the mean over the circle of the edge field's inward
   component, computed for all centres at once as one FFT correlation. A linear background
   gradient and straight fringes cancel around a circle; an isolated noise-free disc scores 1;
   two overlapping discs each keep the arcs of their boundary that the other does not hide.
4. *Size prior*: PIs in one frame have similar diameters (similar defocus); a first pass over
   the whole radius range finds the dominant radius, and the second pass searches around it with
   the filling and smoothing scaled to it. A radius range derived from a system's depth range
   is used whole (a thick volume holds PIs of very different size), in bands of radii.
5. Local maxima over centre (with a minimum separation) and radius, sub-pixel refinement by
   quadratic interpolation, and removal of PIs cut by the frame edge. In a frame with
   significant pixel noise, the frame is smoothed at the edge scale before the closing, and
   each circle must be brighter inside than outside in most directions or by a significant
   step.
6. *Explain and re-search*: the rims of the PIs found are cut out of the edge field and the
   frame is scored again with a lower threshold; a new circle must also be brighter just
   inside its rim than just outside in most directions (intensities of overlapping PIs add, so
   this holds under a neighbour too, while noise makes it hold in half of them), by a step
   that stands out of the pixel noise; in fewer directions will do if its disc carries
   fringes of the direction the frame's PIs share. A circle whose best radius is at the end
   of the searched range is not taken.
7. *Glare points* (with a system): the dimmer of two same-size discs on one row, less than
   1.5 radii apart, is the other glare point of the same particle.
8. *Rim*: the radius is moved from the steepest drop to where the intensity is a quarter of
   the way up the step (coherent edge: the field is at half there).
"""

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
from scipy import fft as sp_fft
from scipy import ndimage as ndi
from scipy import special

from ._noise import difference_noise, quantisation_step
from .box import Box
from .frames_io import _check_angle

__all__ = ["detect", "check_settings", "fringe_roll", "fringe_roll_field", "boxes_from_csv", "boxes_from_labelme", "match_circles"]

# Defaults: see docs/detection.md for the reasoning behind each value.
DEFAULT_MIN_RADIUS_PX = 8.0
DEFAULT_MAX_RADIUS_PX = 64.0
DEFAULT_THRESHOLD = 0.25
DEFAULT_SIZE_SPREAD = 0.25
DEFAULT_MIN_SEPARATION = 0.25
DEFAULT_EDGE_TOLERANCE = 0.1
DEFAULT_FALSE_RATE = 0.3
DEFAULT_RESEARCH = 0.8
# Half width (pixels, plus the smoothing sigma) of the band around an accepted rim whose
# edges that rim explains.
_RIM_HALF_WIDTH_PX = 1.5
# Share of angular sectors in which a second-pass circle must be brighter just inside its rim
# than just outside (noise gives one half on average).
_STEP_FRACTION = 0.8
# A second-pass circle failing that share is still kept if it passes this lower share and
# its disc is crossed by fringes of the frame's fringe direction: the anisotropy of its
# gradient energy along that direction (0 for isotropic noise, 1 for ideal fringes) is at
# least _FRINGE_ANISOTROPY.
_STEP_FRACTION_FRINGED = 0.6
_FRINGE_ANISOTROPY = 0.2
# Level (fraction of the step from outside to inside) at which the intensity crosses a PI's
# geometric rim: the field is at half its inside value there, the intensity at a quarter.
_RIM_LEVEL = 0.25
# Smallest inside-outside step, in units of the outside profile's noise, for the rim to be
# moved to that level.
_RIM_CONTRAST = 4.0
# Significance (in standard errors from the pixel noise) of the step across the rim that a
# circle needs: in the second pass always, in the first (noisy frames only) where it fails
# the sector test.
_Z_MIN = 5.0
# Pixel noise, in units of the quantisation noise, above which the frame is smoothed at the
# edge scale before the closing.
_NOISY = 2.0
# Second pass in a frame without significant pixel noise: a circle of which at least this
# share lies outside the rims cut out is scored over that share only.
_MIN_VISIBLE = 0.6
# Relative step between tried radii in the first (size-finding) pass.
_COARSE_STEP = 0.06
# Widest ratio of radii scored with one fringe filling and smoothing scale.
_BAND_RATIO = 1.6
# Number of strongest circles whose radii set the frame's dominant PI size.
_SIZE_SAMPLE = 25
# Gaussian sigma (pixels) over which the scoring circle is spread across its radius.
_RING_WIDTH_PX = 1.0
# Edge strength (in units of the local clutter level) where an edge pixel starts to count, and
# the span over which its weight rises to 1.
_EDGE_ONSET = 1.0
_EDGE_SPAN = 2.0


def _check_image(image):
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"image must be a 2-D array (M, N), got shape {arr.shape}")
    if arr.size == 0 or min(arr.shape) < 8:
        raise ValueError(f"image must be at least 8 x 8 pixels, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
            or arr.dtype == bool):
        raise ValueError(f"image must hold integers or floats, got dtype {arr.dtype}")
    img = arr.astype(np.float32)
    finite = np.isfinite(img)
    if not finite.any():
        raise ValueError("image must hold at least one finite value (it is all NaN/inf)")
    if not finite.all():
        img = np.where(finite, img, np.median(img[finite])).astype(np.float32)
    return img


def _radius_range(system, min_radius_px, max_radius_px, z_range_m):
    if system is not None and (min_radius_px is None or max_radius_px is None):
        if z_range_m is None:
            z_range_m = getattr(system, "z_range", None)
        if z_range_m is None:
            raise ValueError("z_range_m must be given (z_min, z_max in metres) to derive the "
                             "radius range from system.d_pi(z), or give min_radius_px and "
                             "max_radius_px")
        try:
            pitch = float(system.pixel_pitch)
            z = np.linspace(float(z_range_m[0]), float(z_range_m[1]), 33)
            r = np.array([float(system.d_pi(zi)) for zi in z]) / (2.0 * pitch)
        except (AttributeError, TypeError) as exc:
            raise ValueError("system must provide d_pi(z) (metres) and pixel_pitch (metres): "
                             f"{exc}") from None
        if not (np.all(np.isfinite(r)) and pitch > 0):
            raise ValueError("system.d_pi(z) / (2 system.pixel_pitch) must be finite and > 0")
        # 10 % margin: PI edges are blurred and d_pi is a geometric estimate.
        min_radius_px = r.min() / 1.1 if min_radius_px is None else min_radius_px
        max_radius_px = r.max() * 1.1 if max_radius_px is None else max_radius_px
    lo = DEFAULT_MIN_RADIUS_PX if min_radius_px is None else float(min_radius_px)
    hi = DEFAULT_MAX_RADIUS_PX if max_radius_px is None else float(max_radius_px)
    if not (math.isfinite(lo) and lo >= 3.0):
        raise ValueError(f"min_radius_px must be >= 3 pixels, got {lo!r}")
    if not (math.isfinite(hi) and hi >= lo):
        raise ValueError(f"max_radius_px must be >= min_radius_px ({lo:g} pixels), got {hi!r}")
    return lo, hi


def _check_fraction(name, value, lo, hi):
    value = float(value)
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")
    return value


def _block_median(a, block):
    """Median of ``a`` over ``block`` x ``block`` tiles, bilinearly interpolated back to (M, N)."""
    m, n = a.shape
    bm, bn = -(-m // block), -(-n // block)
    tiles = np.pad(a, ((0, bm * block - m), (0, bn * block - n)), mode="reflect")
    tiles = tiles.reshape(bm, block, bn, block).transpose(0, 2, 1, 3).reshape(bm, bn, -1)
    med = np.median(tiles, axis=-1)
    rows = (np.arange(m) + 0.5) / block - 0.5
    cols = (np.arange(n) + 0.5) / block - 0.5
    return ndi.map_coordinates(med, np.meshgrid(rows, cols, indexing="ij", sparse=False),
                               order=1, mode="nearest").astype(np.float32)


def _edge_field(img, fill_px, sigma, floor, presmooth=False):
    """Thinned, clutter-normalised, saturated gradient field (vx, vy) of shape (M, N).

    With ``presmooth`` the frame is first smoothed with a Gaussian of the edge scale
    ``sigma``: the closing, a max-min filter, would otherwise turn pixel noise into bright
    speckle and a noisy rim into fragments.
    """
    if presmooth:
        img = ndi.gaussian_filter(img, sigma)
    if fill_px >= 1:
        img = ndi.grey_closing(img, footprint=_disk(fill_px))
    gy = ndi.gaussian_filter(img, sigma, order=(1, 0))
    gx = ndi.gaussian_filter(img, sigma, order=(0, 1))
    mag = np.hypot(gx, gy)
    safe = np.maximum(mag, np.finfo(np.float32).tiny)
    ux, uy = gx / safe, gy / safe
    # Thin to the ridge of |g| across the edge, so the edge is one pixel wide whatever its
    # contrast (a saturated wide edge would smear the radius).
    rows, cols = np.indices(mag.shape, dtype=np.float32)
    ahead = ndi.map_coordinates(mag, [rows + uy, cols + ux], order=1, mode="nearest")
    behind = ndi.map_coordinates(mag, [rows - uy, cols - ux], order=1, mode="nearest")
    ridge = (mag >= ahead) & (mag > behind)
    # Tiles about one PI radius wide (sigma is r/15): the clutter a PI edge competes with.
    block = int(max(16, round(16 * sigma)))
    clutter = np.maximum(_block_median(mag, block), floor)
    weight = np.clip((mag / clutter - _EDGE_ONSET) / _EDGE_SPAN, 0.0, 1.0) * ridge
    return (weight * ux).astype(np.float32), (weight * uy).astype(np.float32)


def _disk(radius):
    r = int(radius)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= radius * radius + 1e-9


class _CircleScorer:
    """Mean inward component of an edge field over circles of given radii, for every centre."""

    def __init__(self, vx, vy, pad, norm=1.0, out_shape=None):
        self.pad = pad
        self.out_shape = out_shape or (vx.shape[0] - 2 * pad, vx.shape[1] - 2 * pad)
        self.norm = norm
        m, n = vx.shape
        self.shape = (m, n)
        ky = sp_fft.fftfreq(m).astype(np.float32)[:, None]
        kx = sp_fft.rfftfreq(n).astype(np.float32)[None, :]
        self.k = np.hypot(kx, ky)
        self.k[0, 0] = 1.0
        # Fourier transform of the inward unit normal on a circle of radius r is
        # 2 pi r i J1(2 pi r k) k_hat; dividing by 2 pi r gives the mean over the circle.
        self.proj = (-1j * (kx * sp_fft.rfft2(vx, workers=-1) + ky * sp_fft.rfft2(vy, workers=-1))
                     / self.k).astype(np.complex64)
        self.proj[0, 0] = 0.0
        self.blur = np.exp(-2.0 * np.pi ** 2 * _RING_WIDTH_PX ** 2 * self.k ** 2)

    def __call__(self, radius):
        filt = (special.j1(2.0 * np.pi * radius * self.k) * self.blur).astype(np.float32)
        out = sp_fft.irfft2(filt * self.proj, s=self.shape, workers=-1)
        p, (m, n) = self.pad, self.out_shape
        return (out[p:p + m, p:p + n] / self.norm).astype(np.float32)

    def volume(self, radii):
        return np.stack([self(r) for r in radii])


def _calibration(radius, fill_px, sigma, presmooth=False):
    """Score of an isolated noise-free disc: the value the scores are divided by."""
    size = int(2 * radius + 8 * sigma + 16)
    yy, xx = np.indices((size, size))
    c = (size - 1) / 2.0
    disc = (((yy - c) ** 2 + (xx - c) ** 2) <= radius ** 2).astype(np.float32)
    vx, vy = _edge_field(np.pad(disc, 4, mode="edge"), fill_px, sigma, 1e-3, presmooth)
    return float(_CircleScorer(vx, vy, 4)(radius)[int(c), int(c)])


def _scales(radius):
    """Fringe-filling disc radius and smoothing sigma (pixels) for PIs of ``radius`` pixels."""
    # Fringes are assumed narrower than about a quarter of the PI radius (at least ~4 fringes
    # across the PI); a closing disc of radius r/7.5 fills dark fringes up to ~r/4 wide.
    return int(round(radius / 7.5)), max(1.0, radius / 15.0)


def _pad(img, pad):
    """``img`` padded by ``pad`` pixels (edge values), and further at the bottom and right to
    sizes the FFT handles fast."""
    m, n = img.shape
    extra = [sp_fft.next_fast_len(k + 2 * pad, real=True) - k - 2 * pad for k in (m, n)]
    return np.pad(img, ((pad, pad + extra[0]), (pad, pad + extra[1])), mode="edge")


def _field(img, radii, floor, presmooth):
    """Padded edge field (vx, vy), the padding and the scorer for radii around median(radii)."""
    fill_px, sigma = _scales(float(np.median(radii)))
    pad = int(max(radii) + 4 * sigma + 2)
    vx, vy = _edge_field(_pad(img, pad), fill_px, sigma, floor, presmooth)
    return vx, vy, pad, _calibration(float(np.median(radii)), fill_px, sigma, presmooth)


def _score_volume(img, radii, floor, presmooth):
    """Scores of shape (len(radii), M, N), with scales set by the median radius."""
    vx, vy, pad, norm = _field(img, radii, floor, presmooth)
    return _CircleScorer(vx, vy, pad, norm, img.shape).volume(radii)


class _Bands:
    """Edge fields and scorers over bands of radii, each with filling and smoothing of its own.

    The radii are split into bands no wider than a factor ``ratio``, so that a wide range
    of sizes (a thick measurement volume) is searched with the fringe filling and smoothing
    each size needs; a range within the size prior is one band.
    """

    def __init__(self, img, radii, floor, ratio, presmooth):
        self.radii = np.asarray(radii, dtype=float)
        band = np.zeros(self.radii.size, int)
        if np.isfinite(ratio):
            band = np.floor(np.log(self.radii / self.radii[0]) / math.log(ratio) + 1e-9).astype(int)
        self.groups = [np.nonzero(band == k)[0] for k in np.unique(band)]
        self.pad = int(self.radii[-1] + 4 * _scales(self.radii[-1])[1] + 2)
        self.shape = img.shape
        self.fields = []
        for g in self.groups:
            r_ref = float(np.median(self.radii[g]))
            fill_px, sigma = _scales(r_ref)
            vx, vy = _edge_field(_pad(img, self.pad), fill_px, sigma, floor(sigma), presmooth)
            self.fields.append((vx, vy, sigma, _calibration(r_ref, fill_px, sigma, presmooth)))

    def volume(self):
        """Scores of shape (len(radii), M, N)."""
        return np.concatenate([
            _CircleScorer(vx, vy, self.pad, norm, self.shape).volume(self.radii[g])
            for g, (vx, vy, _, norm) in zip(self.groups, self.fields)])

    def explain(self, boxes):
        """Cut the rims of ``boxes`` out of every band's edge field."""
        self.masks = []
        for vx, vy, sigma, _ in self.fields:
            mask = np.zeros(vx.shape, np.float32)
            _explain(vx, vy, boxes, self.pad, _RIM_HALF_WIDTH_PX + sigma, mask)
            self.masks.append(mask)

    def visible(self):
        """Share of each circle (len(radii), M, N) outside the rims cut out by ``explain``.

        One FFT correlation of the cut-out mask with the unit-mean ring (Fourier transform
        ``J0(2 pi r k)``), spread by the same Gaussian as the scoring ring, at every third
        radius and at the last of each band, linearly interpolated between (the cut-out
        bands are several pixels wide, so the share changes slowly with the radius).
        """
        out = []
        for g, mask in zip(self.groups, self.masks):
            m, n = mask.shape
            ky = sp_fft.fftfreq(m).astype(np.float32)[:, None]
            kx = sp_fft.rfftfreq(n).astype(np.float32)[None, :]
            k = np.hypot(kx, ky)
            fm = sp_fft.rfft2(mask, workers=-1)
            blur = np.exp(-2.0 * np.pi ** 2 * _RING_WIDTH_PX ** 2 * k ** 2)
            p, (mm, nn) = self.pad, self.shape
            radii = self.radii[g]
            at = sorted(set(range(0, radii.size, 3)) | {radii.size - 1})
            vis = []
            for i in at:
                filt = (special.j0(2.0 * np.pi * radii[i] * k) * blur).astype(np.float32)
                cov = sp_fft.irfft2(filt * fm, s=(m, n), workers=-1)[p:p + mm, p:p + nn]
                vis.append(1.0 - np.clip(cov, 0.0, 1.0))
            for i in range(radii.size):
                j = min(int(np.searchsorted(at, i, side="right")) - 1, len(at) - 2)
                if j < 0:
                    out.append(vis[0])
                    continue
                w = (radii[i] - radii[at[j]]) / (radii[at[j + 1]] - radii[at[j]])
                out.append((1.0 - w) * vis[j] + w * vis[j + 1])
        return np.stack(out).astype(np.float32)


def _dominant_radius(img, lo, hi, threshold, floor, presmooth):
    """Dominant PI radius (pixels) of the frame, searched over [lo, hi]; None if unclear."""
    n = max(2, int(math.ceil(math.log(hi / lo) / _COARSE_STEP)) + 1)
    radii = np.geomspace(lo, hi, n)
    best_score = np.full(img.shape, -np.inf, np.float32)
    best_r = np.zeros(img.shape, np.float32)
    # One octave at a time so that filling and smoothing follow the radius.
    edges = [lo]
    while edges[-1] * 2.0 < hi:
        edges.append(edges[-1] * 2.0)
    edges.append(hi * (1 + 1e-9))
    for a, b in zip(edges[:-1], edges[1:]):
        sel = radii[(radii >= a) & (radii < b)]
        if sel.size == 0:
            continue
        vol = _score_volume(img, sel, floor, presmooth)
        idx = vol.argmax(axis=0)
        top = np.take_along_axis(vol, idx[None], axis=0)[0]
        better = top > best_score
        best_score[better] = top[better]
        best_r[better] = sel[idx][better]
    peaks = _peaks(best_score, max(2, int(lo * DEFAULT_MIN_SEPARATION)), threshold)
    if len(peaks) < 3:
        return None
    w = best_score[peaks[:, 0], peaks[:, 1]]
    r = best_r[peaks[:, 0], peaks[:, 1]]
    # A much smaller circle centred inside a larger one of comparable score is most likely
    # texture of that PI (fringes, glare points): it must not pull the size estimate down.
    dist = np.hypot(*(peaks[:, None, :] - peaks[None, :, :]).transpose(2, 0, 1))
    inside = ((dist < r[None, :]) & (r[:, None] < 0.8 * r[None, :])
              & (w[None, :] >= 0.5 * w[:, None]))
    keep = ~inside.any(axis=1)
    if keep.sum() < 3:
        return None
    w, r = w[keep], r[keep]
    # The clearest circles set the size: clutter gives many weak circles at small radii, so
    # take the score-weighted median radius of the strongest few.
    top = np.argsort(-w, kind="stable")[:_SIZE_SAMPLE]
    w, r = w[top], r[top]
    order = np.argsort(r)
    cum = np.cumsum(w[order])
    return float(r[order][np.searchsorted(cum, 0.5 * cum[-1])])


def _peaks(score, min_distance, threshold):
    """Local maxima (row, col) of ``score`` above ``threshold``, at least min_distance apart."""
    size = 2 * int(min_distance) + 1
    local_max = score == ndi.maximum_filter(score, size=size, mode="nearest")
    rows, cols = np.nonzero(local_max & (score >= threshold))
    order = np.argsort(-score[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    # Greedy suppression, strongest first: enforces the separation between peaks in the same
    # window and keeps one of a plateau of equal maxima.
    kept = []
    taken = np.zeros(score.shape, bool)
    for r, c in zip(rows, cols):
        if taken[r, c]:
            continue
        kept.append((r, c))
        taken[max(r - min_distance, 0):r + min_distance + 1,
              max(c - min_distance, 0):c + min_distance + 1] = True
    return np.array(kept, dtype=int).reshape(-1, 2)


def _parabola_offset(fm, f0, fp):
    den = fm - 2.0 * f0 + fp
    if den >= 0:
        return 0.0
    return float(np.clip(0.5 * (fm - fp) / den, -0.5, 0.5))


def check_settings(system=None, *, min_radius_px=None, max_radius_px=None, z_range_m=None,
                   threshold=DEFAULT_THRESHOLD, size_spread=DEFAULT_SIZE_SPREAD,
                   min_separation=DEFAULT_MIN_SEPARATION, edge_tolerance=DEFAULT_EDGE_TOLERANCE,
                   false_rate=DEFAULT_FALSE_RATE, research=DEFAULT_RESEARCH, roll=0.0, glare_partners=None):
    """:func:`detect`'s settings, checked as it checks them, without a frame: a batch can refuse
    a bad one before its first frame.

    Parameters
    ----------
    system, min_radius_px, max_radius_px, z_range_m, threshold, size_spread, min_separation, edge_tolerance, false_rate, research, roll, glare_partners
        As in :func:`detect` (radii in pixels, depths in metres, roll in radians or ``"auto"``).

    Returns
    -------
    dict
        ``radius_range`` (smallest and largest PI radius searched, pixels, before the frame's
        size caps it) and the other settings by name, as :func:`detect` uses them.

    Raises
    ------
    ValueError
        For a value out of its range, naming the setting and the range.

    Examples
    --------
    >>> from ipicl.detect import check_settings
    >>> check_settings(min_radius_px=10, max_radius_px=30)["radius_range"]
    (10.0, 30.0)
    >>> check_settings(threshold=2.0)
    Traceback (most recent call last):
    ...
    ValueError: threshold must be in [0, 1], got 2.0
    """
    radius_range = tuple(float(v) for v in _radius_range(system, min_radius_px, max_radius_px, z_range_m))
    threshold = _check_fraction("threshold", threshold, 0.0, 1.0)
    if size_spread is not None:
        size_spread = _check_fraction("size_spread", size_spread, 0.05, 10.0)
    min_separation = _check_fraction("min_separation", min_separation, 0.05, 2.0)
    edge_tolerance = _check_fraction("edge_tolerance", edge_tolerance, 0.0, 2.0)
    if false_rate is not None:
        false_rate = _check_fraction("false_rate", false_rate, 0.01, 1.0)
    if research is not None:
        research = _check_fraction("research", research, 0.1, 1.0)
    if not (isinstance(roll, str) and roll == "auto"):
        roll = _check_angle(roll, "roll")
    if glare_partners not in (None, True, False):
        raise ValueError(f"glare_partners must be None, True or False, got {glare_partners!r}")
    return dict(radius_range=radius_range, threshold=threshold, size_spread=size_spread,
                min_separation=min_separation, edge_tolerance=edge_tolerance, false_rate=false_rate,
                research=research, roll=roll, glare_partners=glare_partners)


def detect(image, system=None, *, min_radius_px=None, max_radius_px=None, z_range_m=None,
           threshold=DEFAULT_THRESHOLD, size_spread=DEFAULT_SIZE_SPREAD,
           min_separation=DEFAULT_MIN_SEPARATION, edge_tolerance=DEFAULT_EDGE_TOLERANCE,
           false_rate=DEFAULT_FALSE_RATE, research=DEFAULT_RESEARCH, roll=0.0, glare_partners=None):
    """Find the particle images (PIs) in one camera frame.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Raw frame, any integer or float dtype; NaN/inf pixels are replaced by the median.
    system : object, optional
        Optical system giving the expected PI size: ``system.d_pi(z)`` (PI diameter on the
        sensor in metres at depth ``z`` in metres) and ``system.pixel_pitch`` (metres). Used
        for the radius bounds not given explicitly, over ``z_range_m`` (or
        ``system.z_range``), with a 10 % margin; a range so derived is searched whole (it is
        the size prior: ``size_spread`` does not narrow it), in bands of radii with their
        own fringe filling and smoothing. With a system, of two boxes on one row, of one
        diameter and less than 1.5 radii apart (one particle's two glare-point discs, offset
        along the scattering plane x), the dimmer is dropped.
    min_radius_px, max_radius_px : float, optional
        Range of PI radii to search (pixels). Default 8 and 64 pixels (PI diameters 16 to 128
        pixels). ``min_radius_px >= 3``, ``max_radius_px >= min_radius_px``.
    z_range_m : tuple of float, optional
        (z_min, z_max) depth range (metres) over which ``system.d_pi`` is evaluated.
    threshold : float, optional
        Minimum circle score in [0, 1]: the fraction of the circumference over which a clear
        inward intensity drop is seen (1 for an isolated clean disc). Default 0.25.
    size_spread : float or None, optional
        PIs within a frame are assumed to have radii within a factor ``1 + size_spread`` of
        the frame's dominant radius (found in a first pass). Default 0.25; ``None`` searches
        the whole radius range with no size prior. In [0.05, 10]. Not used when the radius
        range comes from ``system``.
    min_separation : float, optional
        Smallest centre distance between two PIs, as a fraction of the dominant radius.
        Default 0.25 (two PIs may overlap by most of their area). In [0.05, 2].
    edge_tolerance : float, optional
        PIs whose disc extends beyond the frame by more than this fraction of their radius
        are dropped (they are incomplete). Default 0.1; use a large value to keep them all.
        In [0, 2]. Radii no kept PI can have (above ``m / (2 (1 - edge_tolerance))``, ``m``
        the frame's smaller side) are not searched.
    false_rate : float or None, optional
        Largest estimated share of false detections, in [0.01, 1]. The estimate is the
        number of circles of equal score with *outward* edges (which noise and clutter make
        as often as inward ones, and PIs never); the score threshold is raised, above
        ``threshold``, until the estimate is at most this share. Default 0.3; ``None`` keeps
        ``threshold`` alone.
    research : float or None, optional
        Second pass: the rims of the PIs found are removed from the edge field and the frame
        is searched again down to a score of ``research * threshold`` (in a frame without
        significant pixel noise, a circle at least 60 % outside the removed rims is scored
        over that part); a circle found then is kept only if its best radius lies inside the
        searched range, if in at least 80 % of the angular sectors around it the frame is
        brighter just inside its rim than just outside (60 % where, in a frame without
        significant pixel noise, its disc's gradient energy is anisotropic by at least 0.2
        along the fringe direction of the first-pass PIs), and if that step stands 5
        standard errors above the pixel noise. Default 0.8; ``None`` skips the second pass.
        In [0.1, 1].
    roll : float or "auto", optional
        Angle (rad) of the scattering plane's trace on the frame, from +x towards +y, in
        [-pi/2, pi/2] (a rolled camera); the glare-point pairs (with a system) are sought along
        it. ``"auto"``: along the :func:`fringe_roll` of the PIs found. Default 0: along the
        rows.
    glare_partners : bool or None, optional
        Drop the dimmer disc of each pair that one particle's glare points make (as described
        under ``system``). ``None`` (default): where a system is given. ``True`` without a
        system: for bubble frames searched with the default radius range, whose large PIs show
        their two glare discs as two circles.

    Returns
    -------
    list of Box
        One box per PI: those of the first pass, strongest first, then those of the second;
        ``score`` is the circle score clipped to [0, 1] (in the second pass, of the field
        without the first-pass rims). ``d_px`` is the diameter of the geometric rim, where
        the intensity is a quarter of the way up from outside to inside (the field at half):
        for a coherent PI 2-6 px more than the steepest drop.

    Raises
    ------
    ValueError
        If ``image`` is not a non-empty 2-D numeric array with a finite value, or a setting is
        out of its allowed range (the message names it and the range).

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl.detect import detect
    >>> yy, xx = np.indices((160, 200))
    >>> frame = 40.0 * (((xx - 90.0) ** 2 + (yy - 70.0) ** 2) < 25.0 ** 2)
    >>> (box,) = detect(frame)
    >>> round(box.x_px), round(box.y_px), abs(box.d_px - 50.0) < 1.5
    (90, 70, True)
    """
    img = _check_image(image)
    cfg = check_settings(system, min_radius_px=min_radius_px, max_radius_px=max_radius_px, z_range_m=z_range_m,
                         threshold=threshold, size_spread=size_spread, min_separation=min_separation,
                         edge_tolerance=edge_tolerance, false_rate=false_rate, research=research, roll=roll,
                         glare_partners=glare_partners)
    lo, hi = cfg["radius_range"]
    threshold, size_spread, min_separation, edge_tolerance, false_rate, research, roll = (
        cfg[k] for k in ("threshold", "size_spread", "min_separation", "edge_tolerance", "false_rate", "research",
                         "roll"))
    # a disc of radius r centred in the frame reaches r - m / 2 beyond it (m its smaller side):
    # larger radii than m / (2 (1 - edge_tolerance)) are dropped whatever they score, and each
    # radius searched costs a correlation of the whole frame
    m = min(img.shape)
    largest = m / (2 * (1 - edge_tolerance)) if edge_tolerance < 1 else max(img.shape)
    if lo > largest:
        raise ValueError(f"the smallest PI radius searched, {lo:.4g} px, exceeds the largest a kept PI can have "
                         f"in a frame of shape {img.shape} ({largest:.4g} px with edge_tolerance {edge_tolerance!r})")
    hi = min(hi, largest)

    q = quantisation_step(img)
    span = float(np.ptp(img))
    if span == 0.0:
        return []

    def floor(sigma):
        # Gradient noise of a quantised image after Gaussian-derivative smoothing: step/sqrt(12)
        # times the filter's white-noise gain 1/(sqrt(8 pi) sigma^2); never exactly zero.
        return max(q / math.sqrt(12.0), 1e-6 * span) / (math.sqrt(8.0 * math.pi) * sigma ** 2)

    # Pixel noise well above the grey-level quantisation: smooth before the closing.
    noise = max(difference_noise(img), q / math.sqrt(12.0))
    noisy = noise > _NOISY * max(q / math.sqrt(12.0), 1e-6 * span)
    r0 = None
    # A depth range given through the system is the size prior: PIs may have any radius in
    # it (a thick volume gives a wide spread of sizes), so it is not narrowed further.
    from_system = system is not None and (min_radius_px is None or max_radius_px is None)
    if (size_spread is not None and not from_system
            and hi > lo * (1 + size_spread) ** 2):
        # The size only needs the clearest PIs: find it on a frame binned to keep the
        # smallest radius at >= 4 pixels, which is several times faster.
        f = int(min(4, max(1, lo // 4)))
        m_f, n_f = img.shape[0] // f * f, img.shape[1] // f * f
        binned = img[:m_f, :n_f].reshape(m_f // f, f, n_f // f, f).mean(axis=(1, 3))
        r0 = _dominant_radius(binned, lo / f, hi / f, threshold, floor(_scales(lo / f)[1]) / f,
                              noisy)
        r0 = None if r0 is None else r0 * f
    if r0 is not None:
        lo, hi = max(lo, r0 / (1 + size_spread)), min(hi, r0 * (1 + size_spread))
    # Radius steps of at most one pixel: finer than the ring width, so no circle falls between.
    radii = np.linspace(lo, hi, max(3, int(math.ceil(hi - lo)) + 1))
    # A system's depth range may span sizes that need different fringe filling and smoothing;
    # otherwise one scale, set by the median radius, serves the whole (narrow) range.
    bands = _Bands(img, radii, floor, _BAND_RATIO if from_system else np.inf, noisy)
    vol = bands.volume()
    r_ref = float(np.median(radii))
    min_dist = max(1, int(round(min_separation * r_ref)))
    boxes = _accept(vol, radii, _peaks(vol.max(axis=0), min_dist, threshold), min_dist,
                    threshold, false_rate, edge_tolerance, [])
    # Intensity check of the first pass in a noisy frame, where noise and the noisy arcs of
    # neighbours make circles that the mirror test lets through: a PI is brighter just inside
    # its rim than just outside in most directions (sector test), or its step across the rim
    # stands out of the pixel noise. Where the pixel noise is negligible the check is skipped.
    smooth = ndi.gaussian_filter(img, 1.0)
    if noisy:
        boxes = [b for b in boxes if _step_fraction(smooth, b) >= _STEP_FRACTION
                 or _step_z(img, b, noise) >= _Z_MIN]
    if research is not None and boxes:
        # Explain and re-search: the rims of the PIs found so far account for the strongest
        # edges; without them, circles made of their arcs vanish, and a dim PI beside or under
        # them is left with its own rim only. The lower threshold lets in noise circles as
        # well, which the intensity step across the rim (wider than the edge field's thin
        # ridge) sorts out, in place of the mirror test, which is pessimistic at that level.
        bands.explain(boxes)
        vol = bands.volume()
        if not noisy:
            # A dim PI in a cluster crosses the rims of brighter neighbours, whose edges are
            # now cut out: score it over the rest of its circle, where at least _MIN_VISIBLE
            # of it is left. In a noisy frame the noise of a partial mean grows as the part
            # shrinks, and the rescaling lets noise circles in (measured on synthetic frames).
            vis = bands.visible()
            vol = np.where(vis >= _MIN_VISIBLE, vol / np.maximum(vis, 1e-6), vol)
        low = research * threshold
        n_first = len(boxes)
        boxes = _accept(vol, radii, _peaks(vol.max(axis=0), min_dist, low), min_dist, low,
                        None, edge_tolerance, boxes, resolved=True)
        # All PIs of a frame share one fringe direction (set by the scattering plane), which
        # the first-pass PIs show; noise has none. A dim PI whose rim sectors are mixed up
        # with its neighbours' fringes still carries that direction inside its disc. Not in
        # a noisy frame: there it let in a bubble's weaker glare disc, which has the same
        # fringes (one more false box on the synthetic demo frames).
        grad = None if noisy else (ndi.sobel(smooth, 1), ndi.sobel(smooth, 0))
        across = None if noisy else _fringe_direction(grad, boxes[:n_first])

        def passes(b):
            frac = _step_fraction(smooth, b)
            if frac < _STEP_FRACTION and not (
                    frac >= _STEP_FRACTION_FRINGED
                    and _fringe_anisotropy(grad, b, across) >= _FRINGE_ANISOTROPY):
                return False
            return _step_z(img, b, noise) >= _Z_MIN
        boxes = boxes[:n_first] + [b for b in boxes[n_first:] if passes(b)]
    if glare_partners if glare_partners is not None else system is not None:
        if roll == "auto":
            roll = fringe_roll(img, boxes) if boxes else 0.0
        boxes = _drop_glare_partners(smooth, boxes, roll)
    boxes = [_rim_radius(smooth, b) for b in boxes]
    return boxes


def fringe_roll(image, boxes=None, method="auto"):
    """Roll of the frame: the angle of the direction across the PIs' fringes (rad).

    The forward model has the scattering plane along the pixel rows, so its fringes run along
    the columns and the direction across them is +x. A camera rolled about its optical axis
    records every PI's fringes turned by the same angle; unmodelled, a roll of a few degrees
    shifts the fringes of a 60-pixel PI by most of a period from its top to its bottom and no
    fit can match them. Each PI's fringes are a peak of its Fourier spectrum: the PI is cut out
    under a cos^2 window reaching zero at its rim, zero-padded to 4 times its size (or 1024), and
    the peak (refined by parabolas through its neighbours) sets its angle. The frame's angle is
    the median, weighted by the boxes' scores, over the PIs whose peak lies at least 3 fringes
    across the PI: a neighbour's fringes, a PI's rim seen through the window or a spurious box
    moves a few of them, and the median ignores those. A gradient structure tensor, the
    fallback where no PI shows 3 fringes, sees the PIs' rims and clutter as much as their
    fringes and all but loses fringes near the Nyquist limit (``bench/results/roll.md``: on
    rendered frames rolled by up to 10 degrees the spectra's median error is 0.01-0.06 degree,
    the tensor's 0.06-7). Fringes above the Nyquist limit are read at their aliased direction,
    which is how the samples show them (and a frame of such PIs cannot be turned back by
    interpolation anyway): on dense bubble frames where many are, the spectra's worst frame read
    25 degrees off, the tensor's 41. Pass the angle to :func:`ipicl.frames_io.derotate`
    to turn the frame back.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Raw frame.
    boxes : sequence of Box, optional
        The PIs to measure on (by default :func:`detect`'s). The tensor uses those of score
        >= 0.5 (all of them where fewer than three score so high): weak circles are mostly noise.
    method : {"auto", "spectrum", "tensor"}
        "spectrum": the spectral peaks only; "tensor": the structure tensor only (Gaussian
        derivatives of sigma 1 pixel, each PI's tensor normalised to unit trace so that bright
        PIs do not outvote dim ones); "auto": the spectra, the tensor where no PI shows 3 fringes.

    Returns
    -------
    float
        Angle (rad) from +x towards +y (down the rows), in (-pi/2, pi/2].

    Raises
    ------
    ValueError
        If ``image`` or ``method`` is invalid, or no PI (with fringes) is found.

    Examples
    --------
    >>> import numpy as np
    >>> yy, xx = np.indices((120, 120))
    >>> tilt = np.radians(8.0)                    # fringes turned by 8 degrees
    >>> phase = 2 * np.pi * 0.12 * (np.cos(tilt) * xx + np.sin(tilt) * yy)
    >>> frame = (np.hypot(xx - 60, yy - 60) < 30) * (1 + np.cos(phase))
    >>> round(float(np.degrees(fringe_roll(frame, [Box(60, 60, 60)]))), 1)
    8.0
    """
    if method not in ("auto", "spectrum", "tensor"):
        raise ValueError(f"fringe_roll: method must be 'auto', 'spectrum' or 'tensor', got {method!r}")
    img = _check_image(image)
    found = detect(img) if boxes is None else list(boxes)
    if not found:
        raise ValueError("fringe_roll: no particle image found to measure the fringes on")
    if method != "tensor":
        read = [(a, max(float(b.score), 0.0)) for b in found for a in [_spectral_fringe_angle(img, b)]
                if a is not None]
        if read:
            angles, weights = map(np.array, zip(*read))
            return _fold_direction(_weighted_median(_unwrapped(angles, weights), weights))
        if method == "spectrum":
            raise ValueError("fringe_roll: no particle image shows 3 fringes across it (method 'spectrum')")
    boxes = [b for b in found if b.score >= 0.5]
    if len(boxes) < 3:
        boxes = found
    # Gaussian derivatives: isotropic, where the Sobel operator turns a tilt of 8 degrees at
    # 0.2 cycles per pixel into 7
    grad = (ndi.gaussian_filter(img, 1.0, order=(0, 1)), ndi.gaussian_filter(img, 1.0, order=(1, 0)))
    across = _fringe_direction(grad, boxes)
    if across is None:
        raise ValueError("fringe_roll: the particle images show no gradient (no fringes)")
    return _fold_direction(math.atan2(float(across[1]), float(across[0])))


def fringe_roll_field(image, boxes=None, min_score=0.5, min_pis=6):
    """How the direction across the PIs' fringes turns over the frame: a least-squares plane.

    :func:`fringe_roll` gives a frame one angle, which the model's scattering plane (along the
    rows for every particle) assumes. A line of sight off the plane of the illumination and the
    optical axis turns the glare points' separation, and so the fringes, on the image: the
    fj_ipi frames' direction turns by about 4 degrees from their top row to their bottom
    (``bench/results/roll_field.md``). Here each PI's angle is read from its own spectrum (as in
    :func:`fringe_roll`) and ``angle = a0 + a_col (col - c0) + a_row (row - r0)`` is fitted to
    them, ``(c0, r0)`` the frame's centre.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Raw frame.
    boxes : sequence of Box, optional
        The PIs to measure on (by default :func:`detect`'s); those of score >= ``min_score``
        with at least 3 fringes across them are used.
    min_score : float
        Least box score used, in [0, 1].
    min_pis : int
        Fewest PIs for a plane (>= 4); below, None is returned.

    Returns
    -------
    dict or None
        ``angle`` (rad, at the frame's centre), ``per_col`` and ``per_row`` (rad per pixel),
        their standard errors ``se_col`` and ``se_row``, ``spread`` (rad: the standard deviation
        of the PIs' angles about the plane) and ``n`` (PIs used); None where fewer than
        ``min_pis`` PIs qualify.

    Raises
    ------
    ValueError
        If ``image`` is invalid, ``min_score`` is not in [0, 1] or ``min_pis`` is not an
        integer >= 4.

    Examples
    --------
    >>> import numpy as np
    >>> yy, xx = np.indices((400, 400))
    >>> frame, boxes = np.zeros((400, 400)), []
    >>> for cx in (70, 200, 330):
    ...     for cy in (70, 200, 330):
    ...         tilt = np.radians(5.0 + 0.01 * (cy - 199.5))   # 1 degree more per 100 rows
    ...         phase = 2 * np.pi * 0.15 * (np.cos(tilt) * xx + np.sin(tilt) * yy)
    ...         frame += (np.hypot(xx - cx, yy - cy) < 30) * (1 + np.cos(phase))
    ...         boxes.append(Box(cx, cy, 60))
    >>> field = fringe_roll_field(frame, boxes)
    >>> round(float(np.degrees(field["per_row"]) * 100), 1), round(float(np.degrees(field["angle"])), 1)
    (1.0, 5.0)
    """
    img = _check_image(image)
    if isinstance(min_score, (bool, np.bool_)) or not (isinstance(min_score, (int, float, np.number))
                                                        and 0.0 <= min_score <= 1.0):
        raise ValueError(f"fringe_roll_field: min_score must be in [0, 1], got {min_score!r}")
    if isinstance(min_pis, (bool, np.bool_)) or not isinstance(min_pis, (int, np.integer)) or min_pis < 4:
        raise ValueError(f"fringe_roll_field: min_pis must be an integer >= 4, got {min_pis!r}")
    v = _pi_angles(img, detect(img) if boxes is None else boxes, min_score)
    if len(v) < min_pis:
        return None
    coef, se, resid = _angle_plane(v, _centre(img.shape))
    return dict(angle=_fold_direction(float(coef[0])), per_col=float(coef[1]), per_row=float(coef[2]),
                se_col=float(se[1]), se_row=float(se[2]), spread=float(np.sqrt(resid @ resid / (len(v) - 3))),
                n=len(v))


def _centre(shape):
    """The centre (col, row), in pixels, of a frame of ``shape`` (M, N): the plane's origin."""
    return (shape[1] - 1) / 2, (shape[0] - 1) / 2


def _pi_angles(img, boxes, min_score):
    """(K, 3): the fringe direction (rad, unwrapped as a set, :func:`_unwrapped`), column and
    row (pixels) of each box of score >= ``min_score`` with at least 3 fringes across it."""
    read = [(a, b.x_px, b.y_px) for b in boxes if b.score >= min_score
            for a in [_spectral_fringe_angle(img, b)] if a is not None]
    v = np.array(read, dtype=np.float64).reshape(-1, 3)
    if len(v):
        v[:, 0] = _unwrapped(v[:, 0], np.ones(len(v)))
    return v


def _angle_plane(v, centre):
    """Least-squares plane ``angle = a0 + a_col (col - c0) + a_row (row - r0)`` of ``v`` (K, 3)
    (angle, column, row in pixels; K >= 4) about ``centre`` (c0, r0): the coefficients (3,),
    their standard errors (3,) and the residuals (K,), in the angles' unit."""
    a = np.c_[np.ones(len(v)), v[:, 1] - centre[0], v[:, 2] - centre[1]]
    coef, *_ = np.linalg.lstsq(a, v[:, 0], rcond=None)
    resid = v[:, 0] - a @ coef
    se = np.sqrt(np.diag(np.linalg.pinv(a.T @ a)) * float(resid @ resid) / (len(v) - 3))
    return coef, se, resid


def _roll_at(field, shape, col, row):
    """The fringe direction (rad) that ``field`` (:func:`fringe_roll_field` of a frame of
    ``shape``) puts at pixel (``col``, ``row``)."""
    c0, r0 = _centre(shape)
    return field["angle"] + field["per_col"] * (col - c0) + field["per_row"] * (row - r0)


def _unwrapped(angles, weights):
    """Direction angles (rad, (K,), in (-pi/2, pi/2]) taken where they do not straddle the fold.

    Directions, not vectors: where their weighted mean direction (of the doubled angles) lies
    within 45 degrees of +-90 (fringes along the rows), each is moved by a multiple of pi to
    within pi/2 of it, so that angles on both sides of +-90 degrees are not averaged or fitted
    apart. Elsewhere they are returned as they are: a stray PI read near +-90 degrees then stays
    on its own side of the others, where a median weighs it as before.
    """
    a = np.asarray(angles, float)
    w = np.asarray(weights, float)
    if not w.sum() > 0:
        w = np.ones(a.size)
    ref = 0.5 * math.atan2(float(w @ np.sin(2 * a)), float(w @ np.cos(2 * a)))
    if abs(ref) <= math.pi / 4:
        return a
    return ref + (a - ref + math.pi / 2) % math.pi - math.pi / 2


def _weighted_median(values, weights):
    """The weighted median of ``values`` (the plain one where every weight is 0)."""
    v, w = np.asarray(values, float), np.asarray(weights, float)
    if not w.sum() > 0:
        return float(np.median(v))
    order = np.argsort(v, kind="stable")
    cum = np.cumsum(w[order])
    return float(v[order][np.searchsorted(cum, 0.5 * cum[-1])])


def _fold_direction(angle):
    """``angle`` (rad) of a direction, not a vector: folded into (-pi/2, pi/2]."""
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return angle


def _spectral_fringe_angle(img, box, min_fringes=3.0):
    """Angle (rad, in [-pi/2, pi/2]) of the peak of the PI's windowed spectrum, or None.

    None where the PI is off the frame, flat, or its peak lies less than ``min_fringes`` fringes
    across the PI: the window's own spectrum (and the PI's disc) fills the lowest frequencies,
    which are cut below 1.5 fringes.
    """
    r = 0.5 * box.d_px
    m, n = img.shape
    r0, r1 = max(int(math.floor(box.y_px - r)), 0), min(int(math.ceil(box.y_px + r)) + 1, m)
    c0, c1 = max(int(math.floor(box.x_px - r)), 0), min(int(math.ceil(box.x_px + r)) + 1, n)
    if r < 1.0 or r1 - r0 < 3 or c1 - c0 < 3:
        return None
    yy, xx = np.ogrid[r0:r1, c0:c1]
    rho = np.hypot(yy - box.y_px, xx - box.x_px) / r
    w = np.where(rho < 1.0, np.cos(0.5 * np.pi * np.minimum(rho, 1.0)) ** 2, 0.0)
    if not w.sum() > 0:
        return None
    snip = img[r0:r1, c0:c1]
    snip = w * (snip - (w * snip).sum() / w.sum())
    # padding sets the bin the parabola refines; past 1024 bins it buys nothing a PI can resolve
    side = max(snip.shape)
    size = 1 << int(math.ceil(math.log2(max(side, min(4 * side, 1024)))))
    power = np.abs(np.fft.rfft2(snip, (size, size))) ** 2  # half plane fx >= 0: a direction
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    power[np.hypot(fx, fy) < 1.5 / box.d_px] = 0.0
    i, j = np.unravel_index(np.argmax(power), power.shape)
    if not power[i, j] > 0:
        return None

    def vertex(lo, mid, hi):
        den = lo - 2.0 * mid + hi
        return 0.5 * (lo - hi) / den if den < 0 else 0.0
    py = fy[i, 0] + vertex(power[i - 1, j], power[i, j], power[(i + 1) % size, j]) / size
    px = fx[0, j]
    if 0 < j < power.shape[1] - 1:
        px += vertex(power[i, j - 1], power[i, j], power[i, j + 1]) / size
    elif j == 0:
        # on the half plane's edge (fringes along the rows) the bin at -fx is the mirror of the
        # one at +fx and -fy: without it such angles would snap to exactly +-90 degrees
        px += vertex(power[(-i) % size, 1], power[i, 0], power[i, 1]) / size
    if math.hypot(px, py) * box.d_px < min_fringes:
        return None
    return _fold_direction(math.atan2(py, px))


def _drop_glare_partners(img, boxes, roll=0.0):
    """``boxes`` without the dimmer disc of each pair that one particle's glare points make.

    A particle's PI is the union of one defocused disc per glare point: discs of the same
    diameter (same depth), offset along the scattering plane (the sensor's x axis, or the
    direction at ``roll`` for a rolled camera) by a fraction of the particle's image. Of two
    boxes on one line along it (within 2 px or 5 % of the radius), of the same diameter
    (within 2 px or 5 %) and less than 1.5 radii apart along it, the one
    whose disc is dimmer (mean of the frame over 0.8 radii) is that particle's weaker glare
    point, not a particle of its own.
    """
    if len(boxes) < 2:
        return boxes
    level = []
    for b in boxes:
        r = 0.4 * b.d_px
        m, n = img.shape
        r0, r1 = max(int(b.y_px - r), 0), min(int(b.y_px + r) + 2, m)
        c0, c1 = max(int(b.x_px - r), 0), min(int(b.x_px + r) + 2, n)
        yy, xx = np.ogrid[r0:r1, c0:c1]
        disc = np.hypot(yy - b.y_px, xx - b.x_px) <= r
        level.append(float(img[r0:r1, c0:c1][disc].mean()) if disc.any() else -np.inf)
    order = np.argsort(-np.array(level), kind="stable")
    c, s = math.cos(roll), math.sin(roll)
    kept = []
    for i in order:
        b = boxes[i]
        tol = max(2.0, 0.05 * b.d_px)

        def partner(k):
            dx, dy = b.x_px - k.x_px, b.y_px - k.y_px
            along, across = c * dx + s * dy, c * dy - s * dx
            return (abs(across) <= tol and abs(b.d_px - k.d_px) <= tol
                    and abs(along) < 0.75 * (b.d_px + k.d_px) / 2)
        if any(partner(k) for k in kept):
            continue
        kept.append(b)
    keep = {id(b) for b in kept}
    return [b for b in boxes if id(b) in keep]


def _step_fraction(img, box, sectors=32):
    """Share of angular sectors where the band just inside the rim outshines the one outside.

    Intensities of overlapping PIs add, so a PI is brighter just inside its rim than just
    outside all the way round, also where a neighbour covers it; noise and clutter make either
    side the brighter one about equally often. The bands (0.7-0.95 and 1.05-1.3 radii) skip
    the blurred rim itself and average over several pixels, which the thin edge field cannot.
    """
    r = 0.5 * box.d_px
    theta = np.linspace(0.0, 2.0 * np.pi, 3 * sectors, endpoint=False)

    def band(lo, hi):
        rr = r * np.linspace(lo, hi, 6)[:, None]
        v = ndi.map_coordinates(img, [box.y_px + rr * np.sin(theta), box.x_px + rr * np.cos(theta)],
                                order=1, mode="nearest")
        return v.reshape(6, sectors, 3).mean(axis=(0, 2))
    return float(np.mean(band(0.7, 0.95) > band(1.05, 1.3)))


def _gradient_tensor(grad, box):
    """Mean gradient structure tensor (2 x 2, x then y) over the disc of 0.85 radii."""
    gx, gy = grad
    r = 0.425 * box.d_px
    m, n = gx.shape
    r0, r1 = max(int(box.y_px - r) - 1, 0), min(int(box.y_px + r) + 2, m)
    c0, c1 = max(int(box.x_px - r) - 1, 0), min(int(box.x_px + r) + 2, n)
    yy, xx = np.ogrid[r0:r1, c0:c1]
    disc = np.hypot(yy - box.y_px, xx - box.x_px) <= r
    if not disc.any():
        return np.zeros((2, 2))
    x, y = gx[r0:r1, c0:c1][disc], gy[r0:r1, c0:c1][disc]
    xy = float(np.mean(x * y))
    return np.array([[np.mean(x * x), xy], [xy, np.mean(y * y)]])


def _fringe_direction(grad, boxes):
    """Unit vector (x, y) across the fringes of the PIs in ``boxes``, or None.

    The dominant eigenvector of the sum of the PIs' structure tensors, each normalised to
    unit trace so that bright PIs do not outvote dim ones.
    """
    total = np.zeros((2, 2))
    for b in boxes:
        t = _gradient_tensor(grad, b)
        if np.trace(t) > 0:
            total += t / np.trace(t)
    if not np.trace(total) > 0:
        return None
    return np.linalg.eigh(total)[1][:, 1]


def _fringe_anisotropy(grad, box, across):
    """(E_across - E_along) / (E_across + E_along) of the gradient energy in ``box``'s disc.

    ``across`` is the unit vector across the frame's fringes. Isotropic noise gives about 0,
    fringes of that direction up to 1; 0 where there is no direction or no gradient.
    """
    if across is None:
        return 0.0
    t = _gradient_tensor(grad, box)
    along = np.array([-across[1], across[0]])
    e_across, e_along = across @ t @ across, along @ t @ along
    return float((e_across - e_along) / max(e_across + e_along, 1e-12))


def _step_z(img, box, noise, sectors=16):
    """Median over sectors of (mean over 0.6-0.9 radii - mean over 1.1-1.4 radii), in units
    of its standard error from the pixel noise.

    The median over angular sectors ignores sectors where a brighter neighbour lights the
    outside band (fewer than half of them), so a PI in an overlap cluster keeps its score.
    """
    r = 0.5 * box.d_px
    m, n = img.shape
    r0, r1 = max(int(box.y_px - 1.4 * r) - 1, 0), min(int(box.y_px + 1.4 * r) + 2, m)
    c0, c1 = max(int(box.x_px - 1.4 * r) - 1, 0), min(int(box.x_px + 1.4 * r) + 2, n)
    yy, xx = np.ogrid[r0:r1, c0:c1]
    dy, dx = yy - box.y_px, xx - box.x_px
    rad = np.hypot(dy, dx) / r
    sector = (np.floor((np.arctan2(dy, dx) + np.pi) / (2 * np.pi) * sectors).astype(int)
              % sectors)
    sub = img[r0:r1, c0:c1]
    a, o = (rad >= 0.6) & (rad <= 0.9), (rad >= 1.1) & (rad <= 1.4)
    na = np.bincount(sector[a], minlength=sectors)
    no = np.bincount(sector[o], minlength=sectors)
    ok = (na > 0) & (no > 0)
    if ok.sum() < sectors // 2:
        return np.inf  # mostly outside the frame: no judgement
    diff = (np.bincount(sector[a], sub[a], sectors)[ok] / na[ok]
            - np.bincount(sector[o], sub[o], sectors)[ok] / no[ok])
    # The median of K sector means has about pi/2 times the variance of their mean.
    se = max(noise, 1e-12) * math.sqrt(0.5 * math.pi * (1.0 / na[ok].sum() + 1.0 / no[ok].sum()))
    return float(np.median(diff) / se)


def _rim_radius(img, box):
    """``box`` with its diameter moved to the PI's geometric rim, a quarter of the way up.

    The edge field finds the steepest intensity drop. A PI is a coherent image of the
    aperture: at the geometric rim the field has fallen to half its value inside, so the
    intensity to a quarter (Fresnel's knife edge), and the blurred rim's steepest drop lies
    inside it. The rim is taken where the median over directions of the intensity profile
    first falls below outside + 0.25 (inside - outside), inside the median over 0.55-0.85
    radii and outside the median over 1.2-1.5 radii; the median over directions ignores
    neighbours covering less than half the rim. The box is returned unchanged where that step
    is not clear of the profile's noise or the crossing is not within 0.85-1.25 radii.
    """
    r = 0.5 * box.d_px
    n_theta = int(np.clip(round(2.0 * np.pi * r / 2.0), 32, 256))
    theta = np.linspace(0.0, 2.0 * np.pi, n_theta, endpoint=False)
    rho = np.arange(0.5 * r, 1.5 * r + 0.25, 0.25)
    yy = box.y_px + rho[:, None] * np.sin(theta)[None, :]
    xx = box.x_px + rho[:, None] * np.cos(theta)[None, :]
    prof = np.median(ndi.map_coordinates(img, [yy, xx], order=1, mode="nearest"), axis=1)
    inside = np.median(prof[(rho >= 0.55 * r) & (rho <= 0.85 * r)])
    out_band = prof[(rho >= 1.2 * r) & (rho <= 1.5 * r)]
    outside = np.median(out_band)
    noise = 1.4826 * np.median(np.abs(out_band - outside))
    if not inside - outside > _RIM_CONTRAST * max(noise, 1e-12):
        return box
    level = outside + _RIM_LEVEL * (inside - outside)
    start = int(np.searchsorted(rho, 0.85 * r))
    below = np.nonzero(prof[start:] < level)[0]
    if below.size == 0:
        return box
    k = start + int(below[0])
    if k == 0:
        return box
    frac = (prof[k - 1] - level) / max(prof[k - 1] - prof[k], 1e-12)
    rim = rho[k - 1] + frac * (rho[k] - rho[k - 1])
    if not 0.85 * r <= rim <= 1.25 * r:
        return box
    return Box(box.x_px, box.y_px, 2.0 * rim, score=box.score)


def _explain(vx, vy, boxes, pad, half_width, mask=None):
    """Zero the edge field (in place) within ``half_width`` pixels of each box's rim; mark
    those pixels 1 in ``mask`` if given."""
    m, n = vx.shape
    for b in boxes:
        cx, cy, r = b.x_px + pad, b.y_px + pad, 0.5 * b.d_px
        r0, r1 = max(int(cy - r - half_width), 0), min(int(cy + r + half_width) + 2, m)
        c0, c1 = max(int(cx - r - half_width), 0), min(int(cx + r + half_width) + 2, n)
        yy, xx = np.ogrid[r0:r1, c0:c1]
        ring = np.abs(np.hypot(yy - cy, xx - cx) - r) <= half_width
        vx[r0:r1, c0:c1][ring] = 0.0
        vy[r0:r1, c0:c1][ring] = 0.0
        if mask is not None:
            mask[r0:r1, c0:c1][ring] = 1.0


def _accept(vol, radii, peaks, min_dist, threshold, false_rate, edge_tolerance, boxes,
            resolved=False):
    """``boxes`` extended by the peaks that pass the mirror test, refined to sub-pixel; with
    ``resolved``, only peaks whose best radius lies inside the searched range."""
    idx = vol.argmax(axis=0)
    best = np.take_along_axis(vol, idx[None], axis=0)[0]
    if false_rate is not None and len(peaks):
        # Mirror test: noise and clutter give circles with outward edges as often as inward
        # ones, PIs only inward ones. The count of outward circles above a score estimates
        # the false detections above it; raise the threshold until they are a small share.
        outward = -vol.min(axis=0)
        mirror = _peaks(outward, min_dist, threshold)
        neg = np.sort(outward[mirror[:, 0], mirror[:, 1]])
        pos = best[peaks[:, 0], peaks[:, 1]]
        n_pos = np.arange(1, len(pos) + 1)
        n_neg = len(neg) - np.searchsorted(neg, pos, side="left")
        ok = n_neg <= false_rate * n_pos
        peaks = peaks[:np.nonzero(ok)[0].max() + 1] if ok.any() else peaks[:0]

    m, n = best.shape
    boxes = list(boxes)
    for row, col in peaks:
        k = idx[row, col]
        if resolved and not 0 < k < len(radii) - 1:
            # The score still rises beyond the searched range: no circle of a size in it.
            # Noise circles at a low threshold pile up at the smallest radius.
            continue
        r = radii[k]
        if 0 < k < len(radii) - 1:
            r += _parabola_offset(vol[k - 1, row, col], vol[k, row, col],
                                  vol[k + 1, row, col]) * (radii[1] - radii[0])
        sl = vol[k]
        dy = (_parabola_offset(sl[row - 1, col], sl[row, col], sl[row + 1, col])
              if 0 < row < m - 1 else 0.0)
        dx = (_parabola_offset(sl[row, col - 1], sl[row, col], sl[row, col + 1])
              if 0 < col < n - 1 else 0.0)
        x, y = col + dx, row + dy
        outside = max(r - x, r - y, x + r - (n - 1), y + r - (m - 1))
        if outside > edge_tolerance * r:
            continue
        if any(math.hypot(x - b.x_px, y - b.y_px) + r <= 0.5 * b.d_px * 1.05 for b in boxes):
            # A circle inside a stronger PI's disc is that PI's texture or an internally
            # tangent circle sharing an arc of its rim, not a PI of its own.
            continue
        if any(math.hypot(x - b.x_px, y - b.y_px) < min_dist for b in boxes):
            continue
        boxes.append(Box(x, y, 2.0 * r, score=float(np.clip(best[row, col], 0.0, 1.0))))
    return boxes


def _box_from_values(path, line, x, y, d):
    for name, v in (("x_px", x), ("y_px", y), ("d_px", d)):
        if v is None:
            raise ValueError(f"{path}: line {line}: no {name} value (a short row)")
    try:
        return Box(float(x), float(y), float(d))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: line {line}: {exc}") from None


def boxes_from_csv(path):
    """Read PI boxes from a CSV file with a header row.

    Parameters
    ----------
    path : str or Path
        CSV file with columns ``x_px, y_px, d_px`` (centre column, row and diameter, pixels),
        or ``x_px, y_px, radius_px``; other columns are ignored.

    Returns
    -------
    list of Box
        One box per data row, in file order, with ``score`` 1.

    Raises
    ------
    ValueError
        If the file has no header, lacks the columns, or a value is not a finite number
        (diameter or radius must be > 0); the message names the file and line.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ipicl.detect import boxes_from_csv
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "boxes.csv"
    >>> _ = p.write_text("x_px,y_px,radius_px\\n10.5,20,30\\n")
    >>> boxes_from_csv(p)
    [Box(x_px=10.5, y_px=20.0, d_px=60.0, score=1.0)]
    """
    path = Path(path)
    try:
        # utf-8-sig: spreadsheets write a byte-order mark before the header
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc})") from None
    with io.StringIO(text, newline="") as fh:
        reader = csv.DictReader(fh)
        fields = [f.strip() for f in (reader.fieldnames or [])]
        if not fields:
            raise ValueError(f"{path}: empty file, expected a header x_px,y_px,d_px")
        reader.fieldnames = fields
        if "x_px" not in fields or "y_px" not in fields or not (
                "d_px" in fields or "radius_px" in fields):
            raise ValueError(f"{path}: header must hold x_px, y_px and d_px (or radius_px), "
                             f"got {fields}")
        boxes = []
        for line, row in enumerate(reader, start=2):
            if "d_px" in fields:
                d = row["d_px"]
            else:
                try:
                    d = 2.0 * float(row["radius_px"])
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: line {line}: radius_px must be a number, got "
                                     f"{row['radius_px']!r}") from None
            boxes.append(_box_from_values(path, line, row["x_px"], row["y_px"], d))
    return boxes


def boxes_from_labelme(path):
    """Read PI boxes from a labelme JSON file of circle shapes.

    Parameters
    ----------
    path : str or Path
        labelme JSON with a ``shapes`` list; each shape with ``shape_type`` ``"circle"`` has
        two ``points``: the centre and a point on the circle (x = column, y = row, pixels).
        Shapes of other types are ignored.

    Returns
    -------
    list of Box
        One box per circle, in file order, with ``score`` 1.

    Raises
    ------
    ValueError
        If the file is not JSON, has no ``shapes`` list, or a circle does not have two
        distinct finite points.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> from ipicl.detect import boxes_from_labelme
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "frame.json"
    >>> shape = {"shape_type": "circle", "points": [[100, 50], [130, 50]]}
    >>> _ = p.write_text(json.dumps({"shapes": [shape]}))
    >>> boxes_from_labelme(p)
    [Box(x_px=100.0, y_px=50.0, d_px=60.0, score=1.0)]
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from None
    shapes = doc.get("shapes") if isinstance(doc, dict) else None
    if not isinstance(shapes, list):
        raise ValueError(f"{path}: expected a labelme document with a 'shapes' list")
    boxes = []
    for i, shape in enumerate(shapes):
        if not isinstance(shape, dict) or shape.get("shape_type") != "circle":
            continue
        pts = shape.get("points")
        try:
            (cx, cy), (px, py) = [(float(a), float(b)) for a, b in pts]
        except (TypeError, ValueError):
            raise ValueError(f"{path}: shape {i}: a circle needs two points [[x, y], [x, y]], "
                             f"got {pts!r}") from None
        radius = math.hypot(px - cx, py - cy)
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"{path}: shape {i}: circle radius must be finite and > 0 "
                             f"(centre and rim points coincide or are not finite)")
        boxes.append(Box(cx, cy, 2.0 * radius))
    return boxes


def match_circles(detected, truth, tolerance_px):
    """One-to-one matching of detected and true circles by centre distance (Hungarian).

    Parameters
    ----------
    detected, truth : ndarray of shape (K, 3) and (L, 3)
        Columns x, y, r (pixels).
    tolerance_px : float
        Largest centre distance of a match (pixels).

    Returns
    -------
    ndarray of shape (P, 2), int
        Index pairs (i_detected, i_truth).

    Examples
    --------
    >>> import numpy as np
    >>> match_circles(np.array([[0, 0, 5], [50, 50, 5]]), np.array([[51, 49, 5]]), 15).tolist()
    [[1, 0]]
    """
    from scipy.optimize import linear_sum_assignment

    detected = np.asarray(detected, dtype=np.float64).reshape(-1, 3)
    truth = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    if len(detected) == 0 or len(truth) == 0:
        return np.zeros((0, 2), int)
    dist = np.hypot(detected[:, None, 0] - truth[None, :, 0], detected[:, None, 1] - truth[None, :, 1])
    cost = np.where(dist <= tolerance_px, dist, 1e6)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] <= tolerance_px
    return np.stack([rows[ok], cols[ok]], axis=1)
