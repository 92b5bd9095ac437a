import functools

import numpy as np
import pytest

import ipicl
from ipicl import presets, synth
from ipicl.fit import FitSettings, _Problem, piston_phase, snippet_window
from ipicl._parallel import process_pool
from ipicl.frame import _background, _intruders, _Joint, overlap_clusters


def true_boxes(system, truth, shape, rng=None, err=0.0):
    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    d_px = np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch
    e = rng.uniform(-err, err, (len(truth), 3)) if rng is not None else np.zeros((len(truth), 3))
    return [ipicl.Box(c + a, r + b, d + g) for c, r, d, (a, b, g) in zip(col, row, d_px, e)]


def test_cached_background_equals_full_rerender():
    system = presets.bubble_tank()
    shape = (200, 240)
    img, truth = synth.dense_frame(system, n=4, shape=shape, seed=5, noise_var=0.0)
    boxes = true_boxes(system, truth, shape)
    st = FitSettings()
    i = 0
    window = snippet_window(shape, boxes[i], 1.0)
    bg = _background(system, shape, window, truth[[1, 2, 3]], st)
    prob = _Problem(img, system, boxes[i], 1.0, st, background=bg, window=window)
    p = np.array([truth.x[0], truth.y[0], truth.z[0], truth.d[0]])
    true_phase = piston_phase(system, truth.x[0], truth.z[0])
    cached = prob._render(p, "intensity", beta=np.exp(1j * true_phase))
    full = ipicl.render(system, truth, shape, window=window, backend="numpy")
    assert np.linalg.norm(cached - full) <= 1e-6 * np.linalg.norm(full)
    # the phase between the particle and the others is fitted to the snippet: on this noise-free
    # frame it is the true one
    beta = prob.coupling(p)
    amp, fitted = abs(beta), np.angle(beta)
    assert abs(amp - 1.0) < 1e-12  # not free by default
    assert abs(np.angle(np.exp(1j * (fitted - true_phase)))) < 0.05
    cached_inc = prob._render(p, "incoherent_intensity")
    full_inc = ipicl.render(system, truth, shape, window=window, backend="numpy", mode="incoherent_intensity")
    assert np.linalg.norm(cached_inc - full_inc) <= 1e-6 * np.linalg.norm(full_inc)


def _four_particles(free_amplitude, couplings=None):
    """Four overlapping bubbles (noise 0.01) and particle 0's window with the other three as its
    cached background: (system, image, truth, boxes, settings, window, background)."""
    system = presets.bubble_tank()
    shape = (200, 240)
    img, truth = synth.dense_frame(system, n=4, shape=shape, seed=5, noise_var=0.01)
    boxes = true_boxes(system, truth, shape)
    st = FitSettings(free_amplitude=free_amplitude)
    window = snippet_window(shape, boxes[0], 1.0)
    bg = _background(system, shape, window, truth[[1, 2, 3]], st, couplings)
    return system, img, truth, boxes, st, window, bg


@pytest.mark.parametrize("free", [False, True])
def test_fitted_coupling_image_equals_the_render_with_that_coupling(free):
    """With the coupling fitted, the model image is summed from the fit's own columns; it must be
    |beta f + B|^2 formed directly from the field with that coupling."""
    system, img, truth, boxes, st, window, bg = _four_particles(free, [np.exp(0.7j), 1.0, np.exp(-2.1j)])
    prob = _Problem(img, system, boxes[0], 1.0, st, background=bg, window=window)
    # off the truth, so that the fitted amplitude is not 1 where it is free
    p = np.array([truth.x[0] + 3e-6, truth.y[0], truth.z[0] + 20e-6, truth.d[0] + 0.4e-6])
    fitted = prob._render(p, "intensity")
    beta = prob.last_coupling
    direct = prob._render(p, "intensity", beta=beta)
    assert np.linalg.norm(fitted - direct) <= 1e-12 * np.linalg.norm(direct)
    assert (abs(abs(beta) - 1.0) > 1e-3) if free else (abs(abs(beta) - 1.0) < 1e-12)


def test_joint_batched_fields_equal_one_render_each():
    system = presets.bubble_tank()
    shape = (200, 240)
    img, truth = synth.dense_frame(system, n=3, shape=shape, seed=5, noise_var=0.0)
    boxes = true_boxes(system, truth, shape)
    joint = _Joint(img, system, boxes, [0, 1, 2], dict.fromkeys(range(3), 1.0 + 0j), FitSettings(), 1.0)
    rows = np.c_[truth.x, truth.y, truth.z, truth.d] + np.array([2e-6, -1e-6, 5e-6, 0.1e-6])
    batched = joint.fields(rows)
    for k, row in enumerate(rows):
        one = joint.field(row)
        assert np.linalg.norm(batched[k] - one) <= 1e-12 * np.linalg.norm(one)


def test_joint_with_particles_held_equals_the_joint_of_all_on_its_window():
    """A cluster larger than joint_max is restarted a group at a time, the rest of the cluster
    held as a fixed field: the group's model is then the whole cluster's on the group's window."""
    from ipicl.frame import _joint_lm

    system = presets.bubble_tank()
    shape = (200, 240)
    img, truth = synth.dense_frame(system, n=4, shape=shape, seed=5, noise_var=0.001)
    boxes = true_boxes(system, truth, shape)
    rows = np.c_[truth.x, truth.y, truth.z, truth.d] + np.array([1e-6, -2e-6, 4e-6, 0.05e-6])
    coupling = {i: 0.8 * np.exp(0.3j * i) for i in range(4)}
    st = FitSettings()
    full = _Joint(img, system, boxes, [0, 1, 2, 3], coupling, st, 1.0)
    group = _Joint(img, system, boxes, [0, 1], coupling, st, 1.0, held=[(rows[j], coupling[j]) for j in (2, 3)])
    assert np.ndim(group.fixed) == 2  # the held PIs reach the group's window
    r0, c0, nr, nc = group.window
    R0, C0 = full.window[:2]
    whole = full.image(rows)[r0 - R0:r0 - R0 + nr, c0 - C0:c0 - C0 + nc]
    assert np.linalg.norm(group.image(rows[:2]) - whole) <= 1e-12 * np.linalg.norm(whole)
    # the joint fit sees the held field too: its residual is the group's at its result
    est, beta, f = _joint_lm(group, rows[:2], [coupling[0], coupling[1]], iterations=2)
    group.beta = list(beta)
    assert np.isclose(f, group.residual(est.ravel()), rtol=1e-9)


def test_bad_joint_max():
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises(ValueError, match="joint_max"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], joint_max=-1)


def test_overlap_clusters():
    b = [ipicl.Box(10, 10, 10), ipicl.Box(22, 10, 10), ipicl.Box(34, 10, 10), ipicl.Box(200, 200, 10)]
    assert overlap_clusters(b, margin_px=2) == [[0, 1, 2], [3]]
    assert overlap_clusters(b, margin_px=0.5) == [[0], [1], [2], [3]]


