"""Saturated pixels: the camera's clipping in the model (``saturation``), against ground truth."""

import numpy as np
import pytest

import ipicl
from ipicl import mismatch, presets, synth
from ipicl.fit import FitSettings
from test_frame import true_boxes


def test_clip_to_camera_recovers_a_clipped_linear_image():
    rng = np.random.default_rng(0)
    sim = rng.random((3, 20, 24))
    obs = np.minimum(4.0 * sim[1] + 0.5, 3.0)
    out = mismatch.clip_to_camera(sim, obs, 3.0)
    # the true model's camera image is the observation; the gain comes from the unclipped pixels alone
    assert np.allclose(out[1], obs, rtol=0, atol=1e-12)
    assert out.max() <= 3.0 and not np.allclose(out[0], obs, atol=1e-3)
    with pytest.raises(ValueError, match="saturation"):
        mismatch.clip_to_camera(sim[0], obs, 0.6)     # fewer than 49 pixels below the level
    with pytest.raises(ValueError, match="saturation"):
        mismatch.clip_to_camera(sim[0], obs, float("nan"))
    with pytest.raises(ValueError, match="saturation must be None or a finite number"):
        FitSettings(saturation="255")


def _two_glare_points():
    x = np.arange(48.0)
    disc = np.exp(-((x[:, None] - 24) ** 2 + (x[None, :] - 24) ** 2) / 80.0)
    f = np.array([disc * np.exp(0.6j * x[None, :]), 0.7 * disc + 0j])
    return f, np.roll(np.abs(f[0] * np.exp(2.1j) + f[1]) ** 2, 2, axis=1)


@pytest.mark.parametrize("shift", [0, 1, 3])
def test_phase_free_mismatch_on_every_pixel_is_the_plain_one(shift):
    f, obs = _two_glare_points()
    rng = np.random.default_rng(0)
    noisy = obs + rng.normal(0.0, 0.02, obs.shape)
    fixed = rng.random((2,) + obs.shape)
    plain = mismatch.phase_free_mismatch(f, noisy + fixed[0], fixed, shift)
    # the masked path computed for a mask that leaves nothing out (the public call skips it then)
    on = mismatch._phase_free_on(mismatch.glare_columns(f[None]), noisy + fixed[0], fixed, shift,
                                 np.ones(obs.shape, bool))
    assert (int(on[1][0]), int(on[2][0])) == plain[1:]
    # not to rounding: the plain path takes a moved column's sum over the window as unmoved (it is
    # zero outside its support), the masked path sums what lies inside (2e-5 apart at 3 px here)
    assert on[0][0] == pytest.approx(plain[0], rel=1e-4)


def test_phase_free_mismatch_leaves_the_saturated_pixels_out():
    f, obs = _two_glare_points()
    level = 0.5 * obs.max()
    clipped = np.minimum(obs, level)
    plain = mismatch.phase_free_mismatch(f, clipped, shift=3)
    kept = mismatch.phase_free_mismatch(f, clipped, shift=3, keep=clipped < level)
    assert plain[0] > 0.01
    assert kept[0] < 1e-8 and kept[1:] == (0, 2)


def _saturated_bubble():
    system = presets.bubble_tank()
    truth = ipicl.Particles(2e-4, -1e-4, 5e-3, 120e-6)
    img = ipicl.render(system, truth, shape=(150, 150), backend="numpy")
    img = img / img.max() + np.random.default_rng(3).normal(0.0, 0.01, img.shape)
    col, row = system.to_pixels(truth.x, truth.y, truth.z, img.shape)
    box = ipicl.Box(float(col[0]) + 0.6, float(row[0]) - 0.4, system.d_pi(5e-3) / system.pixel_pitch + 0.7)
    return system, truth, img, box


def _within_tolerances(system, fit, truth):
    px = system.object_pixel_size
    return (abs(fit.x - truth.x[0]) < 0.5 * px and abs(fit.y - truth.y[0]) < 0.5 * px
            and abs(fit.z - truth.z[0]) < system.dz_per_pixel(truth.z[0]) and abs(fit.d - truth.d[0]) < 1e-6)


def test_saturated_bubble_is_fitted_with_the_cameras_clipping():
    system, truth, img, box = _saturated_bubble()
    level = 0.3
    clipped = np.minimum(img, level)
    assert np.count_nonzero(img >= level) > 300
    plain = ipicl.fit_particle(clipped, system, box)
    # the premise: taken at their value, the clipped peaks pull the fit off and the residual shows it
    assert not _within_tolerances(system, plain, truth) and plain.mismatch["structure"] > 20
    fit = ipicl.fit_particle(clipped, system, box, saturation=level)
    assert fit.status == "ok" and _within_tolerances(system, fit, truth)
    assert fit.mismatch["structure"] < 4
    assert abs(fit.d - truth.d[0]) < 3 * fit.uncertainty["d"] + 1e-9


