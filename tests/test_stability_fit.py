"""Inverse problem under stress: edges, degenerate images, tight or impossible bounds, duplicates.

Every fit must return finite parameters and a meaningful status, or raise a ValueError naming
what is wrong; the same input must give bit-identical results.
"""

import numpy as np
import pytest

import ipicl
from ipicl import presets

STATUSES = {"ok", "at_bound", "low_signal", "poor_fit", "failed"}
FAST = dict(polish=False, ensemble=0)


def frame(system, particles, shape, noise=0.0, seed=0):
    img = ipicl.render(system, particles, shape, backend="numpy")
    img = img / img.max()
    return img + np.random.default_rng(seed).normal(0, noise, shape) if noise else img


def box_of(system, p, shape, dx=0.0):
    col, row = system.to_pixels(p.x, p.y, p.z, shape)
    return ipicl.Box(float(col[0]) + dx, float(row[0]), system.d_pi(p.z[0]) / system.pixel_pitch)


def finite(fit):
    return all(np.isfinite(v) for v in (fit.x, fit.y, fit.z, fit.d))


def test_particle_cut_by_the_frame_edge():
    system = presets.bubble_tank()
    shape = (120, 160)
    x, y = system.from_pixels(8.0, 60.0, 4e-3, shape)
    p = ipicl.Particles(x, y, 4e-3, 120e-6)
    fit = ipicl.fit_particle(frame(system, p, shape), system, box_of(system, p, shape), **FAST)
    assert fit.status in STATUSES and finite(fit)
    assert abs(fit.x - float(p.x[0])) < 0.5 * system.object_pixel_size


def test_box_centre_outside_the_frame_is_an_error():
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((80, 80))
    with pytest.raises(ValueError, match="outside"):
        ipicl.fit_particle(img, system, ipicl.Box(-3.0, 40.0, 30.0))


@pytest.mark.parametrize("kind", ["zeros", "ones", "saturated"])
def test_degenerate_images(kind):
    system = presets.bubble_tank()
    shape = (100, 100)
    x, y = system.from_pixels(50.0, 50.0, 4e-3, shape)
    p = ipicl.Particles(x, y, 4e-3, 100e-6)
    box = box_of(system, p, shape)
    if kind == "saturated":
        img = np.clip(20 * frame(system, p, shape), 0, 1)  # most of the PI clipped at 1
        fit = ipicl.fit_particle(img, system, box, **FAST)
        assert fit.status in STATUSES and finite(fit)
    else:
        img = np.zeros(shape) if kind == "zeros" else np.ones(shape)
        with pytest.raises(ValueError, match="constant"):
            ipicl.fit_particle(img, system, box)


def test_pure_noise_is_flagged_or_finite():
    system = presets.bubble_tank()
    img = np.random.default_rng(3).random((100, 100))
    fit = ipicl.fit_particle(img, system, ipicl.Box(50.0, 50.0, 40.0), **FAST)
    assert fit.status in STATUSES and finite(fit)


def test_tight_bounds_start_on_the_bound():
    system = presets.bubble_tank()
    shape = (120, 120)
    x, y = system.from_pixels(60.0, 60.0, 5e-3, shape)
    p = ipicl.Particles(x, y, 5e-3, 90e-6)
    box = box_of(system, p, shape, dx=2.0)  # the truth lies outside +-0.05 px
    fit = ipicl.fit_particle(frame(system, p, shape), system, box, box_uncertainty_px=0.05, **FAST)
    assert finite(fit)
    assert fit.status == "at_bound" and "x" in fit.message and "x" in fit.on_bound


def test_identical_particles_on_top_of_each_other():
    system = presets.bubble_tank()
    shape = (120, 120)
    x, y = system.from_pixels(60.0, 60.0, 4e-3, shape)
    p = ipicl.Particles([x, x], [y, y], [4e-3, 4e-3], [80e-6, 80e-6])
    b = box_of(system, p[0], shape)
    res = ipicl.fit_frame(frame(system, p, shape), system, [b, b], sweeps=1, **FAST)
    assert len(res.particles) == 2
    assert all(s in STATUSES for s in res.status)
    assert np.all(np.isfinite([res.particles.x, res.particles.z, res.particles.d]))


def test_fit_is_deterministic():
    system = presets.bubble_tank()
    shape = (120, 120)
    x, y = system.from_pixels(60.3, 59.6, 4.5e-3, shape)
    p = ipicl.Particles(x, y, 4.5e-3, 150e-6)
    img = frame(system, p, shape, noise=0.05, seed=1)
    box = box_of(system, p, shape, dx=0.4)
    a = ipicl.fit_particle(img, system, box)
    b = ipicl.fit_particle(img, system, box)
    assert (a.x, a.y, a.z, a.d, a.evaluations) == (b.x, b.y, b.z, b.d, b.evaluations)
