import numpy as np
import pytest
from skimage.metrics import structural_similarity

from ipicl import mismatch


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ssim_matches_scikit_image(seed):
    rng = np.random.default_rng(seed)
    a = rng.random((41, 57))
    b = 0.7 * a + 0.3 * rng.random((41, 57))
    batch = np.stack([a, b, rng.random((41, 57))])
    ours = mismatch.ssim(batch, a, 1.0)
    ref = [structural_similarity(img, a, data_range=1.0) for img in batch]
    assert np.allclose(ours, ref, rtol=0, atol=1e-6)


def test_position_mismatch_invariant_to_gain_and_offset():
    rng = np.random.default_rng(3)
    obs = rng.random((30, 30))
    assert mismatch.position_mismatch(5 * obs + 7, obs) == pytest.approx(-1.0, abs=1e-12)
    other = rng.random((30, 30))
    assert mismatch.position_mismatch(other, obs) > -0.2


def test_diameter_mismatch_ignores_fringe_phase_but_sees_frequency():
    cols = np.arange(64)
    env = np.exp(-((cols - 32) / 20.0) ** 2)
    img = lambda f, ph: np.tile(env * (1 + np.cos(2 * np.pi * f * cols + ph)), (48, 1))  # noqa: E731
    obs = img(0.11, 0.0)
    same = mismatch.diameter_mismatch(img(0.11, 2.0), obs)
    other = mismatch.diameter_mismatch(img(0.16, 0.0), obs)
    assert same < -0.95
    assert other > same + 0.2
    batch = mismatch.diameter_mismatch(np.stack([img(0.11, 2.0), img(0.16, 0.0)]), obs)
    assert np.allclose(batch, [same, other])


def test_residual_mismatch_is_one_minus_r2_of_a_linear_fit():
    rng = np.random.default_rng(4)
    obs = rng.random((25, 31))
    sims = np.stack([0.5 * obs + 0.4 * rng.random(obs.shape), rng.random(obs.shape), -obs + 0.01 * rng.random(obs.shape)])
    ours = mismatch.residual_mismatch(sims, obs)
    for sim, val in zip(sims, ours):
        slope, icpt = np.polyfit(sim.ravel(), obs.ravel(), 1)
        if slope < 0:  # the gain is constrained to be >= 0: a constant is the best fit then
            slope, icpt = 0.0, obs.mean()
        res = obs.ravel() - slope * sim.ravel() - icpt
        assert val == pytest.approx((res @ res) / ((obs - obs.mean()) ** 2).sum(), rel=1e-10)
    assert ours[2] == pytest.approx(1.0)
    assert mismatch.residual_mismatch(3 * obs - 1, obs) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("obs", [np.zeros((20, 20)), np.ones((20, 20)), np.full((20, 20), 255.0)])
def test_constant_and_saturated_images_give_finite_values(obs):
    sim = np.random.default_rng(0).random((20, 20))
    assert np.isfinite(mismatch.position_mismatch(sim, obs))
    assert np.isfinite(mismatch.diameter_mismatch(sim, obs))
    assert np.isfinite(mismatch.position_mismatch(np.zeros((20, 20)), sim))
    assert mismatch.residual_mismatch(sim, obs) == 1.0


def test_bad_inputs():
    good = np.ones((20, 20))
    with pytest.raises(ValueError, match="obs must be finite"):
        mismatch.position_mismatch(good, np.full((20, 20), np.nan))
    with pytest.raises(ValueError, match="obs must be a 2-D"):
        mismatch.diameter_mismatch(good, np.ones((3, 3)))
    with pytest.raises(ValueError, match="sim must have shape"):
        mismatch.position_mismatch(np.ones((10, 10)), good)
    with pytest.raises(ValueError, match="pad"):
        mismatch.spectrum(good, pad=0)
    with pytest.raises(ValueError, match="data_range"):
        mismatch.ssim(good, good, 0.0)


def _two_glare_points(n=48, freq=0.6):
    x = np.arange(float(n))
    disc = np.exp(-((x[:, None] - n / 2) ** 2 + (x[None, :] - n / 2) ** 2) / 80.0)
    return np.array([disc * np.exp(1j * freq * x[None, :]), 0.7 * disc + 0j])


def test_phase_free_mismatch_is_the_plain_residual_minimised_over_the_glare_phase():
    f = _two_glare_points()
    rng = np.random.default_rng(5)
    obs = np.abs(f[0] * np.exp(2.1j) + f[1]) ** 2 + rng.normal(0, 0.02, f.shape[1:])
    free, dy, dx = mismatch.phase_free_mismatch(f, obs)
    phases = np.linspace(0, 2 * np.pi, 721)
    plain = mismatch.residual_mismatch(np.abs(f[0][None] * np.exp(1j * phases)[:, None, None] + f[1][None]) ** 2, obs)
    # the cross term's amplitude is free too: never above the best phase, and hardly below it
    assert free <= plain.min() + 1e-12
    assert plain.min() - free < 2e-3 * plain.min()
    assert (dy, dx) == (0, 0)
    # a wrong fringe frequency is not rescued by any phase
    assert mismatch.phase_free_mismatch(_two_glare_points(freq=0.5), obs)[0] > 5 * free


def test_phase_free_mismatch_finds_the_shift_with_fixed_images():
    f = _two_glare_points()
    rng = np.random.default_rng(6)
    fixed = rng.random((1,) + f.shape[1:])
    obs = 2.0 * np.roll(np.abs(f[0] * np.exp(0.4j) - f[1]) ** 2, (-2, 1), axis=(0, 1)) + 0.5 * fixed[0] + 3.0
    r, dy, dx = mismatch.phase_free_mismatch(f, obs, fixed, shift=3)
    assert (dy, dx) == (-2, 1)
    assert r < 1e-8
    assert mismatch.phase_free_mismatch(f, obs, fixed, shift=1)[0] > 100 * r
    assert mismatch.phase_free_mismatch(f, obs, shift=3)[0] > 1e-3


def test_phase_free_mismatch_bad_inputs():
    f = _two_glare_points()
    obs = np.abs(f.sum(axis=0)) ** 2
    with pytest.raises(ValueError, match="shift"):
        mismatch.phase_free_mismatch(f, obs, shift=-1)
    with pytest.raises(ValueError, match="fields must have shape"):
        mismatch.phase_free_mismatch(f[:, :40], obs)
    assert mismatch.phase_free_mismatch(f, np.ones_like(obs)) == (1.0, 0, 0)


def test_phase_free_mismatch_of_a_batch_equals_one_call_per_candidate():
    rng = np.random.default_rng(8)
    batch = np.array([_two_glare_points(freq=f) for f in (0.5, 0.6, 0.7)])
    fixed = rng.random((1,) + batch.shape[2:])
    obs = np.roll(np.abs(batch[1, 0] + batch[1, 1]) ** 2, 1, axis=1) + 0.3 * fixed[0]
    obs = obs + rng.normal(0, 0.01, obs.shape)
    res, dy, dx = mismatch.phase_free_mismatch(batch, obs, fixed, shift=2)
    for b, f in enumerate(batch):
        one = mismatch.phase_free_mismatch(f, obs, fixed, shift=2)
        assert res[b] == pytest.approx(one[0], rel=1e-9) and (dy[b], dx[b]) == one[1:]
    assert int(np.argmin(res)) == 1
