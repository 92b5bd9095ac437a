import math

import numpy as np
import pytest

import ipicl
import ipicl.scattering
from ipicl import presets, synth
from ipicl.fit import FitSettings, _Problem, fit_particle
from ipicl.plots import pi_circles


def observed(system, p, shape, noise_std, rng):
    img = ipicl.render(system, p, shape, backend="numpy")
    img = img / img.max()
    return img + rng.normal(0.0, noise_std, shape)


CASES = [
    ("bubble", presets.bubble_tank, dict(), 4.5e-3, 140e-6),
    ("droplet", presets.single_lens, dict(scattering_angle=math.radians(60)), 3.0e-3, 60e-6),
]


@pytest.mark.parametrize("name,preset,kw,z,d", CASES, ids=[c[0] for c in CASES])
def test_single_noisy_particle_recovered_from_1px_box(name, preset, kw, z, d):
    system = preset(**kw)
    rng = np.random.default_rng(42)
    shape = (170, 170)
    col, row = 84.3, 86.7
    x, y = system.from_pixels(col, row, z, shape)
    img = observed(system, ipicl.Particles(x, y, z, d), shape, 0.05, rng)
    du = rng.uniform(-1, 1, 3)
    box = ipicl.Box(col + du[0], row + du[1], system.d_pi(z) / system.pixel_pitch + du[2])
    fit = fit_particle(img, system, box, box_uncertainty_px=1.0)
    px = system.object_pixel_size
    assert fit.status in ("ok", "at_bound")
    assert abs(fit.x - x) < 0.5 * px
    assert abs(fit.y - y) < 0.5 * px
    assert abs(fit.z - z) < system.dz_per_pixel(z)
    assert abs(fit.d - d) < 1e-6
    assert fit.evaluations > 0 and fit.seconds > 0
    assert set(fit.uncertainty) == set("xyzd")
    assert all(np.isfinite(v) for v in fit.mismatch.values())


# More than two glare points: bubbles below the critical angle (60 deg: the two strongest almost
# coincide, fringes 30 um of d apart, and a weaker far one sets fringes 0.575 um apart) and
# droplets near the rainbow (140 deg: fringes 0.214 um apart from the weakest, reflection). The
# fringe-phase period the polish steps by must be the fine one.
MANY_GLARE_POINTS = [
    ("bubble_60deg", presets.bubble_tank, 60.0, 2.66e-3, 44.0e-6),
    ("droplet_140deg", presets.single_lens, 140.0, 5.58e-3, 88.2e-6),
]


@pytest.mark.parametrize("name,preset,deg,z,d", MANY_GLARE_POINTS, ids=[c[0] for c in MANY_GLARE_POINTS])
def test_fringes_of_a_weaker_glare_point_pair_size_the_particle(name, preset, deg, z, d):
    from ipicl.fit import _fringe_period

    system = preset(scattering_angle=math.radians(deg))
    shape = (200, 200)
    col, row = 99.5, 99.5
    x, y = system.from_pixels(col, row, z, shape)
    img = observed(system, ipicl.Particles(x, y, z, d), shape, math.sqrt(1e-3), np.random.default_rng(3))
    fit = fit_particle(img, system, ipicl.Box(col, row, system.d_pi(z) / system.pixel_pitch))
    assert _fringe_period(system, d) < 1e-6
    assert fit.status == "ok"
    assert abs(fit.d - d) < 0.1e-6, (fit.d - d) * 1e6


def test_droplet_with_one_glare_point_is_reported_unsized():
    """Water droplets in air at 90 deg: refraction (p = 1) reaches at most 83 deg and p = 2 starts
    at the rainbow, 138 deg, so the PI is one glare point's plain disc and d is not measured."""
    system = presets.single_lens()
    shape = (200, 200)
    z, d = 4.5e-3, 146e-6
    x, y = system.from_pixels(99.5, 99.5, z, shape)
    img = observed(system, ipicl.Particles(x, y, z, d), shape, math.sqrt(1e-3), np.random.default_rng(3))
    fit = fit_particle(img, system, ipicl.Box(99.5, 99.5, system.d_pi(z) / system.pixel_pitch))
    assert fit.status == "no_fringes", fit.message
    assert "no fringes" in fit.message
    assert fit.uncertainty["d"] > 20e-6