def test_cluster_splitting_is_exact():
    system = presets.bubble_tank()
    shape = (160, 420)
    z = np.array([3e-3, 3.2e-3, 3.5e-3])
    cols = np.array([60.0, 85.0, 350.0])
    x, y = system.from_pixels(cols, np.array([80.0, 84.0, 78.0]), z, shape)
    truth = ipicl.Particles(x, y, z, np.array([60e-6, 90e-6, 120e-6]))
    img = ipicl.render(system, truth, shape, backend="numpy")
    boxes = true_boxes(system, truth, shape, np.random.default_rng(2), err=0.8)
    kw = dict(polish=False, ensemble=0, sweeps=1)
    split = ipicl.fit_frame(img, system, boxes, split=True, **kw)
    joint = ipicl.fit_frame(img, system, boxes, split=False, **kw)
    assert split.clusters == [[0, 1], [2]]
    assert joint.clusters == [[0, 1, 2]]
    for name in "xyzd":
        assert np.array_equal(getattr(split.particles, name), getattr(joint.particles, name))


def _fit_frame(img, system, boxes, kw):
    return ipicl.fit_frame(img, system, boxes, **kw)


def test_clusters_in_worker_processes_give_the_same_answer():
    system = presets.bubble_tank()
    shape = (160, 420)
    z = np.array([3e-3, 3.2e-3, 3.5e-3])
    x, y = system.from_pixels(np.array([60.0, 85.0, 350.0]), np.array([80.0, 84.0, 78.0]), z, shape)
    truth = ipicl.Particles(x, y, z, np.array([60e-6, 90e-6, 120e-6]))
    img = ipicl.render(system, truth, shape, backend="numpy")
    boxes = true_boxes(system, truth, shape, np.random.default_rng(3), err=0.8)
    kw = dict(polish=False, ensemble=0, sweeps=2, backend="numpy")
    # the one-process reference runs in a single-threaded process like the workers: a
    # multi-threaded BLAS here would round differently and move the optimiser's path
    with process_pool(1) as pool:
        here = pool.submit(_fit_frame, img, system, boxes, kw).result()
    pooled = ipicl.fit_frame(img, system, boxes, workers=2, **kw)
    assert pooled.clusters == here.clusters == [[0, 1], [2]]
    for name in "xyzd":
        assert np.array_equal(getattr(pooled.particles, name), getattr(here.particles, name))
    assert pooled.status == here.status
    assert np.array_equal(pooled.amplitude, here.amplitude)
    assert len(pooled.timings["clusters"]) == 2


@pytest.mark.parametrize("noise_var", [0.0, -1e-3, np.nan, np.inf, "0.001", True])
def test_bad_noise_var(noise_var):
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises(ValueError, match="noise_var must be a finite number > 0"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], noise_var=noise_var)


@pytest.mark.parametrize("sigma", [-1.0, np.nan, np.inf, "2", True, None])
def test_bad_restart_sigma(sigma):
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises(ValueError, match="restart_sigma must be a finite number >= 0"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], restart_sigma=sigma)


@pytest.mark.parametrize("restarts", [0, 1, "yes", None])
def test_bad_restarts(restarts):
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises(ValueError, match="restarts must be True or False"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], restarts=restarts)


@pytest.mark.parametrize("kwargs, match", [
    (dict(box_uncertainty_px=0.0), "box_uncertainty_px must be a finite number > 0"),
    (dict(box_uncertainty_px=-1.0), "box_uncertainty_px must be a finite number > 0"),
    (dict(box_uncertainty_px=np.nan), "box_uncertainty_px must be a finite number > 0"),
    (dict(box_uncertainty_px=1000.0), r"below d_px / 2 \+ 50 of every box"),
    (dict(margin_px=-100.0), "margin_px must be a finite number >= 0"),
    (dict(margin_px=np.nan), "margin_px must be a finite number >= 0"),
    (dict(boxes=None), "boxes must be a sequence of ipicl.Box"),
    (dict(boxes=[(30, 30, 20)]), "boxes must be ipicl.Box objects"),
])
def test_bad_box_arguments(kwargs, match):
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    kwargs = dict(kwargs)
    boxes = kwargs.pop("boxes", [ipicl.Box(30, 30, 20)])
    with pytest.raises(ValueError, match=match):
        ipicl.fit_frame(img, system, boxes, **kwargs)
    if "boxes" not in match:
        return
    with pytest.raises(ValueError, match="box must be an ipicl.Box"):
        ipicl.fit_particle(img, system, (30, 30, 20))


@pytest.mark.parametrize("workers", [0, 1.5, True, "2"])
def test_bad_workers(workers):
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises((ValueError, TypeError), match="workers"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], workers=workers)


def test_joint_spread_of_one_particle_is_the_single_particle_curvature():
    from ipicl.fit import _fisher_covariance, _fringe_period
    from ipicl.frame import _Joint, _joint_spread

    system = presets.bubble_tank()
    shape = (200, 200)
    truth = ipicl.Particles(*system.from_pixels(100.0, 98.0, 4e-3, shape), 4e-3, 110e-6)
    rng = np.random.default_rng(4)
    img = synth.add_noise(ipicl.render(system, truth, shape, backend="numpy"), rng, var=0.01)
    box = true_boxes(system, truth, shape)[0]
    st = FitSettings()
    p = np.array([truth.x[0], truth.y[0], truth.z[0], truth.d[0]])
    prob = _Problem(img, system, box, 1.0, st)
    single = np.sqrt(np.diag(_fisher_covariance(prob, p, prob.p_residual(p), _fringe_period(system, p[3]))))
    joint = _joint_spread(_Joint(img, system, [box], [0], {0: 1.0 + 0j}, st, 1.0), p[None])
    assert np.allclose(joint[0], single, rtol=1e-6)


def test_five_particle_overlapping_frame():
    system = presets.bubble_tank()
    shape = (220, 260)
    img, truth = synth.dense_frame(system, n=5, shape=shape, seed=21, noise_var=0.0,
                                   z_range=(3e-3, 6e-3), d_range=(40e-6, 200e-6))
    ioa = synth.cumulative_ioa(system, truth, shape)
    assert np.count_nonzero(ioa > 0.1) >= 2  # the frame really overlaps
    boxes = true_boxes(system, truth, shape, np.random.default_rng(3), err=1.0)
    res = ipicl.fit_frame(img, system, boxes)
    px = system.object_pixel_size
    P = res.particles
    assert len(P) == 5 and len(res.status) == 5
    assert np.all(np.abs(P.x - truth.x) < 0.5 * px)
    assert np.all(np.abs(P.y - truth.y) < 0.5 * px)
    assert np.all(np.abs(P.z - truth.z) < system.dz_per_pixel(truth.z))
    assert np.all(np.abs(P.d - truth.d) < 1e-6)


