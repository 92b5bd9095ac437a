"""Synthetic observations with ground truth: noise model and random particle scenes.

Noise (paper sections 4.3 and 5.2, "mean 0.1, variance 0.1 of the normalised image"): the frame
is normalised to a maximum of 1, Gaussian noise of the given mean and variance is added and the
result is clipped to [0, 1], which is what MATLAB's ``imnoise(I, 'gaussian', 0.1, 0.1)`` does to
a double image. This is our reading of the paper; it is heavy noise (standard deviation 0.32 of
the brightest pixel), so ``noise_var`` is a parameter everywhere.
"""

import math

import numpy as np

from .scene import Emitters, Particles

__all__ = ["add_noise", "random_particles", "dense_frame", "cumulative_ioa", "source_density", "pi_masks",
           "write_truth"]


def add_noise(image, rng, mean=0.1, var=0.1, clip=True):
    """Normalise to max 1, add Gaussian noise, clip to [0, 1].

    Parameters
    ----------
    image : ndarray of shape (M, N)
        Non-negative noise-free image.
    rng : numpy.random.Generator
    mean, var : float
        Mean (finite) and variance (finite, >= 0) of the added noise, in units of the image
        maximum.
    clip : bool
        Clip to [0, 1] like a camera's (or imnoise's) range.

    Returns
    -------
    ndarray of shape (M, N), float64

    Examples
    --------
    >>> import numpy as np
    >>> noisy = add_noise(np.ones((4, 4)), np.random.default_rng(0), var=0.0)
    >>> float(noisy.max())
    1.0
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise ValueError("image must be a finite 2-D array")
    mean = _real(mean, "mean")
    var = _real(var, "var")
    if not math.isfinite(mean):
        raise ValueError(f"mean must be finite, got {mean!r}")
    if not (math.isfinite(var) and var >= 0):
        raise ValueError(f"var must be finite and >= 0, got {var!r}")
    top = img.max()
    out = img / top if top > 0 else img.copy()
    out = out + rng.normal(mean, np.sqrt(var), out.shape) if var > 0 else out + mean
    return np.clip(out, 0.0, 1.0) if clip else out


def _real(value, name):
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None


def _range(value, name, above=None):
    """``(low, high)`` as floats, finite, low <= high and, where ``above`` is given, low > above."""
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}") from None
    lo, hi = _real(lo, name), _real(hi, name)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must be finite with low <= high, got {value!r}")
    if above is not None and lo <= above:
        raise ValueError(f"{name} must lie above {above!r} m, got {value!r}")
    return lo, hi


def random_particles(rng, n, x_range=(-1e-3, 1e-3), y_range=(-1e-3, 1e-3), z_range=(1e-3, 8e-3),
                     d_range=(20e-6, 300e-6)):
    """Particles drawn uniformly in the given ranges (metres).

    Parameters
    ----------
    rng : numpy.random.Generator
    n : int
        Number of particles.
    x_range, y_range, z_range, d_range : (float, float)
        Ranges (low, high) of the position and diameter (m): finite, low <= high, d > 0.

    Returns
    -------
    Particles
    """
    ranges = [_range(x_range, "x_range"), _range(y_range, "y_range"), _range(z_range, "z_range"),
              _range(d_range, "d_range", above=0.0)]
    return Particles(*(rng.uniform(lo, hi, n) for lo, hi in ranges))


def pi_masks(system, particles, shape):
    """Boolean discs of diameter d_PI at each particle's PI centre, shape (N, M, N_cols)."""
    col, row = system.to_pixels(particles.x, particles.y, particles.z, shape)
    r = 0.5 * system.d_pi(particles.z) / system.pixel_pitch
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    masks = [(rr - y) ** 2 + (cc - x) ** 2 <= rad ** 2 for x, y, rad in zip(col, row, np.atleast_1d(r))]
    # no particles still gives a stack of frames, (0, M, N_cols)
    return np.array(masks, dtype=bool).reshape((-1,) + rr.shape)


def cumulative_ioa(system, particles, shape):
    """Cumulative intersection over area of each PI (paper eq. 34-35).

    The fraction of a PI's geometric disc that other PIs cover.

    Parameters
    ----------
    system : OpticalSystem
    particles : Particles
    shape : (int, int)
        Frame shape (rows, cols).

    Returns
    -------
    ndarray of shape (N,), in [0, 1]
    """
    masks = pi_masks(system, particles, shape)
    cover = masks.sum(axis=0)
    area = masks.sum(axis=(1, 2))
    shared = (masks & (cover[None] > 1)).sum(axis=(1, 2))
    return np.where(area > 0, shared / np.maximum(area, 1), 0.0)


def source_density(system, particles, shape):
    """Source density S = sum(pi/4 d_PI^2) / frame area (PI diameters in pixels)."""
    d_px = np.atleast_1d(system.d_pi(particles.z)) / system.pixel_pitch
    return float(np.sum(np.pi / 4 * d_px ** 2) / (shape[0] * shape[1]))