def test_snippet_without_saturated_pixels_is_fitted_as_without_the_setting():
    system, truth, img, box = _saturated_bubble()
    plain = ipicl.fit_particle(img, system, box)
    above = ipicl.fit_particle(img, system, box, saturation=float(img.max()) + 1.0)
    assert (above.x, above.y, above.z, above.d) == (plain.x, plain.y, plain.z, plain.d)
    assert above.mismatch == plain.mismatch


def test_saturated_overlapping_frame_keeps_every_fringe_branch():
    system = presets.bubble_tank()
    shape = (220, 260)
    img, truth = synth.dense_frame(system, n=5, shape=shape, seed=21, noise_var=0.0,
                                   z_range=(3e-3, 6e-3), d_range=(40e-6, 200e-6))
    img = img + np.random.default_rng(21).normal(0.0, 0.003, shape)
    level = float(np.quantile(img, 0.995))
    clipped = np.minimum(img, level)
    boxes = true_boxes(system, truth, shape, np.random.default_rng(3), err=1.0)
    plain = ipicl.fit_frame(clipped, system, boxes)
    # the premise: taken at their value, the clipped pixels put particles on a neighbouring fringe branch
    assert np.max(np.abs(plain.particles.d - truth.d)) > 0.3e-6
    res = ipicl.fit_frame(clipped, system, boxes, saturation=level)
    px = system.object_pixel_size
    p = res.particles
    assert res.status == ["ok"] * 5
    assert np.all(np.abs(p.x - truth.x) < 0.5 * px) and np.all(np.abs(p.y - truth.y) < 0.5 * px)
    assert np.all(np.abs(p.z - truth.z) < system.dz_per_pixel(truth.z))
    # a branch is 0.36 um here: every particle on its own
    assert np.all(np.abs(p.d - truth.d) < 0.1e-6)


def test_a_rolled_cameras_clipped_pixels_stay_clipped_through_the_turn():
    from ipicl.frames_io import derotate

    system, truth, img, box = _saturated_bubble()
    level = 0.3
    roll = np.radians(7.0)
    # the camera sees the scene turned by its roll and clips it; the fit turns the frame back
    recorded = np.minimum(derotate(img, -roll), level)
    plain = derotate(recorded, roll)
    turned = derotate(recorded, roll, saturation=level)
    n = np.count_nonzero(recorded >= level)
    # the premise: the spline rounds the plateaus' borders below the level (and overshoots inside)
    assert np.count_nonzero(plain >= level) < 0.7 * n and plain.max() > level
    assert abs(np.count_nonzero(turned >= level) - n) < 0.03 * n and turned.max() == level
    # the pixels left below the level are the spline's, untouched
    np.testing.assert_array_equal(turned[turned < level], plain[turned < level])
    fit_plain = ipicl.fit_particle(plain, system, box, saturation=level)
    assert not _within_tolerances(system, fit_plain, truth)
    fit = ipicl.fit_particle(turned, system, box, saturation=level)
    assert fit.status == "ok" and _within_tolerances(system, fit, truth)
    for bad in (float("nan"), "255", True):
        with pytest.raises(ValueError, match="saturation must be a finite number"):
            derotate(recorded, roll, saturation=bad)


def test_model_image_clips_as_the_camera_did():
    from ipicl.plots import model_image

    system = presets.bubble_tank()
    parts = ipicl.Particles([-3e-4, 3e-4], [0.0, 0.0], [2.5e-3, 2.5e-3], [80e-6, 150e-6])
    shape = (112, 128)
    a = ipicl.render(system, parts[0], shape, backend="numpy")
    b = ipicl.render(system, parts[1], shape, backend="numpy")
    level = 1.2
    obs = np.minimum(3.0 * a / a.max() + 1.0 * b / b.max() + 0.2, level)
    assert np.count_nonzero(obs >= level) > 100
    rms = [np.sqrt(np.mean((model_image(system, parts, shape, obs, saturation=s) - obs) ** 2)) for s in (None, level)]
    # the clipped peaks pull the gains off unless they are left out of them
    assert rms[1] < 0.02 * obs.std() < rms[0]
    with pytest.raises(ValueError, match="saturation must be a finite number"):
        model_image(system, parts, shape, obs, saturation=float("inf"))
