import numpy as np
import pytest

import ipicl
from ipicl import presets, synth


def test_dense_frame_pi_that_barely_fits_or_does_not():
    s = presets.bubble_tank()
    shape = (96, 96)
    z = s.z_from_d_pi(92.9 * s.pixel_pitch)  # 2 r + 3 = 95.9 pixels: fits with 0.1 px to spare
    _, truth = synth.dense_frame(s, n=1, shape=shape, z_range=(z, z), noise_var=0.0)
    col, row = s.to_pixels(truth.x, truth.y, truth.z, shape)
    r = 0.5 * 92.9
    assert r + 1 <= col[0] <= shape[1] - 2 - r and r + 1 <= row[0] <= shape[0] - 2 - r
    z = s.z_from_d_pi(93.5 * s.pixel_pitch)  # 2 r + 3 = 96.5 pixels
    with pytest.raises(ValueError, match=r"z_range .* fits in shape \(96, 96\)"):
        synth.dense_frame(s, n=1, shape=shape, z_range=(z, z))
    # a range whose far end does not fit still draws from its near end
    _, truth = synth.dense_frame(s, n=3, shape=shape, z_range=(2e-3, z), noise_var=0.0)
    assert np.all(s.d_pi(truth.z) / s.pixel_pitch + 3 <= 96)


def test_dense_frame_placed_on_the_last_try():
    _, truth = synth.dense_frame(presets.bubble_tank(), n=1, shape=(200, 200), noise_var=0.0, max_tries=1)
    assert len(truth) == 1
    with pytest.raises(ValueError, match="could not place"):
        synth.dense_frame(presets.bubble_tank(), n=2, shape=(200, 200), noise_var=0.0, max_tries=1)


def test_no_particles():
    s = presets.bubble_tank()
    empty = ipicl.Particles([], [], [], [])
    masks = synth.pi_masks(s, empty, (50, 60))
    assert masks.shape == (0, 50, 60) and masks.dtype == bool
    assert synth.cumulative_ioa(s, empty, (50, 60)).shape == (0,)


def test_add_noise_bad_mean_or_var():
    img, rng = np.ones((4, 4)), np.random.default_rng(0)
    for mean in (np.nan, np.inf, "a", None):
        with pytest.raises(ValueError, match="mean must be"):
            synth.add_noise(img, rng, mean=mean)
    for var in (np.nan, np.inf, -0.1, "a"):
        with pytest.raises(ValueError, match="var must be"):
            synth.add_noise(img, rng, var=var)
    noisy = synth.add_noise(img, rng, mean=-0.25, var=0.0, clip=False)
    assert np.all(noisy == 0.75)


@pytest.mark.parametrize("name, value", [
    ("z_range", (5e-3, 2e-3)), ("z_range", (np.nan, 2e-3)), ("z_range", (1e-3, np.inf)), ("z_range", 5e-3),
    ("d_range", (300e-6, 20e-6)), ("d_range", (np.nan, 20e-6)), ("d_range", (0.0, 20e-6)),
    ("d_range", (-1e-6, 20e-6)),
])
def test_bad_ranges(name, value):
    s = presets.bubble_tank()
    with pytest.raises(ValueError, match=name):
        synth.dense_frame(s, n=1, shape=(200, 200), **{name: value})
    with pytest.raises(ValueError, match=name):
        synth.random_particles(np.random.default_rng(0), 2, **{name: value})


def test_dense_frame_z_range_outside_the_medium():
    s = presets.bubble_tank()
    with pytest.raises(ValueError, match="z_range must lie above"):
        synth.dense_frame(s, n=1, z_range=(-2 * s.focal_depth, 1e-3))
