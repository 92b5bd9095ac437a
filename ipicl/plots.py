"""Pictures to check a fitted frame: an overlay of detections and fits, and observed | model | residual.

Both are plain RGB arrays (uint8) drawn with Pillow (a dependency of scikit-image), so no plotting
library is needed; :func:`png_bytes` and :func:`write_png` store them.
"""

import io
from pathlib import Path

import numpy as np

from ._saturation import saturation_level

__all__ = ["STATUS_COLOURS", "SMALLEST_SIDE_PX", "overlay", "residual_panels", "model_image", "pi_circles", "png_bytes", "write_png"]

#: Circle colour of a fitted particle by its status (RGB).
STATUS_COLOURS = {
    "ok": (60, 220, 60),
    "at_bound": (255, 200, 0),
    "low_signal": (255, 130, 0),
    "poor_fit": (255, 80, 255),
    "no_fringes": (80, 140, 255),
    "failed": (255, 40, 40),
}
_BOX_COLOUR = (0, 200, 255)

#: Smallest ``max_side`` (pixels) of a picture: below it the labels and circles are unreadable.
SMALLEST_SIDE_PX = 64


def _grey(image, top=None, gamma=0.5):
    """uint8 grey of an image stretched from its 1st percentile to ``top`` (default: 99.5th), with a gamma."""
    img = np.asarray(image, dtype=np.float64)
    lo = float(np.percentile(img, 1.0))
    hi = float(np.percentile(img, 99.5)) if top is None else float(top)
    scaled = np.clip((img - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(img)
    return np.round(255 * scaled ** gamma).astype(np.uint8)


def _font(size):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size only
        return ImageFont.load_default()


# Small frames are enlarged (by a whole factor, pixels kept sharp) to at least this side, so that
# the labels fit.
_MIN_SIDE = 480


def _scale_for(shape, max_side):
    if max_side is not None and int(max_side) < SMALLEST_SIDE_PX:
        raise ValueError(f"max_side must be >= {SMALLEST_SIDE_PX} pixels or None, got {max_side!r}")
    side = max(shape[:2])
    if max_side is not None and side > int(max_side):
        return int(max_side) / side
    return float(max(1, -(-_MIN_SIDE // side)))


def _resized(rgb, scale):
    from PIL import Image

    im = Image.fromarray(rgb)
    if scale != 1.0:
        size = (max(1, round(im.width * scale)), max(1, round(im.height * scale)))
        im = im.resize(size, Image.LANCZOS if scale < 1 else Image.NEAREST)
    return im


def pi_circles(system, particles, shape):
    """Where each particle's image is seen: the disc of its brightest glare point.

    A particle's image is one defocused disc per glare point; they are offset from the particle's
    centre (by up to ``d / 2`` in the object, times the magnification), far apart for large
    bubbles. The brightest one is what the eye (and :func:`ipicl.detect.detect`) takes as the PI.

    Parameters
    ----------
    system : OpticalSystem
    particles : Particles
    shape : (int, int)
        Frame shape (rows, cols).

    Returns
    -------
    ndarray of shape (N, 3)
        Disc centre column, row and diameter d_PI(z) (pixels); the particle centre
        (``system.to_pixels``) for a particle without glare points.

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> pi_circles(s, ipicl.Particles(0.0, 0.0, 3e-3, 50e-6), (128, 128)).shape
    (1, 3)
    """
    col, row = system.to_pixels(particles.x, particles.y, particles.z, shape)
    out = np.c_[np.atleast_1d(col), np.atleast_1d(row),
                np.atleast_1d(system.d_pi(particles.z)) / system.pixel_pitch].astype(np.float64)
    em = particles.emitters(system)
    if len(em):
        ec, er = system.to_pixels(em.x, em.y, em.z, shape)
        power = np.abs(em.amplitude) ** 2
        for i in range(len(particles)):
            idx = np.nonzero(em.group == i)[0]
            if idx.size:
                k = idx[np.argmax(power[idx])]
                out[i, 0], out[i, 1] = np.atleast_1d(ec)[k], np.atleast_1d(er)[k]
    return out


def overlay(image, boxes=(), circles=None, labels=None, status=None, centres=None, max_side=1280):
    """Frame in grey with detection boxes and fitted particles drawn on it.

    Parameters
    ----------
    image : ndarray of shape (M, N)
        The frame.
    boxes : sequence of Box
        Detections, drawn as cyan squares around their disc.
    circles : ndarray of shape (K, 3), optional
        Fitted particle images: centre column, row and diameter (pixels), drawn as circles.
    labels : sequence of str, optional
        One text per circle, written beside it (e.g. ``"81um 4.2mm"``).
    status : sequence of str, optional
        One status per circle; sets its colour (:data:`STATUS_COLOURS`; unknown: white).
    centres : ndarray of shape (K, 2), optional
        Particle centres (column, row; pixels), marked with a cross where they differ from the
        circle's centre (see :func:`pi_circles`).
    max_side : int or None
        Longest side of the frame in the picture (pixels): larger frames are scaled down; None
        keeps the size. Frames under 480 pixels are enlarged by a whole factor to at least that
        (for the labels).

    Returns
    -------
    ndarray of shape (M' + h, N', 3), uint8
        The frame scaled to (M', N') (a frame pixel (col, row) at (col, row) times the scale),
        above a strip of height h (the font's size plus 8 pixels) with the colour legend.

    Examples
    --------
    >>> import numpy as np
    >>> from ipicl import Box
    >>> rgb = overlay(np.random.default_rng(0).random((100, 120)), [Box(50, 40, 30)],
    ...               circles=np.array([[50.5, 40.2, 31.0]]), labels=["80um 4.0mm"], status=["ok"])
    >>> rgb.shape, rgb.dtype
    ((422, 480, 3), dtype('uint8'))
    """
    from PIL import ImageDraw

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty 2-D array, got shape {img.shape}")
    circles = np.zeros((0, 3)) if circles is None else np.asarray(circles, dtype=np.float64).reshape(-1, 3)
    k = len(circles)
    labels = [""] * k if labels is None else list(labels)
    status = ["ok"] * k if status is None else list(status)
    if len(labels) != k or len(status) != k:
        raise ValueError(f"labels and status must have one entry per circle ({k}), "
                         f"got {len(labels)} and {len(status)}")
    from PIL import Image

    scale = _scale_for(img.shape, max_side)
    g = _grey(img)
    frame = _resized(np.stack([g] * 3, axis=-1), scale)
    font_px = max(10, round(14 * min(scale, 1.0)))
    font = _font(font_px)
    # the legend gets a strip of its own below the frame: drawn on the frame it hid the labels
    # of the particles in its top-left corner; below, the frame's pixels keep their coordinates
    strip = font_px + 8
    im = Image.new("RGB", (frame.width, frame.height + strip), (0, 0, 0))
    im.paste(frame, (0, 0))
    draw = ImageDraw.Draw(im)
    width = max(1, round(2 * scale))
    for b in boxes:
        r = 0.5 * b.d_px * scale
        x, y = b.x_px * scale, b.y_px * scale
        draw.rectangle([x - r, y - r, x + r, y + r], outline=_BOX_COLOUR, width=1)
    centres = circles[:, :2] if centres is None else np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    if len(centres) != k:
        raise ValueError(f"centres must have one row per circle ({k}), got {len(centres)}")
    for (x, y, d), (cx, cy), text, st in zip(circles * scale, centres * scale, labels, status):
        if not np.all(np.isfinite([x, y, d])):
            continue
        colour = STATUS_COLOURS.get(st, (255, 255, 255))
        r = 0.5 * d
        draw.ellipse([x - r, y - r, x + r, y + r], outline=colour, width=width)
        if np.isfinite(cx) and np.isfinite(cy) and np.hypot(cx - x, cy - y) > 2:
            arm = max(3.0, 0.08 * d)
            draw.line([cx - arm, cy, cx + arm, cy], fill=colour, width=width)
            draw.line([cx, cy - arm, cx, cy + arm], fill=colour, width=width)
        if text:
            # kept on the frame: a particle at its top or right edge would lose its label
            tx = min(x + 0.72 * r, frame.width - draw.textlength(text, font=font) - 2)
            draw.text((max(2, tx), max(font_px + 2, y - 0.72 * r)), text, fill=colour, font=font, anchor="lb",
                      stroke_width=1, stroke_fill=(0, 0, 0))
    x0 = 4
    for name, colour in STATUS_COLOURS.items():
        draw.text((x0, frame.height + 4), name, fill=colour, font=font, stroke_width=1, stroke_fill=(0, 0, 0))
        x0 += draw.textlength(name + "  ", font=font)
    draw.text((x0, frame.height + 4), "box", fill=_BOX_COLOUR, font=font, stroke_width=1, stroke_fill=(0, 0, 0))
    return np.asarray(im)


def model_image(system, particles, shape, observed, *, backend="numpy", queue=None, precision="double",
                saturation=None):
    """The rendered frame model with one gain per particle and a common background offset.

    The inverse problem fits each particle with its own gain and offset (illumination varies over
    a frame); the picture does the same, so that the residual shows shape, not brightness. The
    background is the frame outside all PI discs, smoothed over a PI diameter (it follows
    illumination gradients); each particle's field is rendered on its own window, scaled by the
    least-squares gain of its intensity against the observed disc less the background, and the
    scaled fields are summed coherently. With ``saturation``, as the fit does
    (``FitSettings.saturation``): the gains are fitted on the disc pixels below the level and the
    model is clipped at it, as the camera clipped the frame.

    Parameters
    ----------
    system : OpticalSystem
    particles : Particles
        Fitted x, y, z, d (m).
    shape : (int, int)
        Frame shape (rows, cols).
    observed : ndarray of shape (M, N)
        The observed frame (sets the gains and the background).
    backend, queue, precision
        Passed to :func:`ipicl.render`.
    saturation : float or None
        The camera's saturation level (the frame's units); None: every pixel at its value.

    Returns
    -------
    ndarray of shape (M, N), float64

    Examples
    --------
    >>> import ipicl
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> p = ipicl.Particles(0.0, 0.0, 3e-3, 100e-6)
    >>> clean = ipicl.render(s, p, (96, 96), backend="numpy")
    >>> obs = 5.0 * clean / clean.max() + 2.0
    >>> model = model_image(s, p, (96, 96), obs)
    >>> bool(np.abs(model - obs).max() < 1e-3 * obs.max())
    True
    """
    from .render import footprints, render

    obs = np.asarray(observed, dtype=np.float64)
    shape = tuple(int(v) for v in shape)
    if obs.shape != shape:
        raise ValueError(f"observed must have the frame shape {shape}, got {obs.shape}")
    if saturation is not None:
        saturation = saturation_level(saturation)
    if len(particles) == 0:
        return np.full(shape, float(np.median(obs)))
    unclipped = np.ones(shape, bool) if saturation is None else obs < saturation
    col, row = system.to_pixels(particles.x, particles.y, particles.z, shape)
    d_px = np.atleast_1d(system.d_pi(particles.z)) / system.pixel_pitch
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    covered = np.zeros(shape, bool)
    discs = []
    for x, y, d in zip(np.atleast_1d(col), np.atleast_1d(row), d_px):
        dist2 = (rr - y) ** 2 + (cc - x) ** 2
        discs.append(dist2 <= (0.5 * d) ** 2)
        # the background stays clear of the PIs' blurred rims and of glare-point offsets
        covered |= dist2 <= (0.6 * d + 3) ** 2
    background = _background(obs, covered, float(np.nanmax(d_px)) if np.isfinite(d_px).any() else 8.0)
    field = np.zeros(shape, np.complex128)
    for i in range(len(particles)):
        one = particles[i]
        # the window holds every glare point's whole footprint: the render is exact inside it
        fc, fr, rc, rq = footprints(system, one.emitters(system), shape)
        if fc.size == 0:
            continue
        r0, c0 = max(0, int(np.floor((fr - rq).min()))), max(0, int(np.floor((fc - rc).min())))
        r1 = min(shape[0], int(np.ceil((fr + rq).max())) + 1)
        c1 = min(shape[1], int(np.ceil((fc + rc).max())) + 1)
        nr, nc = r1 - r0, c1 - c0
        if nr <= 0 or nc <= 0:
            continue
        e = render(system, one, shape, mode="field", window=(r0, c0, nr, nc), backend=backend, queue=queue,
                   precision=precision)
        inten = np.abs(e) ** 2
        mask = discs[i][r0:r0 + nr, c0:c0 + nc] & unclipped[r0:r0 + nr, c0:c0 + nc]
        den = float((inten[mask] ** 2).sum())
        excess = obs[r0:r0 + nr, c0:c0 + nc][mask] - background[r0:r0 + nr, c0:c0 + nc][mask]
        gain = max(0.0, float((excess * inten[mask]).sum()) / den) if den > 0 else 0.0
        field[r0:r0 + nr, c0:c0 + nc] += np.sqrt(gain) * e
    model = np.abs(field) ** 2 + background
    return model if saturation is None else np.minimum(model, saturation)


def _background(obs, covered, scale_px):
    """Smooth background: the frame outside the PI discs, Gaussian-averaged over a PI diameter.

    Real frames have illumination gradients: a single offset would leave each PI on the wrong
    base. A frame covered everywhere falls back to its 5th percentile.
    """
    from scipy import ndimage

    free = (~covered).astype(np.float64)
    if free.sum() < 0.05 * free.size:
        return np.full(obs.shape, float(np.percentile(obs, 5)))
    sigma = max(4.0, scale_px)
    num = ndimage.gaussian_filter(obs * free, sigma, mode="nearest")
    den = ndimage.gaussian_filter(free, sigma, mode="nearest")
    fallback = float(np.median(obs[covered == 0]))
    # where no free pixel lies within a few sigma the ratio is noise: use the free pixels' median
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), fallback)


def _diverging(values, limit):
    """Blue (negative) - white - red (positive) RGB of ``values`` scaled to +-``limit``."""
    t = np.clip(values / limit, -1, 1) if limit > 0 else np.zeros_like(values)
    pos, neg = np.clip(t, 0, 1), np.clip(-t, 0, 1)
    r = 1 - neg
    g = 1 - np.maximum(pos, neg)
    b = 1 - pos
    return np.round(255 * np.stack([r, g, b], axis=-1)).astype(np.uint8)


def residual_panels(observed, model, max_side=1800, titles=("observed", "model", "residual")):
    """Observed | model | residual side by side.

    Observed and model share one grey scale (so their brightness compares); the residual
    ``observed - model`` is blue (model too bright) - white - red (model too dark), scaled to
    the 99.5th percentile of its magnitude, written in the title.

    Parameters
    ----------
    observed, model : ndarray of shape (M, N)
    max_side : int or None
        Width of the whole picture (pixels) when the three panels are wider; None keeps the size.
    titles : (str, str, str)
        Panel titles.

    Returns
    -------
    ndarray of shape (M', 3 N' + gaps, 3), uint8

    Examples
    --------
    >>> import numpy as np
    >>> a = np.random.default_rng(0).random((60, 80))
    >>> residual_panels(a, a).shape
    (140, 488, 3)
    """
    from PIL import Image, ImageDraw

    obs = np.asarray(observed, dtype=np.float64)
    mod = np.asarray(model, dtype=np.float64)
    if obs.ndim != 2 or obs.size == 0 or mod.shape != obs.shape:
        raise ValueError(f"observed and model must be non-empty 2-D arrays of one shape, got {obs.shape} "
                         f"and {mod.shape}")
    res = obs - mod
    top = float(np.percentile(obs, 99.5))
    lo = float(np.percentile(obs, 1.0))
    limit = float(np.percentile(np.abs(res), 99.5))

    def grey(a):
        scaled = np.clip((a - lo) / (top - lo), 0, 1) if top > lo else np.zeros_like(a)
        g = np.round(255 * np.sqrt(scaled)).astype(np.uint8)
        return np.stack([g] * 3, axis=-1)

    gap = 4
    m, n = obs.shape
    scale = _scale_for((m, 3 * n), None if max_side is None else max(SMALLEST_SIDE_PX, int(max_side) - 2 * gap))
    panels = [_resized(p, scale) for p in (grey(obs), grey(mod), _diverging(res, limit))]
    font = _font(14)
    head = 20
    pw, ph = panels[0].size
    sheet = Image.new("RGB", (3 * pw + 2 * gap, ph + head), (0, 0, 0))
    draw = ImageDraw.Draw(sheet)
    names = list(titles)
    names[2] = f"{names[2]} (+-{limit:.3g})"
    for k, (p, name) in enumerate(zip(panels, names)):
        x = k * (pw + gap)
        sheet.paste(p, (x, head))
        draw.text((x + 4, 3), name, fill=(255, 255, 255), font=font)
    return np.asarray(sheet)


def png_bytes(rgb):
    """PNG file content of an RGB (or grey) uint8 array.

    Examples
    --------
    >>> import numpy as np
    >>> png_bytes(np.zeros((4, 4, 3), np.uint8))[:4]
    b'\\x89PNG'
    """
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def write_png(path, rgb):
    """Write an RGB (or grey) uint8 array as a PNG file."""
    Path(path).write_bytes(png_bytes(rgb))
