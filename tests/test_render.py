import dataclasses
import math

import numpy as np
import pytest

import ipicl
from ipicl import presets
from ipicl.aperture import gaussian_expansion, profile
from ipicl.render import MODES

from helpers import RENDER_RTOL, rel_l2


def random_tracers(system, shape, n, rng, z_range=(0.5e-3, 8e-3), spill=0.1):
    rows, cols = shape
    z = rng.uniform(*z_range, n)
    col = rng.uniform(-spill * cols, (1 + spill) * cols, n)
    row = rng.uniform(-spill * rows, (1 + spill) * rows, n)
    x, y = system.from_pixels(col, row, z, shape)
    amp = rng.uniform(0.2, 2.0, n) * np.exp(2j * np.pi * rng.random(n))
    return ipicl.Tracers(x, y, z, amp)


@pytest.mark.parametrize("seed,shape,n", [(0, (97, 131), 7), (1, (256, 200), 25), (2, (64, 64), 1),
                                          (3, (333, 17), 12)])
@pytest.mark.parametrize("mode", MODES)
def test_opencl_matches_numpy_reference(queue, precision, seed, shape, n, mode):
    system = presets.bubble_tank()
    scene = random_tracers(system, shape, n, np.random.default_rng(seed))
    ref = ipicl.render(system, scene, shape, mode=mode, backend="numpy")
    img = ipicl.render(system, scene, shape, mode=mode, precision=precision, queue=queue, backend="opencl")
    assert img.shape == shape
    assert img.dtype == (np.complex128 if mode == "field" else
                         (np.float32 if precision == "single" else np.float64))
    assert np.all(np.isfinite(img))
    assert rel_l2(img, ref) <= RENDER_RTOL[precision]


@pytest.mark.parametrize("fast_math", [False, True])
def test_fast_math_both_ways(queue, fast_math):
    system = presets.bubble_tank()
    scene = random_tracers(system, (128, 160), 10, np.random.default_rng(5))
    ref = ipicl.render(system, scene, (128, 160), backend="numpy")
    img = ipicl.render(system, scene, (128, 160), queue=queue, backend="opencl", fast_math=fast_math)
    assert rel_l2(img, ref) <= RENDER_RTOL["single"]


def test_window_and_oversample_consistent(queue):
    system = presets.bubble_tank()
    scene = random_tracers(system, (120, 150), 6, np.random.default_rng(7))
    full = ipicl.render(system, scene, (120, 150), queue=queue, precision="double")
    win = ipicl.render(system, scene, (120, 150), queue=queue, precision="double", window=(30, 40, 50, 61))
    assert np.allclose(win, full[30:80, 40:101], rtol=1e-12, atol=1e-12 * full.max())
    over = ipicl.render(system, scene, (120, 150), oversample=3, backend="numpy")
    over_cl = ipicl.render(system, scene, (120, 150), oversample=3, queue=queue, precision="double")
    assert rel_l2(over_cl, over) <= RENDER_RTOL["double"]


def test_field_mode_intensity_consistent(queue):
    system = presets.bubble_tank()
    scene = random_tracers(system, (90, 100), 5, np.random.default_rng(11))
    field = ipicl.render(system, scene, (90, 100), mode="field", queue=queue, precision="double")
    inten = ipicl.render(system, scene, (90, 100), mode="intensity", queue=queue, precision="double")
    assert np.allclose(np.abs(field) ** 2, inten, rtol=1e-10, atol=1e-12 * inten.max())


def direct_field(system, x1, y1, z, x2, y2, amplitude=1.0, terms=10):
    """Collins integral of one point source, evaluated by brute-force 2-D quadrature over the aperture.

    Independent of the renderer's closed form: it integrates (-i / (lambda B))^2 exp(i k/(2B) [...])
    through M1 to the aperture, multiplies by the Gaussian-expanded aperture and propagates with M2.
    """
    lam = system.wavelength
    k = 2 * np.pi / lam
    a = system.aperture_diameter / 2
    m1 = system.m1(z)
    m2 = system.m2()
    A1, B1, D1 = m1[0, 0], m1[0, 1], m1[1, 1]
    A2, B2, D2 = m2[0, 0], m2[0, 1], m2[1, 1]
    n = 1601
    rho = np.linspace(-2.2 * a, 2.2 * a, n)
    h = rho[1] - rho[0]
    X, Y = np.meshgrid(rho, rho)
    A, B = gaussian_expansion(terms)
    T = profile(np.hypot(X, Y) / a, terms)
    out = []
    for u, v in zip(np.atleast_1d(x2), np.atleast_1d(y2)):
        e1 = np.exp(1j * k / (2 * B1) * (A1 * (x1 ** 2 + y1 ** 2) - 2 * (x1 * X + y1 * Y) + D1 * (X ** 2 + Y ** 2)))
        e2 = np.exp(1j * k / (2 * B2) * (A2 * (X ** 2 + Y ** 2) - 2 * (X * u + Y * v) + D2 * (u ** 2 + v ** 2)))
        val = (-1j / (lam * B1)) * (-1j / (lam * B2)) * np.sum(e1 * T * e2) * h * h
        out.append(amplitude * val)
    return np.array(out)