def test_fit_beats_the_box_and_reports_failures_explicitly():
    system = presets.bubble_tank()
    shape = (150, 150)
    z, d = 6e-3, 90e-6
    x, y = system.from_pixels(75.0, 75.0, z, shape)
    img = observed(system, ipicl.Particles(x, y, z, d), shape, 0.0, np.random.default_rng(0))
    box = ipicl.Box(75.8, 74.3, system.d_pi(z) / system.pixel_pitch + 0.9)
    fit = fit_particle(img, system, box, ensemble=0)
    z_box = system.z_from_d_pi(box.d_px * system.pixel_pitch)
    assert abs(fit.z - z) < 0.2 * abs(z_box - z)
    assert abs(fit.d - d) < 0.1e-6


@pytest.mark.parametrize("kwargs,match", [
    (dict(box=ipicl.Box(500.0, 10.0, 40.0)), "outside"),
    (dict(image=np.zeros((0, 0))), "non-empty"),
    (dict(image=np.full((80, 80), np.nan)), "finite"),
    (dict(image=np.ones((80, 80))), "constant"),
    (dict(d_range=(300e-6, 20e-6)), "d_range"),
    (dict(box_uncertainty_px=-1.0), "box_uncertainty_px"),
    (dict(local_algorithm="lbfgs"), "local_algorithm"),
    (dict(global_search="random"), "global_search"),
    (dict(polish_functional="l1"), "polish_functional"),
    (dict(estimate="median"), "estimate"),
    (dict(branches=-1), "branches"),
    (dict(branches=1.5), "branches"),
    (dict(branch_dchi2=-1.0), "branch_dchi2"),
    (dict(branch_dchi2=float("nan")), "branch_dchi2"),
    (dict(polish_local="newton"), "polish_local"),
    (dict(wide_box_search="yes"), "wide_box_search"),
    (dict(wide_box_search=1), "wide_box_search"),
    (dict(x_scan="yes"), "x_scan"),
    (dict(refit_scans=2), "refit_scans"),
    (dict(y_scan=1), "y_scan"),
    (dict(polish="no"), "polish"), (dict(phase_free="False"), "phase_free"), (dict(lattice=1), "lattice"),
    (dict(free_amplitude="yes"), "free_amplitude"), (dict(terms=0), "terms"), (dict(precision="half"), "precision"),
    (dict(backend="cuda"), "backend"), (dict(grid_steps=1.5), "grid_steps"), (dict(ensemble=1.5), "ensemble"),
    (dict(seed=-1), "seed"), (dict(xtol=-5.0), "xtol"), (dict(xtol=float("nan")), "xtol"), (dict(xtol=0.0), "xtol"),
    (dict(d_range=5e-6), "d_range"), (dict(d_range=(2e-5,)), "d_range"), (dict(side=0), "side"),
    (dict(pad=0), "pad"), (dict(amplitude_range=3.0), "amplitude_range"),
])
def test_bad_inputs(kwargs, match):
    system = presets.bubble_tank()
    args = dict(image=np.random.default_rng(1).random((80, 80)), box=ipicl.Box(40.0, 40.0, 40.0))
    args.update(kwargs)
    image, box = args.pop("image"), args.pop("box")
    with pytest.raises(ValueError, match=match):
        fit_particle(image, system, box, **args)


def test_box_on_the_brightest_glare_point_disc():
    system = presets.bubble_tank()
    shape = (200, 200)
    z, d = 6.0e-3, 260e-6  # unaliased: the aliasing limit at 6 mm is 361 um
    x, y = system.from_pixels(100.0, 100.0, z, shape)
    img = observed(system, ipicl.Particles(x, y, z, d), shape, 0.02, np.random.default_rng(5))
    g = ipicl.scattering.glare_points(system, d, float(system.scattering_angle_at(x, z)))
    w = g.w[int(np.argmax(np.abs(g.amplitude)))]
    col, row = system.to_pixels(x - w * d / 2, y, z, shape)  # what a detector sees
    assert abs(float(col) - 100.0) > 10
    box = ipicl.Box(float(col) + 0.5, float(row) - 0.5, system.d_pi(z) / system.pixel_pitch + 0.5)
    fit = fit_particle(img, system, box, box_reference="brightest")
    assert abs(fit.x - x) < 0.5 * system.object_pixel_size
    assert abs(fit.d - d) < 1e-6


