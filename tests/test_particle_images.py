"""Physics of rendered particle images (PIs) against closed forms, not against the renderer's code path.

* fringe frequency on the sensor f = (d/2)|dw| / (lambda0 |B_tot(z)|) (paper eq. 1-2, reduced B),
  measured by FFT of the rendered PI;
* the no-interference PI is the union of discs of diameter d_PI centred on the glare points' images;
* fringes run perpendicular to the scattering plane (x-z): the 2-D spectrum peak has row frequency 0;
* glare-point intensities follow |S_GP|^2, incoherent images add, fringe visibility is
  2|S_a S_b| / (|S_a|^2 + |S_b|^2).

Everything here renders with ``backend="numpy"`` (the float64 reference) on small frames.
"""

import math

import numpy as np
import pytest

import ipicl
from ipicl import presets
from ipicl.optics import aliasing_limit
from ipicl.scattering import emitter_table, fringe_separation, glare_points

from helpers import (FRINGE_FREQ_RTOL, FRINGE_MIN_COUNT, FRINGE_MIN_PI_PX, FRINGE_NYQUIST_FRACTION, GP_RATIO_RTOL,
                     GP_TABLE_RTOL, PI_SUPPORT_IOU)

MEDIA = {
    # bubbles in water at 99 deg: glare points p = 0 and p = 2 (q = -1)
    "bubble": lambda **kw: presets.bubble_tank(**kw),
    # droplets in air at 60 deg: p = 0 and p = 1 on opposite sides
    "droplet": lambda **kw: presets.single_lens(scattering_angle=math.radians(60.0), **kw),
}
DIAMETERS = (20e-6, 50e-6, 120e-6, 300e-6)
DEPTHS = (1e-3, 3e-3, 8e-3)


def predicted_frequency(system, d, z):
    """(d/2)|dw| / (lambda0 |B_tot(z)|) in cycles per pixel."""
    dw = fringe_separation(system.relative_index, system.scattering_angle)
    return 0.5 * d * dw / (system.wavelength * abs(float(system.b_tot(z)))) * system.pixel_pitch


def render_pi(system, d, z, mode="intensity", x=0.0, y=0.0, margin_px=8):
    """Square window of the sensor frame around one particle's PI, numpy float64 reference.

    Returns the image, the particle and ``to_px(x, y)``: pixel (col, row) of a point of the
    particle's plane in the window.
    """
    r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
    n = int(2.6 * r_px) + 2 * margin_px
    scene = ipicl.Particles(x, y, z, d)
    col, row = system.to_pixels(x, y, z)
    r0 = int(round(float(row))) - n // 2
    c0 = int(round(float(col))) - n // 2
    img = ipicl.render(system, scene, mode=mode, backend="numpy", window=(r0, c0, n, n))

    def to_px(px, py):
        c, r = system.to_pixels(px, py, z)
        return c - c0, r - r0

    return img, scene, to_px


def fringe_frequency_fft(signal, pad=16):
    """Peak frequency (cycles per sample) of a 1-D signal: Hann window, zero-padding, parabolic
    interpolation of the log-magnitude around the highest bin above the lowest natural bin."""
    x = np.asarray(signal, dtype=np.float64)
    x = x - x.mean()
    n_fft = x.size * pad
    mag = np.abs(np.fft.rfft(x * np.hanning(x.size), n_fft))
    k = int(np.argmax(mag[pad:-1])) + pad
    y0, y1, y2 = np.log(mag[k - 1:k + 2])
    return (k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)) / n_fft


def interference_signal(system, d, z):
    """Fringe term (coherent minus incoherent intensity) averaged along the rows of the PI's
    central band, over the columns inside the PI."""
    img, scene, to_px = render_pi(system, d, z)
    inc, _, _ = render_pi(system, d, z, mode="incoherent_intensity")
    c0, r0 = to_px(0.0, 0.0)
    r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
    rows = np.abs(np.arange(img.shape[0]) - r0) < 0.3 * r_px
    cols = np.abs(np.arange(img.shape[1]) - c0) < 0.9 * r_px
    return (img - inc)[rows].mean(axis=0)[cols]