@pytest.mark.parametrize("z", [1.5e-3, 4e-3])
def test_closed_form_field_matches_collins_quadrature(z):
    system = presets.bubble_tank(sensor_shape=(64, 64))
    x1, y1 = 5e-5, -3e-5
    em = ipicl.Emitters([x1], [y1], [z], [1.0], [0])
    field = ipicl.render(system, em, (64, 64), mode="field", backend="numpy", footprint=4.0)
    col, row = system.to_pixels(x1, y1, z, (64, 64))
    picks = [(int(round(float(row))) + dr, int(round(float(col))) + dc) for dr, dc in ((0, 0), (3, -5), (-6, 2))]
    sgn = system.sensor_sign()
    pitch = system.pixel_pitch
    cax, rax = system.axis_pixel((64, 64))
    x2 = [sgn * pitch * (c - cax) for _, c in picks]
    y2 = [sgn * pitch * (r - rax) for r, _ in picks]
    ref = direct_field(system, x1, y1, z, np.array(x2), np.array(y2)) * pitch
    # the renderer drops the on-axis phase k n (focal depth + layers) + k s and keeps k n z
    got = np.array([field[r, c] for r, c in picks])
    ratio = got / ref
    assert np.allclose(np.abs(ratio), 1.0, rtol=2e-3)
    assert np.allclose(ratio / ratio[0], 1.0, atol=3e-3)  # one common phase for every pixel


def fine_system(factor=8):
    s = presets.bubble_tank()
    return dataclasses.replace(s, pixel_pitch=s.pixel_pitch / factor)


@pytest.mark.parametrize("z", [0.5e-3, 1e-3, 2e-3, 4e-3, 7e-3, 10e-3])
def test_rendered_pi_diameter_matches_d_pi(queue, z):
    system = fine_system(4 if z > 3e-3 else 10)
    d_px = system.d_pi(z) / system.pixel_pitch
    n = int(d_px * 1.6) | 1
    img = ipicl.render(system, ipicl.Tracers(0.0, 0.0, z), (n, n), queue=queue, precision="double")
    yy, xx = np.mgrid[:n, :n] - n // 2
    r = np.hypot(xx, yy)
    # a uniform disc of diameter D has <r^2> = D^2 / 8; robust to the Fresnel ripple near focus
    d_moment = np.sqrt(8 * np.sum(img * r ** 2) / img.sum())
    assert d_moment == pytest.approx(d_px, rel=0.02)
    if z >= 1.5e-3:  # enough Fresnel zones for a plateau: 50 % of the plateau amplitude
        amp = np.sqrt(img)
        plateau = np.median(amp[r < 0.2 * d_px])
        d_half = 2 * np.sqrt(np.count_nonzero(amp > 0.5 * plateau) / np.pi)
        assert d_half == pytest.approx(d_px, rel=0.02)


