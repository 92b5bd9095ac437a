import numpy as np
import pytest

import ipicl
from ipicl import presets
from ipicl.baseline import fft_bb, fringe_frequency
from ipicl.optics import aliasing_limit
from ipicl.scattering import emitter_table


def test_fringe_frequency_sub_bin():
    n = np.arange(90)
    for f in (0.05, 0.123, 0.31):
        assert fringe_frequency(1 + np.cos(2 * np.pi * f * n + 0.4)) == pytest.approx(f, rel=2e-3)


@pytest.mark.parametrize("z", [3e-3, 5e-3, 7e-3])
@pytest.mark.parametrize("d", [30e-6, 80e-6, 160e-6])
def test_fft_bb_exact_on_isolated_unaliased_pi(z, d):
    s = presets.bubble_tank()
    assert d < aliasing_limit(s, z=z)
    img = ipicl.render(s, ipicl.Particles(0.0, 0.0, z, d), (160, 160), backend="numpy")
    col, row = s.to_pixels(0.0, 0.0, z, (160, 160))
    res = fft_bb(img, s, ipicl.Box(float(col), float(row), s.d_pi(z) / s.pixel_pitch))
    assert res.d == pytest.approx(d, rel=0.01)
    assert res.z == pytest.approx(z, rel=1e-9)
    assert 0 < res.spread < 0.1 * d


def test_fft_bb_error_grows_with_box_diameter_error():
    s = presets.bubble_tank()
    z, d = 5e-3, 150e-6
    img = ipicl.render(s, ipicl.Particles(0.0, 0.0, z, d), (160, 160), backend="numpy")
    col, row = s.to_pixels(0.0, 0.0, z, (160, 160))
    exact = fft_bb(img, s, ipicl.Box(float(col), float(row), s.d_pi(z) / s.pixel_pitch)).d
    off = fft_bb(img, s, ipicl.Box(float(col), float(row), s.d_pi(z) / s.pixel_pitch + 1)).d
    assert abs(off - d) > 3 * abs(exact - d)  # the z error propagates into d (paper section 2.1)


def test_fft_bb_bad_input():
    s = presets.bubble_tank()
    img = np.zeros((50, 50))
    with pytest.raises(ValueError, match="outside"):
        fft_bb(img, s, ipicl.Box(80.0, 10.0, 20.0))
    with pytest.raises(ValueError, match="finite"):
        fft_bb(np.full((50, 50), np.nan), s, ipicl.Box(25.0, 25.0, 20.0))
    with pytest.raises(ValueError, match="no fringe"):
        fft_bb(img, s, ipicl.Box(25.0, 25.0, 2.0))


def _isolated(system, z, d, shape):
    img = ipicl.render(system, ipicl.Particles(0.0, 0.0, z, d), shape, backend="numpy")
    col, row = system.to_pixels(0.0, 0.0, z, shape)
    return img, ipicl.Box(float(col), float(row), system.d_pi(z) / system.pixel_pitch)


@pytest.mark.parametrize("system, z, d, rel", [
    # bubbles at 60 deg: four glare points, the strongest fringes from the close p = 0 / p = 1 pair;
    # few fringes across the PI, so the sub-bin peak is good to a few percent only
    (presets.bubble_tank(scattering_angle=np.radians(60.0)), 7e-3, 200e-6, 0.03),
    (presets.bubble_tank(scattering_angle=np.radians(60.0)), 7e-3, 300e-6, 0.03),
    # droplets at 150 deg: three glare points, the widest pair not the strongest
    (presets.single_lens(scattering_angle=np.radians(150.0)), 5e-3, 80e-6, 0.01),
    (presets.single_lens(scattering_angle=np.radians(150.0)), 5e-3, 250e-6, 0.01),
])
def test_fft_bb_more_than_two_glare_points(system, z, d, rel):
    _, _, valid = emitter_table(system, [d], system.scattering_angle)
    assert valid.sum() > 2
    assert d < aliasing_limit(system, z=z)
    img, box = _isolated(system, z, d, (140, 140))
    res = fft_bb(img, system, box)
    assert res.d == pytest.approx(d, rel=rel)
    assert 0 < res.spread < 0.1 * d


def test_fft_bb_in_front_of_focus():
    s = presets.bubble_tank()
    z, d = -5e-3, 120e-6
    img, box = _isolated(s, z, d, (160, 160))
    res = fft_bb(img, s, box, side=-1)
    assert res.z == pytest.approx(z, rel=1e-9)
    assert res.d == pytest.approx(d, rel=0.01)
    assert 0 < res.spread < 0.1 * d
    assert fft_bb(img, s, box).z > 0  # the default side is beyond focus


def test_fringe_frequency_no_peak():
    for flat in (np.zeros(80), np.ones(80), np.full(80, 0.1), np.full(80, -3e5)):
        assert np.isnan(fringe_frequency(flat))
    with pytest.raises(ValueError, match="signal must be finite"):
        fringe_frequency(np.full(80, np.nan))
    with pytest.raises(ValueError, match="no fringe"):
        fft_bb(np.zeros((160, 160)), presets.bubble_tank(), ipicl.Box(80.0, 80.0, 70.0))


def test_fft_bb_bad_pad_and_box():
    s = presets.bubble_tank()
    img, box = _isolated(s, 5e-3, 80e-6, (160, 160))
    for pad in (0, -1, 1.5, True, "10"):
        with pytest.raises(ValueError, match="pad must be an integer >= 1"):
            fft_bb(img, s, box, pad=pad)
        with pytest.raises(ValueError, match="pad must be an integer >= 1"):
            fringe_frequency(np.cos(np.arange(80.0)), pad=pad)
    with pytest.raises(ValueError, match="box must be an ipicl.Box"):
        fft_bb(img, s, (box.x_px, box.y_px, box.d_px))
    assert fft_bb(img, s, box, pad=np.int64(4)).d == pytest.approx(80e-6, rel=0.01)