def test_uncertainty_follows_the_noise_and_covers_the_error():
    """The likelihood uncertainty must grow with the pixel noise and bracket the actual error."""
    system = presets.bubble_tank()
    shape = (120, 120)
    z, d = 3.5e-3, 120e-6
    x, y = system.from_pixels(60.2, 59.6, z, shape)
    clean = ipicl.render(system, ipicl.Particles(x, y, z, d), shape, backend="numpy")
    clean = clean / clean.max()
    box = ipicl.Box(60.6, 59.1, system.d_pi(z) / system.pixel_pitch - 0.6)
    sig = {}
    for std in (0.02, 0.2):
        img = clean + np.random.default_rng(11).normal(0.0, std, shape)
        fit = fit_particle(img, system, box)
        u = np.array([fit.uncertainty[k] for k in "xyzd"])
        err = np.abs(np.array([fit.x, fit.y, fit.z, fit.d]) - [x, y, z, d])
        assert np.all(np.isfinite(u)) and np.all(u > 0)
        assert np.all(err < 4 * u), (std, err, u)
        sig[std] = u
    assert np.all(sig[0.2] > 3 * sig[0.02])


def test_brightest_box_alternative_diameter_moves_the_centre():
    # a 265 um bubble whose global diameter search ranks an alias (85 um) first: the true
    # diameter, second, puts the particle centre 3 px further from the brightest disc than the
    # alias does, so its screening fit must start (and be allowed) there
    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=6, shape=(256, 320), seed=7, z_range=(2e-3, 5e-3), noise_var=0.01,
                                   noise_mean=0.05)
    col, row, d_px = pi_circles(system, truth, img.shape)[1]
    fit = ipicl.fit_particle(img, system, ipicl.Box(float(col), float(row), float(d_px)), box_uncertainty_px=2.0,
                             box_reference="brightest")
    # the right basin (the alias is 180 um off); within it noise of variance 0.01 leaves ~1 um
    assert abs(fit.d - truth.d[1]) < 3e-6
    assert abs(fit.x - truth.x[1]) < system.object_pixel_size


def test_a_particle_the_frame_does_not_show_is_low_signal():
    system = presets.bubble_tank()
    shape = (200, 200)
    rng = np.random.default_rng(3)
    noise = rng.normal(0.1, 0.1, shape)
    d_px = system.d_pi(4e-3) / system.pixel_pitch
    box = ipicl.Box(100, 100, d_px)
    empty = ipicl.fit_particle(noise, system, box)
    assert empty.status == "low_signal" and empty.mismatch["significance"] < ipicl.fit.LOW_SIGNIFICANCE
    assert "sigma" in empty.message
    x, y = system.from_pixels(100, 100, 4e-3, shape)
    clean = ipicl.render(system, ipicl.Particles(x, y, 4e-3, 120e-6), shape, backend="numpy")
    seen = ipicl.fit_particle(noise + 0.3 * clean / clean.max(), system, box)
    assert seen.status != "low_signal" and seen.mismatch["significance"] > 20


def test_significance_of_a_chi_square_gain():
    from ipicl.fit import significance

    assert significance(0.5, 0.5, 1000) == 0.0
    assert significance(0.4, 0.5, 1000) == 0.0  # a worse fit with the particle gains nothing
    assert np.isclose(significance(1.0, 0.25, 406), np.sqrt(3 * 400))
    assert significance(1.0, 0.0, 100) == np.inf


def table1_draw(k, noise_var=0.1):
    """Draw ``k`` of bench/table1.py (seed 20260 + k) at the paper's noise (or ``noise_var``):
    (system, particle, image, +-1 px box), made as its ``make_case`` makes it."""
    system = presets.bubble_tank()
    rng = np.random.default_rng(20260 + k)
    p = synth.random_particles(rng, 1)
    col, row = system.to_pixels(p.x, p.y, p.z)
    d_px = system.d_pi(p.z[0]) / system.pixel_pitch
    win = 0.5 * d_px * 1.3 + 12
    r0, c0, n = int(row[0] - win), int(col[0] - win), int(2 * win) + 1
    img = np.zeros(system.sensor_shape)
    img[r0:r0 + n, c0:c0 + n] = ipicl.render(system, p, system.sensor_shape, window=(r0, c0, n, n), backend="numpy")
    obs = synth.add_noise(img, rng, var=noise_var)
    err = rng.uniform(-1, 1, 3)
    return system, p, obs, ipicl.Box(float(col[0]) + err[0], float(row[0]) + err[1], d_px + err[2])