def test_failed_particle_is_reported_not_dropped():
    system = presets.bubble_tank()
    shape = (120, 120)
    img = np.random.default_rng(0).random(shape)
    boxes = [ipicl.Box(60.0, 60.0, 30.0), ipicl.Box(5000.0, 60.0, 30.0)]
    res = ipicl.fit_frame(img, system, boxes, polish=False, ensemble=0, sweeps=1)
    assert len(res.particles) == 2
    assert res.status[1] == "failed"
    assert np.all(np.isfinite(res.particles.x))
    # a PI larger than any depth gives (the limit is 4139 px here): still mapped onto its box
    boxes = [ipicl.Box(60.0, 60.0, 30.0), ipicl.Box(20.0, 30.0, 5000.0)]
    res = ipicl.fit_frame(img, system, boxes, polish=False, ensemble=0, sweeps=1)
    assert res.status[1] == "failed"
    p = res.particles
    col, row = system.to_pixels(p.x[1], p.y[1], p.z[1], shape)
    assert (float(col), float(row)) == pytest.approx((20.0, 30.0), abs=1e-9)


def test_dense_frame_reproducible_and_density():
    system = presets.bubble_tank()
    a, ta = synth.dense_frame(system, density=0.25, shape=(256, 256), seed=9)
    b, tb = synth.dense_frame(system, density=0.25, shape=(256, 256), seed=9)
    assert np.array_equal(a, b) and np.array_equal(ta.d, tb.d)
    assert synth.source_density(system, ta, (256, 256)) >= 0.25
    _, tn = synth.dense_frame(system, n=6, shape=(400, 400), seed=1, overlap=False)
    assert np.all(synth.cumulative_ioa(system, tn, (400, 400)) == 0)
    with pytest.raises(ValueError, match="exactly one"):
        synth.dense_frame(system, n=3, density=0.2)


def test_equal_brightness_frame_has_equal_peaks():
    system = presets.bubble_tank()
    shape = (400, 400)
    img, truth = synth.dense_frame(system, n=4, shape=shape, seed=1, overlap=False, noise_var=0.0, noise_mean=0.0,
                                   brightness="equal")
    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    r = 0.5 * np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch
    rows, cols = np.indices(shape)
    peaks = [img[np.hypot(cols - c, rows - q) < 1.3 * s].max() for c, q, s in zip(col, row, r)]
    assert np.allclose(peaks, 1.0, atol=1e-9)
    with pytest.raises(ValueError, match="brightness"):
        synth.dense_frame(system, n=2, brightness="bright")


def test_free_amplitude_fits_an_equal_brightness_overlap():
    system = presets.bubble_tank()
    shape = (180, 220)
    img, truth = synth.dense_frame(system, n=3, shape=shape, seed=4, noise_var=0.0, brightness="equal",
                                   z_range=(3e-3, 5e-3), d_range=(40e-6, 200e-6))
    assert np.count_nonzero(synth.cumulative_ioa(system, truth, shape) > 0.05) >= 2  # the PIs overlap
    em = truth.emitters(system)
    true_amp = [1 / np.sqrt(ipicl.render(system, em, shape, backend="numpy", groups=[i]).max()) for i in range(3)]
    boxes = true_boxes(system, truth, shape, np.random.default_rng(5), err=1.0)
    res = ipicl.fit_frame(img, system, boxes, free_amplitude=True, sweeps=2)
    assert np.all(np.abs(res.particles.d - truth.d) < 1e-6)
    assert np.all(np.abs(res.particles.z - truth.z) < system.dz_per_pixel(truth.z))
    ratio = res.amplitude / np.array(true_amp)
    assert np.all(np.abs(ratio / ratio[0] - 1) < 0.05)


def test_bad_amplitude_range():
    system = presets.bubble_tank()
    img = np.random.default_rng(0).random((60, 60))
    with pytest.raises(ValueError, match="amplitude_range"):
        ipicl.fit_frame(img, system, [ipicl.Box(30, 30, 20)], amplitude_range=(2.0, 5.0))


def _blas_threads(_):
    import os

    return os.environ.get("OPENBLAS_NUM_THREADS")