def _skip_reason(system, d, z):
    nyquist = 0.5
    f = predicted_frequency(system, d, z)
    if d > aliasing_limit(system, z=z):
        return f"aliased: {f:.3f} cycles/px > Nyquist"
    if f > FRINGE_NYQUIST_FRACTION * nyquist:
        return f"near Nyquist: {f:.3f} cycles/px > {FRINGE_NYQUIST_FRACTION} x Nyquist"
    d_px = system.d_pi(z) / system.pixel_pitch
    if d_px < FRINGE_MIN_PI_PX:
        return f"PI of {d_px:.0f} px < {FRINGE_MIN_PI_PX} px: its Fresnel ripple is sampled by too few pixels"
    n_fringes = f * d_px
    if n_fringes < FRINGE_MIN_COUNT:
        return f"{n_fringes:.1f} fringes across the PI < {FRINGE_MIN_COUNT}"
    return None


@pytest.mark.parametrize("z", DEPTHS, ids=lambda v: f"z{v * 1e3:g}mm")
@pytest.mark.parametrize("d", DIAMETERS, ids=lambda v: f"d{v * 1e6:g}um")
@pytest.mark.parametrize("medium", sorted(MEDIA))
def test_fringe_frequency_matches_eq1(medium, d, z):
    system = MEDIA[medium]()
    reason = _skip_reason(system, d, z)
    if reason:
        pytest.skip(reason)
    expected = predicted_frequency(system, d, z)
    measured = fringe_frequency_fft(interference_signal(system, d, z))
    assert measured == pytest.approx(expected, rel=FRINGE_FREQ_RTOL), (
        f"{medium} d={d * 1e6:g} um z={z * 1e3:g} mm: FFT {measured:.5f} vs eq. 1 {expected:.5f} cycles/px")


def test_fringe_grid_has_measured_and_skipped_cases():
    """The grid above covers aliased, near-Nyquist, too-few-fringe and measured cases for both media."""
    counts = {}
    for medium, make in MEDIA.items():
        system = make()
        for d in DIAMETERS:
            for z in DEPTHS:
                reason = _skip_reason(system, d, z)
                key = (medium, "measured" if reason is None else reason.split(":")[0].split(" ")[0])
                counts[key] = counts.get(key, 0) + 1
    for medium in MEDIA:
        assert counts.get((medium, "measured"), 0) >= 5
        assert counts.get((medium, "aliased"), 0) >= 2


def test_aliased_pi_shows_a_lower_frequency():
    """Past the aliasing limit the sampled fringes appear at |f - k| (k integer): never at f."""
    system = MEDIA["droplet"]()
    d, z = 160e-6, 3e-3  # 0.66 cycles/px predicted
    expected = predicted_frequency(system, d, z)
    assert d > aliasing_limit(system, z=z)
    measured = fringe_frequency_fft(interference_signal(system, d, z))
    assert measured == pytest.approx(1.0 - expected, abs=0.02)


def _disc_masks(system, d, z, shape, to_px, x=0.0):
    """Pixel masks of discs of diameter d_PI at the images of the glare points (x_p - w d / 2)."""
    theta = float(system.scattering_angle_at(x, z))
    gp = glare_points(system, d, theta)
    r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    masks = []
    for w in gp.w:
        col, row = to_px(x - w * d / 2, 0.0)
        masks.append((cc - col) ** 2 + (rr - row) ** 2 < r_px ** 2)
    return gp, masks, r_px


def _plateau(system, z, amplitude, r_px):
    """Geometric plateau of one glare point's disc: its power |S|^2 pi a^2 / (lambda^2 B1^2)
    (a top-hat aperture of radius a) spread over pi r_px^2 pixels."""
    a = 0.5 * system.aperture_diameter
    b1 = float(system.b1(z))
    return abs(amplitude) ** 2 * a ** 2 / (system.wavelength ** 2 * b1 ** 2) / r_px ** 2


def _iou(a, b):
    return np.count_nonzero(a & b) / np.count_nonzero(a | b)