def test_aliased_particle_whose_spectrum_misses_is_found_by_the_phase_free_search():
    # table 1's protocol, draw 949 (bench/table1.py, seed 21209): a 226 um bubble 1.8 mm from
    # focus, its fringes aliased; at the paper's noise the spectrum functional's two best basins
    # are 36 and 55 um off, the phase-free search's best 0.9 um. Of the benchmark's 200 draws
    # only draw 34 misses by over 20 um, and there the data prefer a point 3.5 um off
    from ipicl.fit import FitSettings, _global_diameter, _phase_free_candidates, _Problem

    system, p, obs, box = table1_draw(949)
    d = float(p.d[0])
    st = FitSettings()
    prob = _Problem(obs, system, box, 1.0, st)
    assert min(abs(c - d) for c in _global_diameter(prob, st)) > 20e-6
    found = _phase_free_candidates(prob, st, [prob.x0, prob.y0, prob.z0], shift=1)
    assert abs(found[0][3] - d) < 3e-6
    fit = fit_particle(obs, system, box)
    assert abs(fit.d - d) < 1e-6
    px = system.object_pixel_size
    assert abs(fit.x - p.x[0]) < 0.5 * px and abs(fit.y - p.y[0]) < 0.5 * px


def test_branches_within_dchi2_widen_the_d_uncertainty_to_cover_a_wrong_branch():
    # table 1's draw 23 (seed 20283): at the paper's noise the data prefer a branch 4 fringe
    # periods (1.43 um) from the truth, by a chi-square of 1.5 over the truth's own branch
    # (bench/branches.py); walking on past the first neighbour while the branches stay within a
    # chi-square of 4 weighs them into the uncertainty
    system, p, obs, box = table1_draw(23)
    near = fit_particle(obs, system, box, branch_dchi2=0.0)
    walked = fit_particle(obs, system, box, branch_dchi2=4.0)
    d_err = abs(near.d - p.d[0])
    assert 0.5e-6 < d_err < 2e-6
    # the same best branch, more branches weighed
    assert walked.d == near.d and walked.evaluations > near.evaluations
    assert d_err > 2 * near.uncertainty["d"]
    assert d_err <= 2 * walked.uncertainty["d"]


def _noisy_problem(k=5, noise_var=0.01):
    """Table 1's draw ``k`` at a tenth of the paper's noise and its fit problem: (problem, truth (4,))."""
    from ipicl.fit import FitSettings, _Problem

    system, p, obs, box = table1_draw(k, noise_var)
    return _Problem(obs, system, box, 1.0, FitSettings()), np.r_[p.x, p.y, p.z, p.d]


def test_residual_rows_square_to_the_residual():
    prob, truth = _noisy_problem()
    ps = truth + np.outer(np.linspace(-1, 1, 5), [2e-6, -1e-6, 20e-6, 0.1e-6])
    rows = prob.residual_rows(ps)
    assert rows.shape == (5, prob.obs.size)
    one = np.array([prob.p_residual(q) for q in ps])
    assert np.allclose((rows ** 2).sum(axis=1), one, rtol=1e-10, atol=0)


def test_levenberg_marquardt_reaches_the_bobyqa_minimum_within_bounds_and_budget():
    from ipicl.fit import _levenberg_marquardt, _minimise

    prob, truth = _noisy_problem()
    per = 0.36e-6
    lo = np.array([prob.lower[0], prob.lower[1], prob.lower[2], truth[3] - per / 3])
    hi = np.array([prob.upper[0], prob.upper[1], prob.upper[2], truth[3] + per / 3])
    start = np.clip(truth + np.array([3e-6, -3e-6, 40e-6, 0.05e-6]), lo, hi)
    before = prob.evals
    p_lm, f_lm = _levenberg_marquardt(prob, start, lo, hi, 80, 1e-4)
    assert prob.evals - before <= 80
    assert np.all(p_lm >= lo) and np.all(p_lm <= hi)
    assert f_lm == pytest.approx(prob.p_residual(p_lm), rel=1e-10)
    p_bq, f_bq = _minimise(prob.p_residual, start, lo, hi, "bobyqa", 400, 1e-6)
    # the same minimum: no worse in residual, within a small fraction of a pixel and a fringe period
    assert f_lm <= f_bq * (1 + 1e-6)
    px = prob.system.object_pixel_size
    assert abs(p_lm[0] - p_bq[0]) < 0.05 * px and abs(p_lm[1] - p_bq[1]) < 0.05 * px
    assert abs(p_lm[3] - p_bq[3]) < 0.02 * per