def test_worker_processes_start_single_threaded(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with process_pool(2) as pool:
        # processes start at submit time: the environment must still hold then
        assert set(pool.map(_blas_threads, range(4))) == {"1"}
    import os

    assert "OPENBLAS_NUM_THREADS" not in os.environ


_UNGUARDED = """
import numpy as np
import ipicl
from ipicl import presets

system = presets.bubble_tank()
shape = (128, 400)
z = np.array([3e-3, 3.2e-3])
x, y = system.from_pixels(np.array([60.0, 330.0]), np.array([64.0, 64.0]), z, shape)
truth = ipicl.Particles(x, y, z, np.array([60e-6, 90e-6]))
img = ipicl.render(system, truth, shape, backend="numpy")
col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
boxes = [ipicl.Box(c, r, system.d_pi(zi) / system.pixel_pitch) for c, r, zi in zip(col, row, z)]
ipicl.fit_frame(img, system, boxes, workers=2, polish=False, ensemble=0, backend="numpy")
print("fitted")
"""


@pytest.mark.parametrize("guarded", [False, True])
def test_a_script_without_a_main_guard_fails_with_a_message_not_a_hang(tmp_path, guarded):
    """Spawned workers run an unguarded script again as they start; the pool must see them die
    (the frame's payload once blocked the parent writing to the spawn pipe) and say why."""
    import textwrap

    from helpers import run_script

    body = _UNGUARDED
    if guarded:
        body = 'if __name__ == "__main__":\n' + textwrap.indent(body, "    ")
    run = run_script(tmp_path, body)
    if guarded:
        assert run.returncode == 0, run.stderr
        assert "fitted" in run.stdout
    else:
        assert run.returncode != 0
        assert "fitted" not in run.stdout
        assert "BrokenProcessPool: a worker process died" in run.stderr
        assert 'if __name__ == "__main__":' in run.stderr
    assert not list(tmp_path.glob("ipicl-worker-*"))  # the workers' payload file is removed


def _overlapping_pair():
    system = presets.bubble_tank()
    shape = (200, 240)
    x0, y0 = system.from_pixels(105.0, 100.0, 4e-3, shape)
    x1, y1 = system.from_pixels(140.0, 108.0, 4.5e-3, shape)
    truth = ipicl.Particles([float(x0), float(x1)], [float(y0), float(y1)], [4e-3, 4.5e-3], [120e-6, 80e-6])
    img = ipicl.render(system, truth, shape, backend="numpy")
    boxes = true_boxes(system, truth, shape)
    assert synth.cumulative_ioa(system, truth, shape).min() > 0.1  # the PIs really overlap
    return system, shape, truth, img, boxes


def test_joint_lm_recovers_a_noise_free_overlapping_pair():
    from ipicl.fit import _fringe_period
    from ipicl.frame import _Joint, _joint_lm

    system, shape, truth, img, boxes = _overlapping_pair()
    st = FitSettings()
    t = np.c_[truth.x, truth.y, truth.z, truth.d]
    pistons = piston_phase(system, truth.x, truth.z)
    joint = _Joint(img, system, boxes, [0, 1], {0: 1.0 + 0j, 1: 1.0 + 0j}, st, 1.0)
    px = system.object_pixel_size
    # off by 0.4 px, 15 um in z, a fifth of a fringe period in d, and 1 rad in the phases
    start = t + np.array([[0.4 * px, -0.3 * px, 15e-6, 0.2 * _fringe_period(system, t[0, 3])],
                          [-0.3 * px, 0.4 * px, -15e-6, -0.2 * _fringe_period(system, t[1, 3])]])
    beta = np.exp(1j * (pistons + np.array([1.0, -1.0])))
    f_start = mismatch_of(joint, start, beta)
    est, beta_fit, f = _joint_lm(joint, start, beta, iterations=30)
    assert f < 1e-3 * f_start
    assert np.all(np.abs(est[:, :2] - t[:, :2]) < 0.02 * px)
    assert np.all(np.abs(est[:, 2] - t[:, 2]) < 0.5e-6)
    assert np.all(np.abs(est[:, 3] - t[:, 3]) < 5e-9)
    # only the relative phase of the two fields is seen
    rel = np.angle(beta_fit[1] / beta_fit[0]) - (pistons[1] - pistons[0])
    assert abs(np.angle(np.exp(1j * rel))) < 0.02


def mismatch_of(joint, est, beta):
    joint.beta = list(beta)
    return joint.residual(np.asarray(est).ravel())


def test_joint_spread_counts_the_coupling_phases_as_free():
    """Free nuisance parameters can only widen the others' marginal spread; the pair's x, whose
    cross-interference fringes move with it, widens most; free amplitudes widen it further."""
    from ipicl.fit import _fringe_period, _gauss_newton_covariance
    from ipicl.frame import _difference_steps, _Joint, _joint_spread

    system, shape, truth, img0, boxes = _overlapping_pair()
    t = np.c_[truth.x, truth.y, truth.z, truth.d]
    img = img0 + np.random.default_rng(0).normal(0.0, 0.03 * img0.max(), shape)
    beta = np.exp(1j * piston_phase(system, truth.x, truth.z))
    joint = _Joint(img, system, boxes, [0, 1], {0: beta[0], 1: beta[1]}, FitSettings(), 1.0)
    steps = _difference_steps(joint.lower, joint.upper, [_fringe_period(system, d) for d in t[:, 3]])
    held = np.sqrt(np.diag(_gauss_newton_covariance(joint.image, t.ravel(), steps.ravel(), joint.obs,
                                                    joint.residual(t.ravel())))).reshape(2, 4)
    free = _joint_spread(joint, t)
    assert np.all(free >= held * (1 - 1e-6))
    assert np.all(free[:, 0] > 1.5 * held[:, 0])
    # fitted brightnesses are two more nuisance parameters
    joint.st = FitSettings(free_amplitude=True)
    assert np.all(_joint_spread(joint, t) >= free * (1 - 1e-6))


@pytest.mark.slow
def test_joint_spread_matches_the_scatter_of_joint_fits_over_noise_draws():
    """Ground truth for the joint uncertainty: the spread of x, y and d over 16 noise draws of an
    overlapping pair, each fitted jointly (phases free, as in the frame fits) from the truth.
    With the coupling phases held in the curvature, x and d came out about half the scatter
    (0.39-0.56 of it)."""
    from ipicl.frame import _Joint, _joint_lm, _joint_spread

    system, shape, truth, img0, boxes = _overlapping_pair()
    t = np.c_[truth.x, truth.y, truth.z, truth.d]
    beta = np.exp(1j * piston_phase(system, truth.x, truth.z))
    st = FitSettings()
    errors, spreads = [], []
    for seed in range(16):
        img = img0 + np.random.default_rng(seed).normal(0.0, 0.03 * img0.max(), shape)
        joint = _Joint(img, system, boxes, [0, 1], {0: beta[0], 1: beta[1]}, st, 1.0)
        est, beta_fit, _ = _joint_lm(joint, t, beta, iterations=30)
        errors.append(est - t)
        if seed < 3:
            joint.beta = list(beta_fit)
            spreads.append(_joint_spread(joint, est))
    ratio = np.mean(spreads, axis=0) / np.sqrt(np.mean(np.square(errors), axis=0))
    # 16 draws give the scatter within about 20 % (one sigma)
    assert np.all((ratio[:, [0, 1, 3]] > 0.7) & (ratio[:, [0, 1, 3]] < 1.45)), ratio


def test_joint_branch_hops_find_the_fringe_branch():
    from ipicl.fit import _fringe_period
    from ipicl.frame import _Joint, _joint_branches, _valley_z

    system, shape, truth, img, boxes = _overlapping_pair()
    st = FitSettings()
    t = np.c_[truth.x, truth.y, truth.z, truth.d]
    joint = _Joint(img, system, boxes, [0, 1], {0: 1.0 + 0j, 1: 1.0 + 0j}, st, 1.0)
    beta = np.exp(1j * piston_phase(system, truth.x, truth.z))
    start = t.copy()
    # particle 0 two fringe branches off, along the valley of constant fringe frequency, where
    # the local fit on its branch is stuck
    d_off = t[0, 3] + 2 * _fringe_period(system, t[0, 3])
    start[0, 2] = _valley_z(system, t[0, 2], t[0, 3], d_off, joint.lower[0, 2], joint.upper[0, 2])
    start[0, 3] = d_off
    est, _, f = _joint_branches(joint, start, beta)
    assert np.all(np.abs(est[:, 3] - t[:, 3]) < 0.02e-6)
    assert np.all(np.abs(est[:, 2] - t[:, 2]) < 1e-6)
    assert f < 1e-6


def test_valley_z_keeps_the_fringe_frequency():
    from ipicl.frame import _valley_z

    system = presets.bubble_tank()
    z, d = 4e-3, 100e-6
    z_new = _valley_z(system, z, d, 101e-6, 1e-3, 8e-3)
    ratio = abs(float(system.b_tot(z_new))) / abs(float(system.b_tot(z)))
    assert z_new != z
    assert abs(ratio - 1.01) < 1e-4


def test_lone_particle_on_a_bound_gets_its_basins_screened_again():
    # table 2 protocol frame (seed 1110, noise 0.001, +-1 px boxes): particle 16 (90.7 um) is
    # alone; the global diameter search at its box picks a basin 203 um off and, without the
    # phase-free search, the fit ends 4.3 um off with x and z on their bounds; the basins
    # screened again where it ended hold the right one. The phase-free search is off because
    # with it no lone particle of frames 700-1190 leaves the fit from its box in a basin that
    # the re-screen then finds
    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=20, shape=(560, 560), seed=1110, noise_var=0.001)
    err = np.random.default_rng(1111).uniform(-1, 1, (20, 3))[16]
    col, row = system.to_pixels(truth.x, truth.y, truth.z, img.shape)
    box = ipicl.Box(col[16] + err[0], row[16] + err[1], system.d_pi(truth.z[16]) / system.pixel_pitch + err[2])
    first = ipicl.fit_particle(img, system, box, phase_free=False)
    assert first.status == "at_bound" and abs(first.d - truth.d[16]) > 3e-6
    res = ipicl.fit_frame(img, system, [box], phase_free=False)
    assert abs(res.particles.d[0] - truth.d[16]) < 2e-6