def test_intensity_falls_with_defocus_and_power_is_conserved(queue):
    system = fine_system(2)
    a = system.aperture_diameter / 2
    t = np.linspace(0, 1.25, 4001)
    eta = np.sum(np.abs(profile(t)) ** 2 * 2 * t) * (t[1] - t[0])  # power fraction of the expansion
    peaks, ratios = [], []
    for z in (1e-3, 2e-3, 4e-3, 8e-3):
        d_px = system.d_pi(z) / system.pixel_pitch
        n = int(d_px * 1.6) | 1
        img = ipicl.render(system, ipicl.Tracers(0.0, 0.0, z), (n, n), queue=queue, precision="double")
        b1 = float(system.b1(z))
        expected = np.pi * a ** 2 / (system.wavelength ** 2 * b1 ** 2) * eta
        ratios.append(img.sum() / expected)
        peaks.append(np.median(img[n // 2 - 2:n // 2 + 3, n // 2 - 2:n // 2 + 3]) * d_px ** 2)
    assert np.allclose(ratios, 1.0, atol=0.03)
    assert np.allclose(np.array(peaks) / peaks[0], 1.0, atol=0.15)  # plateau ~ 1 / d_PI^2


def test_emitter_outside_frame_contributes_what_falls_inside(queue):
    system = presets.bubble_tank()
    z = 4e-3
    x, y = system.from_pixels(-10.0, 50.0, z, (100, 100))
    scene = ipicl.Tracers(x, y, z)
    img = ipicl.render(system, scene, (100, 100), queue=queue, precision="double")
    big = ipicl.render(system, scene, (100, 160), queue=queue, precision="double", window=None)
    assert img.max() > 0
    x2, y2 = system.from_pixels(20.0, 50.0, z, (100, 160))
    assert np.allclose(img, ipicl.render(system, ipicl.Tracers(x2, y2, z), (100, 160), queue=queue,
                                         precision="double", window=(0, 30, 100, 100)), rtol=1e-9,
                       atol=1e-12 * img.max())
    assert big.shape == (100, 160)


def test_empty_scene_and_far_away_emitters(queue):
    system = presets.bubble_tank()
    far = ipicl.Tracers(1.0e-1, 0.0, 4e-3)
    assert not ipicl.render(system, far, (32, 48), queue=queue).any()
    assert not ipicl.render(system, far, (32, 48), backend="numpy").any()


@pytest.mark.parametrize("kwargs,match", [
    (dict(mode="hologram"), "mode"),
    (dict(precision="half"), "precision"),
    (dict(shape=(0, 10)), "shape"),
    (dict(shape=(10, -1)), "shape"),
    (dict(oversample=0), "oversample"),
    (dict(mode="field", oversample=2), "oversample"),
    (dict(footprint=0.5), "footprint"),
    (dict(terms=7), "terms"),
    (dict(window=(0, 0, 0, 5)), "window"),
    (dict(backend="cuda"), "backend"),
])
def test_bad_render_arguments(kwargs, match):
    system = presets.bubble_tank()
    args = dict(shape=(16, 16))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ipicl.render(system, ipicl.Tracers(0.0, 0.0, 4e-3), **args)


@pytest.mark.parametrize("kwargs,match", [
    (dict(x=[np.nan], y=[0.0], z=[1e-3]), "x"),
    (dict(x=["a"], y=[0.0], z=[1e-3]), "x"),
    (dict(x=[0.0, 1.0], y=[0.0, 1.0, 2.0], z=[1e-3]), "y"),
    (dict(x=[0.0], y=[0.0], z=[1e-3], amplitude=[np.inf]), "amplitude"),
    (dict(x=[[0.0]], y=[0.0], z=[1e-3]), "x"),
])
def test_bad_tracers(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ipicl.Tracers(**kwargs)


def test_bad_particles():
    with pytest.raises(ValueError, match="d must be > 0"):
        ipicl.Particles(0.0, 0.0, 1e-3, -1e-6)
    with pytest.raises(ValueError, match="z"):
        ipicl.Particles(0.0, 0.0, np.nan, 1e-4)


def test_z_outside_medium_rejected():
    system = presets.bubble_tank()
    with pytest.raises(ValueError, match="z must be"):
        ipicl.render(system, ipicl.Tracers(0.0, 0.0, -1.0), (16, 16), backend="numpy")


def test_per_group_images_add_up(queue):
    system = presets.bubble_tank()
    scene = ipicl.Particles([-2e-4, 1e-4, 3e-4], [0.0, 5e-5, -1e-4], [3e-3, 4e-3, 5e-3], [60e-6, 120e-6, 200e-6])
    shape = (140, 160)
    full = ipicl.render(system, scene, shape, mode="incoherent_intensity", queue=queue, precision="double")
    parts = [ipicl.render(system, scene, shape, mode="incoherent_intensity", queue=queue, precision="double",
                          groups=[g]) for g in range(3)]
    assert all(p.any() for p in parts)
    assert rel_l2(sum(parts), full) < 1e-12
    alone = ipicl.render(system, scene[1], shape, mode="field", backend="numpy")
    group = ipicl.render(system, scene, shape, mode="field", backend="numpy", groups=[1])
    assert rel_l2(group, alone) < 1e-12


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("oversample", [1, 2])
def test_render_each_equals_one_render_per_group(mode, oversample):
    if mode == "field" and oversample > 1:
        pytest.skip("field mode has no oversampling")
    system = presets.bubble_tank()
    rng = np.random.default_rng(5)
    n = 9
    # particles of different sizes, some reaching past the window's edge and one entirely
    # outside it
    col = np.r_[rng.uniform(20, 100, n - 1), 400.0]
    row = np.r_[rng.uniform(20, 80, n - 1), 300.0]
    z = rng.uniform(2e-3, 6e-3, n)
    x, y = system.from_pixels(col, row, z, (300, 400))
    scene = ipicl.Particles(x, y, z, rng.uniform(30e-6, 280e-6, n))
    window = (10, 15, 90, 110)
    each = ipicl.render_each(system, scene, (300, 400), mode=mode, window=window, oversample=oversample)
    assert each.shape == (n, 90, 110)
    for g in range(n):
        one = ipicl.render(system, scene, (300, 400), mode=mode, window=window, oversample=oversample,
                           backend="numpy", groups=[g])
        if g == n - 1:
            assert not np.any(each[g]) and not np.any(one)
        else:
            assert np.any(one)
            assert rel_l2(each[g], one) < 1e-12


def test_render_each_emitter_groups():
    system = presets.bubble_tank()
    em = ipicl.Particles([0.0, 2e-5], 0.0, 4e-3, [150e-6, 90e-6]).emitters(system)
    glare = ipicl.Emitters(em.x, em.y, em.z, em.amplitude, np.arange(len(em)))
    fields = ipicl.render_each(system, glare, (128, 128), mode="field")
    both = ipicl.render(system, em, (128, 128), mode="field", backend="numpy")
    assert rel_l2(fields.sum(axis=0), both) < 1e-12
    # groups of unequal size, not sorted
    em3 = ipicl.Particles([0.0, 2e-5, -3e-5], [0.0, 1e-5, 0.0], [3e-3, 4e-3, 5e-3],
                          [150e-6, 90e-6, 40e-6]).emitters(system)
    groups = np.array([2, 0, 0, 1, 0, 2])
    mixed = ipicl.Emitters(em3.x, em3.y, em3.z, em3.amplitude, groups)
    each = ipicl.render_each(system, mixed, (128, 128))
    for g in range(3):
        assert rel_l2(each[g], ipicl.render(system, mixed, (128, 128), backend="numpy", groups=[g])) < 1e-12
    with pytest.raises(ValueError, match="group"):
        ipicl.render_each(system, ipicl.Emitters(em.x, em.y, em.z, em.amplitude, 2 * np.arange(len(em))),
                          (128, 128))


def test_render_each_on_opencl_matches_the_numpy_batch(queue):
    system = presets.bubble_tank()
    scene = ipicl.Particles([-2e-4, 1e-4, 3e-4], [0.0, 5e-5, -1e-4], [3e-3, 4e-3, 5e-3], [60e-6, 120e-6, 200e-6])
    ref = ipicl.render_each(system, scene, (140, 160))
    img = ipicl.render_each(system, scene, (140, 160), backend="opencl", precision="double", queue=queue)
    assert img.shape == ref.shape == (3, 140, 160)
    for a, b in zip(img, ref):
        assert rel_l2(a, b) <= RENDER_RTOL["double"]
    with pytest.raises(ValueError, match="backend"):
        ipicl.render_each(system, scene, (140, 160), backend="cuda")


@pytest.mark.parametrize("view", [np.s_[...], np.s_[1, 3:90, 2:77], np.s_[0, 5, :], np.s_[:, ::3, 1::2]])
def test_abs2_rounds_as_real_squared_plus_imag_squared(view):
    # the fits are the same bit for bit only if |z|^2 is rounded as it always was
    from ipicl.render import abs2

    rng = np.random.default_rng(5)
    z = (rng.standard_normal((3, 97, 83)) + 1j * rng.standard_normal((3, 97, 83))) * 10.0 ** rng.uniform(-8, 8, (3, 97, 83))
    v = z[view]
    assert np.array_equal(abs2(v), v.real ** 2 + v.imag ** 2)
    assert abs2(v).shape == v.shape


def test_a_particle_seen_past_0_or_pi_is_refused_by_name():
    # theta_0 + atan(x / (n B_1)) leaves [0, pi] for x > 0 at a backscatter angle of pi
    system = presets.bubble_tank(scattering_angle=math.pi)
    with pytest.raises(ValueError, match=r"particle 1 at x = 0\.0001 m.*outside \[0, pi\]"):
        ipicl.render(system, ipicl.Particles([-1e-4, 1e-4], 0.0, 4e-3, 100e-6), (64, 64), backend="numpy")
    assert ipicl.render(system, ipicl.Particles(-1e-4, 0.0, 4e-3, 100e-6), (64, 64), backend="numpy").max() > 0