def test_levenberg_marquardt_holds_a_parameter_on_the_bound_its_minimum_lies_beyond():
    from ipicl.fit import _levenberg_marquardt

    prob, truth = _noisy_problem()
    lo = prob.lower.copy()
    hi = prob.upper.copy()
    # an x interval that ends 2 um short of the true centre: x must end on that bound
    hi[0] = truth[0] - 2e-6
    lo[3], hi[3] = truth[3] - 0.1e-6, truth[3] + 0.1e-6
    p, f = _levenberg_marquardt(prob, np.clip(truth, lo, hi), lo, hi, 80, 1e-4)
    assert p[0] == pytest.approx(hi[0], abs=1e-3 * (hi[0] - lo[0]))
    assert np.all(p >= lo) and np.all(p <= hi) and np.isfinite(f)


def test_centroid_shift_follows_the_rendered_fringe_free_disc():
    # independent of the shift's formula: the power centroid of the rendered incoherent image
    from ipicl.fit import FitSettings, _centroid_shifts, _Problem

    system = presets.bubble_tank()
    shape = (96, 96)
    z = 3.0e-3
    x, y = system.from_pixels(48.0, 48.0, z, shape)
    cols = np.arange(shape[1])
    centroid = {}
    for d in (60e-6, 250e-6):
        img = ipicl.render(system, ipicl.Particles(x, y, z, d), shape, mode="incoherent_intensity", backend="numpy")
        centroid[d] = float((img.sum(axis=0) @ cols) / img.sum())
    box = ipicl.Box(48.0, 48.0, system.d_pi(z) / system.pixel_pitch)
    prob = _Problem(np.random.default_rng(0).normal(size=shape), system, box, 1.0, FitSettings())
    s = _centroid_shifts(prob, [60e-6, 250e-6], [x, y, z, 60e-6])
    predicted = [float(system.to_pixels(x - v, y, z, shape)[0]) for v in s]
    moved = centroid[250e-6] - centroid[60e-6]
    assert abs(moved) > 3
    assert abs((predicted[1] - predicted[0]) - moved) < 0.05 * abs(moved)


def test_small_pi_whose_spectrum_is_flat_is_sized_by_the_valley_scan():
    # a 143 um bubble 1.44 mm from focus (a 21 px PI, few aliased fringes) under noise 0.3 of its
    # peak, its box 4.4 px too large: P_dia's basins at the box miss by > 50 um and stage 1 puts
    # x where the wrong diameter's disc would be; table 2's isolated +-5 px outliers were such PIs
    from ipicl.fit import FitSettings, _global_diameter, _Problem, _valley_diameters

    system = presets.bubble_tank()
    z, d = 1.437e-3, 143e-6
    shape = (64, 64)
    col, row = 31.6, 32.2
    x, y = system.from_pixels(col, row, z, shape)
    rng = np.random.default_rng(2)
    img = ipicl.render(system, ipicl.Particles(x, y, z, d), shape, backend="numpy")
    img = img / img.max() + rng.normal(0.0, 0.3, shape)
    e = rng.uniform(-1, 1, 3) * 5
    box = ipicl.Box(col + e[0], row + e[1], system.d_pi(z) / system.pixel_pitch + 4.4)
    st = FitSettings()
    prob = _Problem(img, system, box, 5.0, st)
    found = _global_diameter(prob, st)
    assert min(abs(c - d) for c in found) > 20e-6
    p = np.array([prob.x0, prob.y0, z, found[0]])
    valley = _valley_diameters(prob, st, p, found)
    assert min(abs(v - d) for _, v in valley) < 5e-6
    # the x scan (on for wide boxes) finds this one as well: off in both, to see the valley scan
    without = fit_particle(img, system, box, box_uncertainty_px=5.0, wide_box_search=False, x_scan=False)
    fit = fit_particle(img, system, box, box_uncertainty_px=5.0, x_scan=False)
    assert abs(without.d - d) > 10e-6
    assert abs(fit.d - d) < 3e-6
    assert abs(fit.x - x) < system.object_pixel_size