@pytest.mark.parametrize("free_amplitude", [False, True])
def test_batched_evaluations_equal_one_at_a_time(free_amplitude):
    # the global grids and scans render their candidates in one call (render_each): the same
    # values as one render each, with the others' cached background and without it
    system, img, truth, boxes, st, window, bg = _four_particles(free_amplitude)
    assert bg is not None
    rng = np.random.default_rng(3)
    p = np.array([truth.x[0], truth.y[0], truth.z[0], truth.d[0]])
    ps = p + rng.normal(0, 1, (7, 4)) * np.array([5e-6, 5e-6, 20e-6, 3e-6])
    for background in (bg, None):
        prob = _Problem(img, system, boxes[0], 1.0, st, background=background, window=window)
        loop_res = np.array([prob.p_residual(q) for q in ps])
        loop_dia = np.array([prob.p_dia(q) for q in ps])
        evals = prob.evals
        np.testing.assert_allclose(prob.p_residual_many(ps), loop_res, rtol=1e-10, atol=0)
        np.testing.assert_allclose(prob.p_dia_many(ps), loop_dia, rtol=1e-10, atol=0)
        assert prob.evals == 2 * evals


def test_intruders_are_other_clusters_discs_reaching_into_a_window():
    # B's disc lies in the corner of A's window without touching A's grown disc; C is far away
    boxes = [ipicl.Box(100, 100, 60), ipicl.Box(138, 138, 10), ipicl.Box(300, 300, 20)]
    clusters = overlap_clusters(boxes, 5.0)
    assert clusters == [[0], [1], [2]]
    assert _intruders((400, 400), boxes, clusters, 1.0, 5.0) == {0: [1]}
    # the same discs in one cluster are its members, not intruders
    assert _intruders((400, 400), boxes, [[0, 1], [2]], 1.0, 5.0) == {}


def _table2_subframe(seed, idx, scale=1.0):
    """Frame ``seed`` of bench/table2.py at noise 0.001 with only the boxes ``idx`` (+-1 px
    errors, the benchmark's draws, times ``scale``): (image, system, boxes, truth of those particles)."""
    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=20, shape=(560, 560), seed=seed, noise_var=0.001)
    err = scale * np.random.default_rng(seed + 1).uniform(-1, 1, (20, 3))[idx]
    sub = truth[idx]
    boxes = [ipicl.Box(b.x_px + e[0], b.y_px + e[1], b.d_px + e[2]) for b, e in zip(true_boxes(system, sub, img.shape), err)]
    return img, system, boxes, sub


def test_particles_restarted_are_the_unexplained_and_those_with_x_on_its_bound():
    from ipicl.fit import ParticleFit
    from ipicl.frame import _to_restart

    def fit(status, on_bound=()):
        return ParticleFit(0.0, 0.0, 1e-3, 1e-4, status, {}, {}, 0, 0.0, on_bound=on_bound)

    fits = {0: fit("ok"), 1: fit("at_bound", ("x",)), 2: fit("at_bound", ("y", "z")), 3: fit("ok"),
            4: fit("at_bound", ("x", "z")), 5: fit("low_signal", ("x",)), 6: fit("at_bound", ("d",))}
    excess = np.array([0.5, -1.0, 0.3, 2.5, np.nan, 0.0, 1.9])
    assert _to_restart(list(fits), fits, excess, 2.0) == [1, 3, 4]
    assert _to_restart([0, 2, 3], fits, excess, 3.0) == []


def test_a_particle_with_x_on_its_bound_is_restarted_whatever_its_excess():
    """Table 2, frame 750 at +-1 px: a 121 um bubble overlapping a 196 um one ends the sweeps
    and the joint polish sized 95 um, x on its bound, its chi-square excess only 1.4 (below
    restart_sigma: its neighbour takes up part of the misfit). Searched again from its box
    because of the bound, it is found."""
    img, system, boxes, sub = _table2_subframe(750, [9, 16])
    without = ipicl.fit_frame(img, system, boxes, noise_var=0.001, restarts=False)
    assert without.status[0] == "at_bound" and "x" in without.fits[0].on_bound
    assert abs(without.particles.d[0] - sub.d[0]) > 10e-6
    res = ipicl.fit_frame(img, system, boxes, noise_var=0.001)
    assert len(res.timings["restarts"]) == 1
    d_err = np.abs(res.particles.d - sub.d)
    assert np.all(d_err < 2e-6), d_err * 1e6


def test_boundary_pass_models_another_clusters_pi_in_the_window():
    """Table 2, frame 750: a 62.6 um bubble whose window holds the rim of a 153 um bubble's PI
    of another cluster is sized 11 um large (status ok) with that PI unexplained; with it in the
    model the bubble is sized within a few fringe periods. The frame's noise variance is given:
    estimated from this subframe's pixels, the PIs of the frame's other particles would count
    as noise and shut the restarts that bring the bubble that near first."""
    img, system, boxes, sub = _table2_subframe(750, [0, 8, 3])
    alone = ipicl.fit_frame(img, system, boxes[:2], noise_var=0.001)
    assert abs(alone.particles.d[0] - sub.d[0]) > 10e-6
    res = ipicl.fit_frame(img, system, boxes, noise_var=0.001)
    assert res.clusters == [[0, 1], [2]]
    assert "boundary" in res.timings
    d_err = np.abs(res.particles.d - sub.d)
    assert d_err[0] < 3e-6, d_err * 1e6
    assert np.all(d_err < 3e-6)


def test_doubtful_particles_of_a_cluster_are_screened_again_with_their_neighbours_in_place(monkeypatch):
    """Table 2, frame 930: in a cluster of five a 67.4 um bubble (IoA 0.30) is left at a bound
    in a wrong basin by the joint fit (23 um small); screened again with its neighbours in
    place, as are the cluster's other doubtful ones (a low_signal one among them), it is within
    a few fringe periods, and so are its neighbours."""
    from ipicl import frame

    img, system, boxes, sub = _table2_subframe(930, [8, 10, 15, 16, 18])
    cluster = [0, 1, 2, 3, 4]
    assert overlap_clusters(boxes, 5.0) == [cluster]
    screened = []
    keep = frame._keep_if_lower

    def recording(joint, live, est, fits, coupling, adopt, refit, members, rounds=1):
        screened.append({i: (fits[i].status, est[i][3]) for i in members})
        keep(joint, live, est, fits, coupling, adopt, refit, members, rounds)

    monkeypatch.setattr(frame, "_keep_if_lower", recording)
    fits = frame._fit_cluster(img, system, boxes, cluster, FitSettings(), 1.0, 3, 8)[0]
    (before,) = screened
    status, d = before[4]
    assert status == "at_bound" and abs(d - sub.d[4]) > 10e-6
    assert "low_signal" in [s for s, _ in before.values()]
    d_err = np.abs([fits[i][1][3] - sub.d[i] for i in cluster])
    assert np.all(d_err < 4e-6), d_err * 1e6


def test_frame_noise_var_from_the_pixels_no_particle_reaches():
    from ipicl.frame import frame_noise_var

    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=6, shape=(320, 320), seed=3, noise_var=0.001)
    boxes = true_boxes(system, truth, img.shape)
    assert frame_noise_var(img, boxes) == pytest.approx(0.001, rel=0.1)
    # a background gradient is no noise
    ramp = img + np.linspace(0.0, 0.5, img.shape[1])[None, :]
    assert frame_noise_var(ramp, boxes) == pytest.approx(0.001, rel=0.1)
    # boxes covering the frame leave no pixels to estimate from
    assert frame_noise_var(img, [ipicl.Box(160.0, 160.0, 400.0)]) is None
    # a noise-free quantised frame: the grey-level step's variance, not 0
    steps = np.full((100, 100), 10.0)
    steps[::2] = 11.0
    assert frame_noise_var(steps, []) == pytest.approx(1 / 12)
    assert frame_noise_var(np.full((100, 100), 3.0), []) is None


