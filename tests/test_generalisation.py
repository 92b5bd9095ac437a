"""The public fitting API on cases away from the presets it was tuned on: other optical systems,
boxes no depth gives, image dtypes and scales, and honest statuses and uncertainties."""

import numpy as np
import pytest

import ipicl
from ipicl import presets
from ipicl.fit import FitSettings, _Problem


@pytest.fixture(scope="module")
def bubble_image():
    system = presets.bubble_tank()
    return system, ipicl.render(system, ipicl.Particles(0.0, 0.0, 5e-3, 100e-6), shape=(120, 120), backend="numpy")


@pytest.mark.parametrize("d_px", [5000.0, 1e6])
def test_box_diameter_no_depth_gives_is_refused_in_pixels(bubble_image, d_px):
    # beyond focus the bubble preset's PI grows towards D_a |M| = 4139.5 px
    system, img = bubble_image
    with pytest.raises(ValueError, match=r"box d_px must be in \(0, 4139.\d+\) pixels.*beyond focus.*got") as err:
        ipicl.fit_particle(img, system, ipicl.Box(60.0, 60.0, d_px))
    assert "m beyond focus" not in str(err.value)


def test_box_diameter_range_in_front_of_focus_and_astigmatic(bubble_image):
    system, img = bubble_image
    # in front of focus the PI is largest at the tank's wall
    high = system.d_pi(-system.focal_depth * (1 - 1e-12)) / system.pixel_pitch
    with pytest.raises(ValueError, match=r"box d_px must be in \(0, .*in front of focus \(side=-1\)"):
        ipicl.fit_particle(img, system, ipicl.Box(60.0, 60.0, 1.01 * high), side=-1)
    # between an astigmatic system's x and y foci the mean PI diameter does not fix z
    astig = presets.bubble_tank(focal_length=(0.105, 0.107))
    low = astig.d_pi(max(astig._axis_foci())) / astig.pixel_pitch
    with pytest.raises(ValueError, match=rf"box d_px must be in \({low:.4g}\d*, .* pixels"):
        ipicl.fit_particle(img, astig, ipicl.Box(60.0, 60.0, 0.5 * low))


def test_box_interval_reaching_past_the_smallest_astigmatic_diameter_is_clipped():
    # a box just above the smallest diameter with a wide trust interval: the interval's part
    # that no depth gives is left out, not refused
    astig = presets.bubble_tank(focal_length=(0.105, 0.107))
    low = astig.d_pi(max(astig._axis_foci())) / astig.pixel_pitch
    img = np.random.default_rng(0).random((200, 200))
    prob = _Problem(img, astig, ipicl.Box(100.0, 100.0, low + 1.0), 3.0, FitSettings())
    assert np.isfinite(prob.lower).all() and prob.lower[2] >= max(astig._axis_foci())


def test_parameters_an_unseen_model_does_not_constrain_get_the_interval_spread(bubble_image):
    # a negative image: the gain is held at 0, so no parameter changes the model image; the
    # curvature's pseudo-inverse called x, y and z exact (uncertainty 0)
    system, img = bubble_image
    col, row = system.to_pixels(0.0, 0.0, 5e-3, img.shape)
    fit = ipicl.fit_particle(-img, system, ipicl.Box(float(col), float(row), system.d_pi(5e-3) / system.pixel_pitch))
    assert fit.status == "low_signal"
    assert all(np.isfinite(v) and v > 0 for v in fit.uncertainty.values()), fit.uncertainty
    # at most the uniform spread of its search interval, which it is here
    px = system.object_pixel_size
    assert fit.uncertainty["x"] == pytest.approx(2 * px / np.sqrt(12), rel=0.05)


@pytest.mark.parametrize("x_px,y_px", [(130.0, 60.0), (-3.0, 60.0), (60.0, 119.6)])
def test_box_centre_off_the_image_is_refused_naming_the_range(bubble_image, x_px, y_px):
    system, img = bubble_image
    with pytest.raises(ValueError, match=r"box x_px must be in \[-0.5, 119.5\] and y_px in \[-0.5, 119.5\] pixels"):
        ipicl.fit_particle(img, system, ipicl.Box(x_px, y_px, 40.0))
    # in a frame the same box is a failed particle, reported with that message
    res = ipicl.fit_frame(img, system, [ipicl.Box(x_px, y_px, 40.0)], polish=False, ensemble=0, sweeps=1)
    assert res.status == ["failed"] and "x_px must be in" in res.fits[0].message


@pytest.mark.parametrize("d_range", [(1e-9, 1.0), (20e-6, 1e-2), (0.5e-6, 300e-6)])
def test_d_range_beyond_the_scattering_model_is_refused_up_front(bubble_image, d_range):
    # the model holds size parameters pi d n / lambda of 10-20000: 1.27 um to 2.54 mm here; each
    # particle failed alone, with the model's message, and a frame came back all "failed"
    system, img = bubble_image
    box = ipicl.Box(60.0, 60.0, 40.0)
    with pytest.raises(ValueError, match=r"d_range must lie within \[1.27e-06, 0.002541\] m for this system"):
        ipicl.fit_particle(img, system, box, d_range=d_range)
    with pytest.raises(ValueError, match=r"d_range must lie within"):
        ipicl.fit_frame(img, system, [box], d_range=d_range)