def test_wide_box_screens_other_diameters_with_the_disc_in_place():
    # table 2's frame 730 at +-5 px: a 209 um bubble 2.6 mm from focus with the light of its
    # neighbours in its snippet. The global search's best basin is ~125 um and stage 1 puts x where
    # that diameter's disc lies, 30 um from the truth; the true basin (also found) was screened from
    # that x and lost (sized 108.8 um). Each other diameter now starts with x following the disc.
    system = presets.bubble_tank()
    shape = (560, 560)
    img, truth = synth.dense_frame(system, n=20, shape=shape, seed=730, noise_var=0.001)
    e = np.random.default_rng(731).uniform(-1, 1, (20, 3))[0] * 5
    col, row = system.to_pixels(truth.x[0], truth.y[0], truth.z[0], shape)
    box = ipicl.Box(float(col) + e[0], float(row) + e[1], system.d_pi(truth.z[0]) / system.pixel_pitch + e[2])
    fit = fit_particle(img, system, box, box_uncertainty_px=5.0)
    assert abs(fit.d - truth.d[0]) < 2e-6
    assert abs(fit.x - truth.x[0]) < system.object_pixel_size


def test_branch_walk_goes_on_while_each_branch_is_the_best(monkeypatch):
    # a 225 um bubble near focus, the polish started 10 um (28 fringe branches) low with the
    # lattice off: the residual falls branch by branch towards the true fringe frequency
    import ipicl.fit as fit_mod

    system = presets.bubble_tank()
    z, d = 1.017e-3, 225e-6
    shape = (64, 64)
    x, y = system.from_pixels(31.6, 32.2, z, shape)
    img = ipicl.render(system, ipicl.Particles(x, y, z, d), shape, backend="numpy")
    img = img / img.max() + np.random.default_rng(3).normal(0.0, 0.05, shape)
    box = ipicl.Box(32.0, 31.9, system.d_pi(z) / system.pixel_pitch + 0.5)
    st = fit_mod.FitSettings(lattice=False, wide_box_search=True)
    prob = fit_mod._Problem(img, system, box, 1.0, st)
    start = np.array([x, y, z, d - 10e-6])
    final, _, _ = fit_mod._polish_residual(prob, st, start)
    assert abs(final[3] - d) < 0.5e-6
    assert prob.p_residual(final) < prob.p_residual(np.array([x, y, z, d]))
    monkeypatch.setattr(fit_mod, "_BRANCH_DESCENT", 0)
    stopped, _, _ = fit_mod._polish_residual(prob, st, start)
    assert abs(stopped[3] - d) > 3e-6
    # "auto" keeps a +-1 px box's walk short
    auto, _, _ = fit_mod._polish_residual(prob, fit_mod.FitSettings(lattice=False), start)
    assert np.array_equal(auto, stopped)


def test_uncertainty_never_spreads_beyond_the_search_interval():
    # a droplet at 90 deg has one glare point: no fringes, d unconstrained (its curvature gave
    # u_d = 0.36 m for d in 20-300 um, and u_x 0.13 m with it)
    system = presets.single_lens()
    shape = (200, 200)
    x, y = system.from_pixels(100.0, 100.0, 4e-3, shape)
    img = observed(system, ipicl.Particles(x, y, 4e-3, 150e-6), shape, 0.02, np.random.default_rng(2))
    box = ipicl.Box(100.0, 100.0, system.d_pi(4e-3) / system.pixel_pitch)
    fit = fit_particle(img, system, box)
    assert fit.status == "no_fringes"
    assert fit.uncertainty["d"] == pytest.approx((300e-6 - 20e-6) / np.sqrt(12), rel=1e-12)
    prob = _Problem(img, system, box, 1.0, FitSettings())
    cap = (prob.upper - prob.lower) / np.sqrt(12)
    assert all(0 < fit.uncertainty[k] <= c * (1 + 1e-12) for k, c in zip("xyzd", cap))
    # nothing estimates an uncertainty without the polish and the ensemble: the interval's spread, not nan
    quick = fit_particle(img, system, box, polish=False, ensemble=0)
    assert all(np.isfinite(v) and v > 0 for v in quick.uncertainty.values())
    assert quick.uncertainty["d"] == pytest.approx((300e-6 - 20e-6) / np.sqrt(12), rel=1e-12)