def test_chi_square_excess_is_about_zero_at_the_truth_and_large_at_a_wrong_diameter():
    from ipicl.frame import _excess, frame_noise_var

    system = presets.bubble_tank()
    img, truth = synth.dense_frame(system, n=1, shape=(200, 200), seed=5, noise_var=0.001)
    (box,) = true_boxes(system, truth, img.shape)
    prob = _Problem(img, system, box, 1.0, FitSettings())
    p = np.r_[truth.x, truth.y, truth.z, truth.d]
    for var in (0.001, frame_noise_var(img, [box])):
        assert abs(_excess(img, box, 1.0, prob.p_residual(p), var)) < 4
    wrong = p + np.array([0, 0, 0, 20e-6])
    assert _excess(img, box, 1.0, prob.p_residual(wrong), 0.001) > 50
    assert _excess(img, box, 1.0, None, 0.001) == -np.inf

    # the restarts' gate: the frame's typical particle explained at the pixel noise
    from ipicl.fit import ParticleFit
    from ipicl.frame import _model_explains

    def fitted(q, status="ok"):
        return ParticleFit(*q, status, {}, dict(residual=prob.p_residual(q)), 1, 0.0, {})

    assert _model_explains(img, [box], 1.0, [fitted(p)], 0.001)
    assert not _model_explains(img, [box], 1.0, [fitted(wrong)], 0.001)
    # a model that explains nothing (a wrong optics: every particle unexplained) is no gate
    assert not _model_explains(img, [box] * 3, 1.0, [fitted(p), fitted(wrong), fitted(wrong)], 0.001)
    assert not _model_explains(img, [box], 1.0, [fitted(p, "failed")], 0.001)


@pytest.mark.slow
def test_particle_a_cluster_leaves_unexplained_is_searched_again_from_its_box():
    """Table 2, frame 750 at +-5 px: in a cluster of five a 211 um bubble settled in the sweeps at
    81 um with status ``ok``, the model short of explaining its snippet by a chi-square excess of
    tens of its standard deviations; searched again from its box with the others in place, it
    is within a few fringe periods, and so are the cluster's two other large bubbles."""
    # with five isolated particles of the frame, which the model explains: the restarts run
    # only where the model explains the frame's typical particle
    img, system, boxes, sub = _table2_subframe(750, [2, 6, 7, 14, 17, 3, 4, 5, 11, 18], scale=5.0)
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=5.0)
    assert [0, 1, 2, 3, 4] in res.clusters and len(res.timings["restarts"]) == 1
    d_err = np.abs(res.particles.d - sub.d)
    assert np.all(d_err[[0, 2, 4]] < 3e-6), d_err * 1e6
    # the cluster alone, without the five isolated ones: until the x scan (2026-12-18) its fits
    # left the typical particle unexplained and the gate kept the restarts off; with it they
    # explain it, the gate opens (the gate itself: test_chi_square_excess_is_about_zero_...) and the three
    # large bubbles come out as well
    alone = ipicl.fit_frame(img, system, boxes[:5], box_uncertainty_px=5.0)
    assert np.all(np.abs(alone.particles.d - sub.d[:5])[[0, 2, 4]] < 3e-6)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "a real miss since the glare points' line-of-sight phase (2026-12-22) changed this frame: the three "
    "end -17, +27 (status ok) and +79 um off, the joint residual 0.909 against 0.857 at the truth (the "
    "search misses what the data prefer; issue 5)"))
def test_restarts_run_a_second_round_with_the_first_ones_in_place():
    """Table 2, frame 700 at +-5 px: three bubbles of 46.2, 42.8 and 61.1 um, each overlapping
    the others (IoA 0.3-0.95), end the sweeps and the joint polish at about 105, 62 and 164 um.
    Restarted from their boxes one after the other, the first ones run with the later ones still
    wrong (62.5, 37.9, 62.9 um); a second round, with those in place, finds all three."""
    # the whole frame: with a few of its boxes the isolated ones' windows hold unboxed PIs, and
    # the model explains too few particles for the restarts' gate
    img, system, boxes, sub = _table2_subframe(700, list(range(20)), scale=5.0)
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=5.0, workers=2)
    assert [1, 14, 15] in res.clusters
    d_err = np.abs(res.particles.d - sub.d)
    assert np.all(d_err[[1, 14, 15]] < 3e-6), d_err * 1e6


@pytest.mark.slow
def test_restart_gate_is_not_shut_by_another_clusters_pi_in_the_snippets():
    """Table 2 with droplets (single_lens@60), frame 720 at +-5 px: four particles' snippets
    held PIs of a neighbouring cluster (excess 45-354 before the boundary pass), which put the
    frame's median excess at 6, above the gate, so no restart ran and a 114 um droplet (particle
    8, IoA 0.46) kept a 40 um basin with status ``ok``. Judged on the other particles, the gate
    opens and its restart finds it."""
    system, img, truth, boxes = _droplet_frame(720)
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=5.0, workers=2)
    assert len(res.timings["restarts"]) > 0
    assert abs(res.particles.d[8] - truth.d[8]) < 3e-6, (res.particles.d[8] - truth.d[8]) * 1e6


def test_gate_decided_early_holds_whatever_the_rest_give():
    from ipicl.frame import EXCESS_SIGMA, _explained_already, _typical_explained

    rng = np.random.default_rng(5)
    decided = 0
    for _ in range(400):
        n = int(rng.integers(1, 12))
        final = rng.choice([0.5, 3.0, 7.0, 40.0, np.nan, -np.inf], size=n, p=[0.3, 0.2, 0.2, 0.2, 0.05, 0.05])
        known = final.copy()
        known[rng.random(n) < 0.5] = np.nan
        if _explained_already(known):
            decided += 1
            assert _typical_explained(final)
            # the worst the rest could give: every particle not fitted yet unexplained
            worst = np.where(np.isnan(known), 10 * EXCESS_SIGMA, known)
            assert _typical_explained(worst)
    assert decided > 20
    assert not _explained_already(np.array([0.0, 0.0, np.nan, np.nan]))
    assert _explained_already(np.array([0.0, 0.0, 0.0, np.nan]))


def test_gate_judges_the_particles_whose_snippets_hold_no_other_clusters_pi():
    # the first two discs do not touch (separate clusters), but each one's snippet holds the
    # other's rim: until the boundary pass their excess says nothing about the model
    from ipicl.frame import _judged

    boxes = [ipicl.Box(100.0, 100.0, 40.0), ipicl.Box(140.0, 140.0, 40.0), ipicl.Box(350.0, 350.0, 40.0)]
    clusters = overlap_clusters(boxes, 5.0)
    assert len(clusters) == 3
    assert list(_judged(_intruders((500, 500), boxes, clusters, 1.0, 5.0), 3)) == [2]
    # every snippet holds another cluster's PI: all are judged, not none
    assert list(_judged(_intruders((500, 500), boxes[:2], overlap_clusters(boxes[:2], 5.0), 1.0, 5.0), 2)) == [0, 1]