@pytest.mark.parametrize("kwargs,match", [
    (dict(branches="a"), "branches"), (dict(branches=None), "branches"), (dict(branches=True), "branches"),
    (dict(branch_dchi2="a"), "branch_dchi2"), (dict(branch_dchi2=None), "branch_dchi2"),
    (dict(polish_scan_um="a"), "polish_scan_um"), (dict(polish_scan_um=None), "polish_scan_um"),
])
def test_settings_of_the_wrong_type_are_refused_by_name(bubble_image, kwargs, match):
    system, img = bubble_image
    with pytest.raises(ValueError, match=match):
        ipicl.fit_particle(img, system, ipicl.Box(60.0, 60.0, 40.0), **kwargs)


@pytest.mark.parametrize("kwargs,match", [
    (dict(sweeps="a"), "sweeps"), (dict(sweeps=None), "sweeps"), (dict(joint_max="a"), "joint_max"),
    (dict(joint_max=None), "joint_max"), (dict(workers=None), "workers"), (dict(workers="2"), "workers"),
    (dict(split="yes"), "split"), (dict(system="bubble"), "system must be an ipicl.OpticalSystem"),
])
def test_frame_arguments_of_the_wrong_type_are_refused_by_name(bubble_image, kwargs, match):
    system, img = bubble_image
    system = kwargs.pop("system", system)
    with pytest.raises(ValueError, match=match):
        ipicl.fit_frame(img, system, [ipicl.Box(60.0, 60.0, 40.0)], **kwargs)


def test_a_system_of_the_wrong_type_is_refused_by_name(bubble_image):
    _, img = bubble_image
    with pytest.raises(ValueError, match="system must be an ipicl.OpticalSystem, got NoneType"):
        ipicl.fit_particle(img, None, ipicl.Box(60.0, 60.0, 40.0))


def test_a_diameter_on_the_end_of_d_range_names_d_range():
    # the box bounds x, y and z, d_range bounds d: a wider box would not free it
    system = presets.bubble_tank()
    shape = (120, 120)
    img = ipicl.render(system, ipicl.Particles(0.0, 0.0, 4.5e-3, 300e-6), shape=shape, backend="numpy")
    col, row = system.to_pixels(0.0, 0.0, 4.5e-3, shape)
    fit = ipicl.fit_particle(img, system, ipicl.Box(float(col), float(row), system.d_pi(4.5e-3) / system.pixel_pitch))
    assert fit.status == "at_bound"
    assert fit.message.endswith("on the bound of the search interval (d: d_range 20-300 um)"), fit.message
    assert "d" in fit.on_bound and set(fit.on_bound) <= set("xyzd")
    assert ", ".join(fit.on_bound) + " on the bound" in fit.message
    assert abs(fit.d - 300e-6) < 1e-8


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("kind", ["gaussian", "clipped", "8-bit"])
def test_residual_structure_of_white_noise_is_of_order_one(seed, kind):
    # white noise of any level, clipping or quantisation: |N(0, 1)| per axis, the larger of two
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.1, 0.3, (90, 110))
    if kind == "clipped":
        noise = np.clip(noise, 0.0, 1.0)
    elif kind == "8-bit":
        noise = np.round(np.clip(noise, 0.0, 1.0) * 255)
    assert ipicl.mismatch.residual_structure(noise) < 4.0


def test_residual_structure_sees_a_gradient_the_noise_hides():
    rng = np.random.default_rng(0)
    ramp = np.linspace(0.0, 0.1, 110)[None, :] * np.ones((90, 1))
    noise = rng.normal(0.0, 0.1, (90, 110))
    assert ipicl.mismatch.residual_structure(noise) < 4.0
    assert ipicl.mismatch.residual_structure(noise + ramp) > 6.0
    assert ipicl.mismatch.residual_structure(np.full((5, 5), 3.0)) == 0.0
    with pytest.raises(ValueError, match="residual must be finite"):
        ipicl.mismatch.residual_structure(np.where(noise > 0.2, np.nan, noise))


def _noisy_bubble(extra):
    system = presets.bubble_tank()
    z = 5e-3
    img = ipicl.render(system, ipicl.Particles(0.0, 0.0, z, 120e-6), shape=(150, 150), backend="numpy")
    rng = np.random.default_rng(3)
    img = extra(img / img.max()) + rng.normal(0.0, 0.01, img.shape)
    col, row = system.to_pixels(0.0, 0.0, z, img.shape)
    return system, img, ipicl.Box(float(col) + 0.3, float(row) - 0.3, system.d_pi(z) / system.pixel_pitch + 0.4)


def test_fit_reports_the_structure_its_model_leaves_in_the_residual():
    """A background gradient the model has no term for: the fit's residual keeps it, and the
    particle says so (ground truth: the same particle without the gradient)."""
    system, clean, box = _noisy_bubble(lambda im: im)
    fit = ipicl.fit_particle(clean, system, box)
    assert fit.status == "ok" and abs(fit.d - 120e-6) < 0.05e-6
    assert 0.0 <= fit.mismatch["structure"] < 4.0
    ramp = np.linspace(0.0, 0.3, clean.shape[1])[None, :]
    system, tilted, box = _noisy_bubble(lambda im: im + ramp)
    fit = ipicl.fit_particle(tilted, system, box)
    assert fit.mismatch["structure"] > 20.0