def test_incoherent_pi_is_union_of_shifted_discs():
    """A 300 um bubble 3 mm behind focus: its two glare-point discs are 24 px apart (d_PI = 44 px).

    Parallel polarisation at 99 deg makes the two glare points similar in strength (|S2/S0|^2 = 1.5),
    so one threshold finds both discs' edges: a diffracted edge passes 1/4 of its plateau intensity
    at the geometric shadow line (knife edge: amplitude 1/2), so the threshold is 1/4 of the
    geometric mean of the two plateaus, between the two discs' edge levels.
    """
    system = MEDIA["bubble"](polarisation="parallel")
    d, z = 300e-6, 3e-3
    img, scene, to_px = render_pi(system, d, z, mode="incoherent_intensity", margin_px=20)
    gp, masks, r_px = _disc_masks(system, d, z, img.shape, to_px)
    assert len(masks) == 2
    levels = [_plateau(system, z, s, r_px) for s in gp.amplitude]
    support = img > 0.25 * math.sqrt(levels[0] * levels[1])
    union = masks[0] | masks[1]
    assert _iou(support, union) > PI_SUPPORT_IOU
    # the offset is real: one disc at the particle centre does not describe the support
    c0, r0 = to_px(0.0, 0.0)
    rr, cc = np.mgrid[:img.shape[0], :img.shape[1]]
    centred = (cc - c0) ** 2 + (rr - r0) ** 2 < r_px ** 2
    assert _iou(support, centred) < 0.7
    # offset between the disc centres on the sensor: (d/2)|dw| times the lateral magnification
    offset_px = 0.5 * d * abs(gp.w[0] - gp.w[1]) * system.sensor_distance / float(system.b1(z)) / system.pixel_pitch
    assert offset_px > 0.5 * r_px


def test_strong_glare_point_disc_perpendicular():
    """Perpendicular polarisation (|S2/S0|^2 = 0.11): 1/4 of the strong plateau (knife-edge level)
    outlines the p = 0 disc; the weak disc adds only 0.11 of it."""
    system = MEDIA["bubble"]()
    d, z = 300e-6, 3e-3
    img, scene, to_px = render_pi(system, d, z, mode="incoherent_intensity", margin_px=20)
    gp, masks, r_px = _disc_masks(system, d, z, img.shape, to_px)
    strong = int(np.argmax(np.abs(gp.amplitude)))
    assert gp.order[strong] == 0
    level = _plateau(system, z, gp.amplitude[strong], r_px)
    assert _iou(img > 0.25 * level, masks[strong]) > PI_SUPPORT_IOU


@pytest.mark.parametrize("medium,d,z,offset", [
    ("bubble", 120e-6, 5e-3, (0.0, 0.0)),
    ("droplet", 80e-6, 6e-3, (0.0, 0.0)),
    ("droplet", 80e-6, 6e-3, (4e-4, -6e-4)),   # off axis: theta changes, fringes stay vertical
])
def test_fringes_perpendicular_to_scattering_plane(medium, d, z, offset):
    system = MEDIA[medium]()
    img, scene, to_px = render_pi(system, d, z, x=offset[0], y=offset[1], margin_px=4)
    inc, _, _ = render_pi(system, d, z, mode="incoherent_intensity", x=offset[0], y=offset[1], margin_px=4)
    c0, r0 = to_px(scene.x[0], scene.y[0])
    half = int(0.6 * 0.5 * system.d_pi(z) / system.pixel_pitch)
    r0, c0 = int(round(float(r0))), int(round(float(c0)))
    patch = (img - inc)[r0 - half:r0 + half, c0 - half:c0 + half]
    n = patch.shape[0]
    win = np.outer(np.hanning(n), np.hanning(n))
    pad = 8
    spec = np.abs(np.fft.fft2(patch * win, s=(pad * n, pad * n)))
    spec[:, 0] = 0.0  # column frequency 0 (row-direction structure) cannot be the fringes
    kr, kc = np.unravel_index(np.argmax(spec), spec.shape)
    f_row = np.fft.fftfreq(pad * n)[kr]
    f_col = abs(np.fft.fftfreq(pad * n)[kc])
    theta = float(system.scattering_angle_at(scene.x[0], z))
    dw = fringe_separation(system.relative_index, theta)
    expected = 0.5 * d * dw / (system.wavelength * abs(float(system.b_tot(z)))) * system.pixel_pitch
    assert abs(f_row) <= 1.0 / (pad * n)  # within one zero-padded bin of the column-frequency axis
    assert f_col == pytest.approx(expected, rel=0.03)  # coarse: 2-D peak on a small patch