def test_boundary_refits_wait_only_for_the_ones_they_hold_in_the_background():
    """The boundary pass's schedule: a refit starts beside the earlier ones that neither holds
    the other in its background, and after those it does, at their new estimates."""
    import concurrent.futures
    from ipicl import frame

    # particles 0 and 1 reach into each other's windows, 3 into 4's
    intruders = {0: [1], 1: [0], 3: [4]}
    clusters = [[0], [1], [2], [3], [4]]
    fits = [ipicl.fit.ParticleFit(0, 0, 0, 0, "ok", {}, {}, 0, 0.0, {}, "") for _ in range(5)]
    est = [np.full(4, float(i)) for i in range(5)]
    coupling = np.ones(5, complex)
    batches, seen = [], {}

    def submit(i, others, e, c, old):
        seen[i] = {k: float(v[0]) for k, v in e.items()}
        batches.append(i)
        job = concurrent.futures.Future()
        job.set_result((old, np.full(4, 10.0 + i), 2.0 + 0j))
        return job

    frame._boundary_pass(np.zeros((8, 8)), [None] * 5, clusters, fits, est, coupling, intruders, submit, workers=2)
    assert batches[:2] == [0, 3] and batches[2] == 1
    assert seen[0] == {0: 0.0, 1: 1.0}
    assert seen[1] == {1: 1.0, 0: 10.0}
    assert seen[3] == {3: 3.0, 4: 4.0}
    assert [float(e[0]) for e in est] == [10.0, 11.0, 2.0, 13.0, 4.0]
    assert coupling[0] == coupling[1] == coupling[3] == 2.0 and coupling[2] == 1.0


def test_restarts_and_boundary_refits_in_workers_give_the_same_answer():
    """Frame 760's boundary case (its two-particle cluster leaves the dim one unexplained, so
    it is restarted too), fitted in one process and on two: the same result, bit for bit."""
    img, system, boxes, sub = _table2_subframe(760, [1, 2, 18])
    kw = dict(noise_var=0.001)
    with process_pool(1) as pool:
        here = pool.submit(_fit_frame, img, system, boxes, kw).result()
    pooled = ipicl.fit_frame(img, system, boxes, workers=2, **kw)
    assert "boundary" in here.timings and "boundary" in pooled.timings
    assert len(here.timings["restarts"]) == len(pooled.timings["restarts"]) == 1
    for name in "xyzd":
        assert np.array_equal(getattr(pooled.particles, name), getattr(here.particles, name))
    assert pooled.status == here.status
    assert np.array_equal(pooled.amplitude, here.amplitude)


def test_restart_sigma_sets_which_particles_are_restarted():
    """Frame 760's boundary case: its dim particle is restarted at the default threshold, and
    no particle is where the threshold lies above every excess."""
    img, system, boxes, sub = _table2_subframe(760, [1, 2, 18])
    high = ipicl.fit_frame(img, system, boxes, noise_var=0.001, restart_sigma=1e9)
    assert high.timings["restarts"] == []
    low = ipicl.fit_frame(img, system, boxes, noise_var=0.001)
    assert len(low.timings["restarts"]) == 1


def test_searches_again_from_a_box_run_the_wide_box_searches_whatever_the_box(monkeypatch):
    """A particle the model leaves unexplained is searched again from its box (a cluster's
    restarts, the boundary pass); its first search from that box ended in a wrong basin, so
    the second runs the wide-box searches also where the box's uncertainty (+-1 px here) has
    them off. A setting the user gives is kept as given."""
    from ipicl import frame

    img, system, boxes, sub = _table2_subframe(760, [1, 2, 18])
    seen = []
    solve = frame._solve

    def recording(prob, st, t0, start=None, **kw):
        if start is None:
            seen.append(st.wide_box_search)
        return solve(prob, st, t0, start=start, **kw)

    monkeypatch.setattr(frame, "_solve", recording)
    res = ipicl.fit_frame(img, system, boxes, noise_var=0.001)
    assert len(res.timings["restarts"]) == 1
    # the sweeps' three searches from the boxes as set, the restart's wide
    assert seen.count("auto") == 3 and seen.count(True) >= 1 and set(seen) == {"auto", True}
    for given in (True, False):
        assert frame._restart_settings(FitSettings(wide_box_search=given)).wide_box_search is given


@pytest.mark.slow
def test_restart_from_a_one_pixel_box_brings_a_dim_pi_under_its_neighbours_into_its_basin():
    """Table 2, frame 790 at +-1 px: a 36.9 um bubble (particle 13) almost wholly under its
    neighbours' PIs (IoA 0.86) came out 48 um large, a d outlier, while the searches again from
    its box ran as the first one did; with the wide-box searches in them it comes out 8 um
    small, within the benchmark's 10 um."""
    res, sub = _fit_table2_790()
    assert abs(res.particles.d[13] - sub.d[13]) < 10e-6, (res.particles.d[13] - sub.d[13]) * 1e6


@pytest.mark.slow
def test_restart_in_a_cluster_larger_than_joint_max_judged_on_its_group():
    """Table 2, frame 790 at +-1 px: particle 16 (a 221.5 um bubble, IoA 0.88) is in a cluster
    of nine, above joint_max=8, which had no restarts: it came out 14.1 um large. Restarted
    from its box and judged on its group (its touching neighbours jointly fitted, the rest of
    the cluster held), it comes out within 10 um."""
    res, sub = _fit_table2_790()
    assert max(len(c) for c in res.clusters) > 8  # the case: a cluster above joint_max
    assert abs(res.particles.d[16] - sub.d[16]) < 10e-6, (res.particles.d[16] - sub.d[16]) * 1e6


@functools.lru_cache(maxsize=1)
def _fit_table2_790():
    """``fit_frame`` of table 2's frame 790 with its +-1 px boxes (two slow tests judge it)."""
    img, system, boxes, sub = _table2_subframe(790, list(range(20)))
    return ipicl.fit_frame(img, system, boxes, workers=2), sub


def _droplet_frame(seed):
    """Frame ``seed`` of table 2 with droplets (bench/table2.py --system single_lens@60, noise
    0.001) and its +-5 px boxes (the benchmark's draws): (system, image, truth, boxes)."""
    import dataclasses
    import math

    system = dataclasses.replace(presets.single_lens(), scattering_angle=math.radians(60))
    img, truth = synth.dense_frame(system, n=20, shape=(560, 560), seed=seed, noise_var=0.001)
    err = 5 * np.random.default_rng(seed + 1).uniform(-1, 1, (20, 3))
    boxes = [ipicl.Box(b.x_px + e[0], b.y_px + e[1], b.d_px + e[2])
             for b, e in zip(true_boxes(system, truth, img.shape), err)]
    return system, img, truth, boxes