def dense_frame(system, n=None, density=None, shape=(512, 512), seed=0, z_range=(1e-3, 8e-3),
                d_range=(20e-6, 300e-6), noise_var=0.1, noise_mean=0.1, overlap=True, brightness="physical",
                max_tries=100000):
    """A random frame of many particles with its ground truth.

    Particles are drawn uniformly in z and d and so that their whole PI lies in the frame, until
    ``n`` particles or the source density ``density`` is reached; with ``overlap=False`` a draw
    whose PI would overlap an earlier one is rejected.

    Parameters
    ----------
    system : OpticalSystem
    n : int, optional
        Number of particles.
    density : float, optional
        Target source density S = sum(pi/4 d_PI^2) / A_image (used when ``n`` is None).
    shape : (int, int)
        Frame shape (rows, cols), a crop of the sensor centre.
    seed : int
        Seed; the same seed gives the same frame.
    z_range, d_range : (float, float)
        Depth and diameter ranges (m): finite, low <= high, z > -``system.focal_depth``, d > 0.
        Draws whose PI does not fit in ``shape`` are redrawn (z is then uniform over the depths
        whose PI fits); at least the smallest PI of ``z_range`` must fit.
    noise_var, noise_mean : float
        Noise of :func:`add_noise` (variance 0 for a noise-free, still normalised, frame).
    overlap : bool
        Allow PIs to overlap.
    brightness : {"physical", "equal"}
        ``"physical"``: each PI as bright as the scattering model makes it (intensity ~ d^2 /
        z^2, a range of 1e3 and more over the default ranges, so the noise, relative to the
        brightest PI, buries the dimmest); ``"equal"``: every particle's glare points scaled so
        that its PI alone peaks at the same intensity, as each single PI of the paper's
        table-1 protocol is normalised. Fitting such a frame needs ``free_amplitude=True``.

    Returns
    -------
    image : ndarray of shape (rows, cols)
    truth : Particles
        Ground truth; ``system.to_pixels(truth.x, truth.y, truth.z, shape)`` are the PI centres.

    Examples
    --------
    >>> from ipicl import presets, synth
    >>> img, truth = synth.dense_frame(presets.bubble_tank(), n=3, shape=(200, 200), seed=1)
    >>> img.shape, len(truth)
    ((200, 200), 3)
    """
    from .render import render

    if (n is None) == (density is None):
        raise ValueError("give exactly one of n (particle count) or density (source density)")
    if n is not None and (int(n) != n or n < 1):
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if density is not None and not 0 < density < 5:
        raise ValueError(f"density must be in (0, 5), got {density!r}")
    if brightness not in ("physical", "equal"):
        raise ValueError(f"brightness must be 'physical' or 'equal', got {brightness!r}")
    z_range = _range(z_range, "z_range", above=-system.focal_depth)
    d_range = _range(d_range, "d_range", above=0.0)
    rows, cols = system._frame_shape(shape)
    # the PI centre is drawn in [r + 1, size - 2 - r]: the disc needs 2 r + 3 pixels
    z_near = 0.0 if z_range[0] <= 0 <= z_range[1] else min(z_range, key=abs)
    if system.d_pi(z_near) / system.pixel_pitch + 3 > min(rows, cols):
        raise ValueError(f"no PI of z_range {z_range!r} m fits in shape {(rows, cols)!r}: the smallest, "
                         f"{system.d_pi(z_near) / system.pixel_pitch:.1f} px at z = {z_near!r} m, needs "
                         f"d_PI + 3 pixels in rows and cols")
    rng = np.random.default_rng(seed)
    xs, ys, zs, ds, discs = [], [], [], [], []
    area = 0.0
    for _ in range(max_tries):
        z = rng.uniform(*z_range)
        d = rng.uniform(*d_range)
        r = 0.5 * system.d_pi(z) / system.pixel_pitch
        low, col_high, row_high = r + 1, cols - 1 - r - 1, rows - 1 - r - 1
        if low > min(col_high, row_high):
            continue
        col = rng.uniform(low, col_high)
        row = rng.uniform(low, row_high)
        if not overlap and any((col - c) ** 2 + (row - q) ** 2 < (r + s) ** 2 for c, q, s in discs):
            continue
        x, y = system.from_pixels(col, row, z, (rows, cols))
        xs.append(float(x))
        ys.append(float(y))
        zs.append(z)
        ds.append(d)
        discs.append((col, row, r))
        area += np.pi * r * r
        # checked after a placement, so that one on the last try still counts
        if (n is not None and len(xs) >= n) or (density is not None and area / (rows * cols) >= density):
            break
    else:
        raise ValueError("could not place the requested particles: lower n or density, or allow overlap")
    truth = Particles(np.array(xs), np.array(ys), np.array(zs), np.array(ds))
    scene = truth
    if brightness == "equal":
        em = truth.emitters(system)
        peak = np.array([render(system, em, (rows, cols), backend="numpy", groups=[i]).max() for i in range(len(truth))])
        scene = Emitters(em.x, em.y, em.z, em.amplitude / np.sqrt(peak)[em.group], em.group)
    clean = render(system, scene, (rows, cols), backend="numpy")
    return add_noise(clean, rng, mean=noise_mean, var=noise_var), truth


def write_truth(path, system, truth, shape):
    """Ground truth next to a frame: x, y, z, d (m) and col, row, d_px (pixels) per particle."""
    from .io import write_table

    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    write_table(path, {"x": truth.x, "y": truth.y, "z": truth.z, "d": truth.d, "col": col, "row": row,
                       "d_px": np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch})
