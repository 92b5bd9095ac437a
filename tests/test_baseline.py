import numpy as np
import pytest

import ipicl
from ipicl import presets
from ipicl.baseline import fft_bb, fringe_frequency
from ipicl.optics import aliasing_limit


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