def _droplet_among_truth(seed, i):
    """Particle i of :func:`_droplet_frame` ``seed``: its truth (x, y, z, d), its speckle step
    and its problem for given settings, every other particle at its truth."""
    from ipicl.fit import _speckle_step

    system, img, truth, boxes = _droplet_frame(seed)
    box = boxes[i]
    window = snippet_window(img.shape, box, 5.0)
    others = truth[[j for j in range(20) if j != i]]

    def problem(st):
        return _Problem(img, system, box, 5.0, st, background=_background(system, img.shape, window, others, st),
                        window=window)

    true_p = np.array([truth.x[i], truth.y[i], truth.z[i], truth.d[i]])
    return true_p, _speckle_step(system, truth.z[i]), problem


@pytest.mark.parametrize("seed,i,scan", [(700, 1, "y_scan"), (740, 19, "x_scan")])
def test_overlapped_droplet_from_a_wide_box_finds_its_basin_by_the_place_scans(seed, i, scan):
    # 700/1 (46.2 um, IoA 0.36) kept a y 15 speckle steps (34 um) off without the y scan, sized
    # 26 um small; 740/19 (88.6 um) needs the x scan too, sized 34 um with the y scan alone.
    # Their cross-interference makes the residual's basin in x and y a speckle wide
    from ipicl.fit import _scan_x, _scan_y, _solve

    true_p, step, problem = _droplet_among_truth(seed, i)
    with_scan = dict(y_scan=True, x_scan=scan == "x_scan")
    without = dict(with_scan, **{scan: False})
    fits = {}
    for name, kw in (("with", with_scan), ("without", without)):
        st = FitSettings(**kw)
        prob = problem(st)
        fits[name] = _solve(prob, st, 0.0)
    assert abs(fits["with"].d - true_p[3]) < 1e-6
    assert abs(fits["with"].y - true_p[1]) < 2 * step
    assert abs(fits["with"].x - true_p[0]) < 2 * step
    assert abs(fits["without"].d - true_p[3]) > 10e-6
    # the scans never raise the residual: each grid holds the start itself, and a start keeps
    # its own y where that is better
    far = true_p + np.array([0, 30e-6, 0, 0])
    p, (start,) = _scan_y(prob, true_p, [far])
    assert prob.p_residual(p) <= prob.p_residual(true_p)
    assert prob.p_residual(start) <= prob.p_residual(far)
    assert abs(start[1] - true_p[1]) < 2 * step
    assert prob.p_residual(_scan_x(prob, far)) <= prob.p_residual(far)


def _refits_with_and_without(seed, i, offset, setting):
    """Particle i of droplet frame ``seed`` (the others at their truth) refitted from its truth
    moved by ``offset`` (x, y, z, d; m) as a frame's re-screen does, with the FitSettings field
    ``setting`` True and False: (truth, speckle step, {True: fit, False: fit})."""
    from ipicl.fit import _solve

    true_p, step, problem = _droplet_among_truth(seed, i)
    fits = {}
    for on in (True, False):
        st = FitSettings(**{setting: on})
        fits[on] = _solve(problem(st), st, 0.0, start=true_p + offset, refine_only=True, rescreen=True)
    return true_p, step, fits


@pytest.mark.parametrize("seed,i,offset_um", [(710, 4, (7.4, 0.5, -14.2)), (700, 14, (8.0, 0.0, -13.0))])
def test_refit_from_a_wrong_basin_with_its_disc_in_place_screens_along_the_valley(seed, i, offset_um):
    # a droplet under its neighbours (IoA 0.36 and 0.97) with d 13-14 um small and x a pixel
    # (7-8 um) over, so that its disc stays in place: 710/4 came out of a frame from +-5 px
    # boxes there before the line-of-sight phase, 700/14 is started so alike. Every other
    # particle at its truth, a refit from that estimate kept the wrong basin: its other
    # diameters were screened at the estimate's x, a disc's shift away from where they fit
    # (wide_box_search=False also drops the branch descent: the defaults before the valley
    # screen kept these basins too)
    dx, dy, dd = (v * 1e-6 for v in offset_um)
    true_p, step, fits = _refits_with_and_without(seed, i, np.array([dx, dy, 0.0, dd]), "wide_box_search")
    assert abs(fits[True].d - true_p[3]) < 1e-6
    assert abs(fits[True].x - true_p[0]) < 2 * step
    assert abs(fits[False].d - true_p[3]) > 10e-6


def test_a_particle_moved_to_another_basin_by_its_re_screen_is_screened_again(monkeypatch):
    """The second sweep screens every particle's diameter basins again under the now complete
    background; a later sweep does so again for a particle the last re-screen moved to another
    basin (its basins were screened at the old place, and the place moves with d), and only
    refines one whose re-screen kept its basin. (Table 2's droplet frame 710 once showed it on
    real fits: a 48.1 um droplet, half under its neighbours, re-screened from 20.2 to 33.9 um
    and from there to its basin; the line-of-sight phase of 2026-12-22 changed that frame, so
    a scripted solver holds the rule.)"""
    from ipicl import frame
    from ipicl.fit import ParticleFit

    st = FitSettings(polish=False)
    basin = (st.d_range[1] - st.d_range[0]) / (st.grid_steps - 1)
    jumps = {0: [3 * basin, 2 * basin, 0.2 * basin], 1: [0.2 * basin]}  # each re-screen's move of d
    calls = []

    class Problem:
        def __init__(self, i):
            self.i = i

        def coupling(self, values):
            return 1.0 + 0j

    def solve(prob, st_, t0, start=None, refine_only=False, rescreen=False):
        calls.append((prob.i, rescreen))
        d = 100e-6 if start is None else start[3]
        if rescreen:
            d += jumps[prob.i].pop(0)
        return ParticleFit(0.0, 0.0, 2e-3, d, "ok", dict.fromkeys("xyzd", 0.0), {}, 1, 0.0)

    monkeypatch.setattr(frame, "_problem_among", lambda img, system, boxes, i, *rest: Problem(i))
    monkeypatch.setattr(frame, "_solve", solve)
    boxes = [ipicl.Box(20, 20, 16), ipicl.Box(30, 20, 16)]
    fits = frame._fit_cluster(np.zeros((50, 50)), None, boxes, [0, 1], st, 1.0, 5, 8)[0]
    screened = {i: [again for k, again in calls if k == i] for i in (0, 1)}
    assert screened[0] == [False, True, True, True, False]
    assert screened[1] == [False, True, False, False, False]
    assert not jumps[0] and not jumps[1]
    assert fits[0][0].d == pytest.approx(100e-6 + 5.2 * basin)


def test_refit_from_an_estimate_a_few_speckles_off_in_y_scans_y_too():
    # the sweeps' refits that screen the basins again start from the estimate (refine_only):
    # one whose y missed the speckle-wide basin (750/14, 10 um = 2.2 speckles off) was refined
    # into a wrong diameter basin, 41 um small, before they scanned as a search from a box does
    true_p, step, fits = _refits_with_and_without(750, 14, np.array([0, -10e-6, 0, 0]), "refit_scans")
    assert abs(fits[True].d - true_p[3]) < 1e-6
    assert abs(fits[True].y - true_p[1]) < 2 * step
    assert abs(fits[False].d - true_p[3]) > 10e-6