def _single_gp_images(system, d, z, mode):
    """Each glare point rendered alone as an Emitters object, with emitter_table's amplitude."""
    n = int(2.6 * 0.5 * system.d_pi(z) / system.pixel_pitch) + 16
    shape = (n, n)
    x, y = system.from_pixels(0.5 * (n - 1), 0.5 * (n - 1), z, shape)
    theta = system.scattering_angle_at(x, z)
    w, amp, valid = emitter_table(system, [d], np.atleast_1d(theta))
    images = []
    for j in np.nonzero(valid[0])[0]:
        em = ipicl.Emitters([x - w[0, j] * d / 2], [y], [z], [amp[0, j]], [0])
        images.append(ipicl.render(system, em, shape, mode=mode, backend="numpy"))
    return images, amp[0][valid[0]], w[0][valid[0]], ipicl.Particles(x, y, z, d), shape


@pytest.mark.parametrize("medium,d,z", [("bubble", 120e-6, 5e-3), ("droplet", 80e-6, 6e-3)])
def test_glare_point_intensity_ratio_and_incoherent_sum(medium, d, z):
    system = MEDIA[medium]()
    images, amp, w, particle, shape = _single_gp_images(system, d, z, "intensity")
    assert len(images) == 2
    # the incoherent PI of the particle is the sum of its glare points' images
    inc = ipicl.render(system, particle, shape, mode="incoherent_intensity", backend="numpy")
    assert np.allclose(inc, images[0] + images[1], rtol=1e-10, atol=1e-12 * inc.max())
    # plateau ratio: median over the central 40 % of each disc, each around its own centre
    r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    plateaus = []
    for img, wj in zip(images, w):
        col, row = system.to_pixels(particle.x[0] - wj * d / 2, particle.y[0], z, shape)
        central = (cc - col) ** 2 + (rr - row) ** 2 < (0.4 * r_px) ** 2
        plateaus.append(np.median(img[central]))
    expected = abs(amp[0] / amp[1]) ** 2
    assert plateaus[0] / plateaus[1] == pytest.approx(expected, rel=GP_RATIO_RTOL)
    # and |S| agrees with the directly evaluated glare points (C_p interpolation error only)
    direct = glare_points(system, d, float(system.scattering_angle_at(particle.x[0], z)))
    assert np.allclose(np.sort(np.abs(direct.amplitude)), np.sort(np.abs(amp)), rtol=GP_TABLE_RTOL)


@pytest.mark.parametrize("medium,d,z", [("bubble", 120e-6, 5e-3), ("droplet", 80e-6, 6e-3)])
def test_fringe_visibility_follows_amplitudes(medium, d, z):
    """Along the central row, I = A (1 + V cos(2 pi f x + phi)) with V = 2|S_a S_b| / (|S_a|^2 + |S_b|^2)."""
    system = MEDIA[medium]()
    _, amp, w, particle, shape = _single_gp_images(system, d, z, "intensity")
    img = ipicl.render(system, particle, shape, backend="numpy")
    col0, row0 = system.to_pixels(particle.x[0], particle.y[0], z, shape)
    r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
    cols = np.nonzero(np.abs(np.arange(shape[1]) - col0) < 0.4 * r_px)[0]
    rows = slice(int(round(float(row0))) - 1, int(round(float(row0))) + 2)
    signal = img[rows][:, cols].mean(axis=0)
    f = predicted_frequency(system, d, z)
    basis = np.stack([np.ones(cols.size), np.cos(2 * np.pi * f * cols), np.sin(2 * np.pi * f * cols)], 1)
    c, *_ = np.linalg.lstsq(basis, signal, rcond=None)
    visibility = math.hypot(c[1], c[2]) / c[0]
    sa, sb = abs(amp[0]), abs(amp[1])
    assert visibility == pytest.approx(2 * sa * sb / (sa ** 2 + sb ** 2), rel=GP_RATIO_RTOL)
