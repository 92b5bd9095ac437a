"""Renderer under stress (issue 7): float32 (OpenCL single) vs float64 over the accepted range of
optics, depths, frame sizes, emitter counts; determinism; where single precision cannot hold
``RENDER_RTOL["single"]`` the tests demonstrate it and check the documented bound instead.

Measured numbers: ``bench/stability.py`` -> ``bench/results/stability.md``.
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ipicl
from ipicl import presets

from helpers import RENDER_RTOL, SINGLE_ATOL_INCOHERENT, SINGLE_RTOL_MEASURED, rel_l2

CHECK = settings(max_examples=12, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def stressed_system(f_number, pitch, sensor_distance, shape):
    base = presets.bubble_tank()
    return dataclasses.replace(base, aperture_diameter=base.focal_length / f_number, pixel_pitch=pitch,
                               sensor_distance=sensor_distance, sensor_shape=shape)


def single_vs_double(system, scene, shape, queue, **kw):
    single = ipicl.render(system, scene, shape, precision="single", queue=queue, backend="opencl", **kw)
    double = ipicl.render(system, scene, shape, precision="double", queue=queue, backend="opencl", **kw)
    assert np.all(np.isfinite(single))
    return rel_l2(single, double), single, double


def _need_fp64(queue):
    from ipicl import _cl
    if not _cl.has_fp64(queue.device):
        pytest.skip("device lacks cl_khr_fp64: no double reference on it")


@CHECK
@given(f_number=st.floats(1.4, 32.0), pitch=st.floats(2e-6, 20e-6), sensor=st.floats(0.15, 0.4),
       log_z=st.floats(math.log(1e-7), math.log(50e-3)), sign=st.sampled_from([1, -1]),
       n=st.integers(1, 30), seed=st.integers(0, 2 ** 31 - 1))
def test_single_precision_over_optics_and_depth(queue, f_number, pitch, sensor, log_z, sign, n, seed):
    """Random optics (f/1.4-f/32, 2-20 um pixels, sensor 150-400 mm) and depths from 1e-7 m off focus
    to 50 mm (both sides); emitters scattered over and 20 % beyond the frame edges."""
    _need_fp64(queue)
    shape = (96, 112)
    system = stressed_system(f_number, pitch, sensor, shape)
    rng = np.random.default_rng(seed)
    z = np.maximum(sign * math.exp(log_z) * rng.uniform(0.5, 1.0, n), -0.5 * system.focal_depth)
    col = rng.uniform(-0.2 * shape[1], 1.2 * shape[1], n)
    row = rng.uniform(-0.2 * shape[0], 1.2 * shape[0], n)
    x, y = system.from_pixels(col, row, z, shape)
    scene = ipicl.Tracers(x, y, z, rng.uniform(0.1, 3.0, n) * np.exp(2j * np.pi * rng.random(n)))
    err, single, double = single_vs_double(system, scene, shape, queue)
    if double.max() == 0:
        assert single.max() == 0
        return
    assert err <= RENDER_RTOL["single"]


@pytest.mark.parametrize("count", [1, 10, 100, 1000, 10000])
def test_many_emitters_on_one_pixel(queue, count):
    """Up to 1e4 emitters whose PIs all cover the frame centre, random phases."""
    _need_fp64(queue)
    system = presets.bubble_tank()
    shape = (128, 128)
    rng = np.random.default_rng(count)
    z = rng.uniform(2e-3, 4e-3, count)
    x, y = system.from_pixels(63.5 + rng.uniform(-5, 5, count), 63.5 + rng.uniform(-5, 5, count), z, shape)
    scene = ipicl.Tracers(x, y, z, np.exp(2j * np.pi * rng.random(count)))
    err, _, _ = single_vs_double(system, scene, shape, queue)
    assert err <= SINGLE_RTOL_MEASURED


@pytest.mark.parametrize("medium", ["bubble", "droplet"])
def test_particles_single_vs_numpy_over_d_and_z(queue, medium):
    system = presets.bubble_tank() if medium == "bubble" else presets.single_lens(scattering_angle=math.radians(60))
    for d in (20e-6, 300e-6):
        for z in (1e-6, 1e-3, 8e-3, 50e-3):
            n = min(int(system.d_pi(z) / system.pixel_pitch * 1.2) + 48, 256)
            scene = ipicl.Particles(0.0, 0.0, z, d)
            ref = ipicl.render(system, scene, (n, n), backend="numpy")
            img = ipicl.render(system, scene, (n, n), precision="single", queue=queue, backend="opencl")
            assert rel_l2(img, ref) <= SINGLE_RTOL_MEASURED, (d, z)


def test_large_frame_4096(queue):
    """A full 4096 x 4096 frame with PIs on every edge and corner; numpy reference on two windows."""
    _need_fp64(queue)
    shape = (4096, 4096)
    system = dataclasses.replace(presets.bubble_tank(), sensor_shape=shape)
    rng = np.random.default_rng(4096)
    n = 40
    z = rng.uniform(1e-3, 8e-3, n)
    col = np.concatenate([rng.uniform(-50, 4146, n - 8), [0, 4095, 0, 4095, 2048, 2048, -20, 4116]])
    row = np.concatenate([rng.uniform(-50, 4146, n - 8), [0, 0, 4095, 4095, -10, 4105, 2048, 2048]])
    x, y = system.from_pixels(col, row, z, shape)
    scene = ipicl.Tracers(x, y, z, np.exp(2j * np.pi * rng.random(n)))
    err, single, double = single_vs_double(system, scene, shape, queue)
    assert err <= SINGLE_RTOL_MEASURED
    for window in ((0, 0, 160, 160), (3936, 3936, 160, 160)):
        r0, c0, nr, nc = window
        ref = ipicl.render(system, scene, shape, backend="numpy", window=window)
        assert rel_l2(double[r0:r0 + nr, c0:c0 + nc], ref) <= RENDER_RTOL["double"]


def test_render_is_deterministic(queue, precision):
    system = presets.bubble_tank()
    rng = np.random.default_rng(3)
    z = rng.uniform(1e-3, 8e-3, 200)
    x, y = system.from_pixels(rng.uniform(0, 200, 200), rng.uniform(0, 150, 200), z, (150, 200))
    scene = ipicl.Tracers(x, y, z, np.exp(2j * np.pi * rng.random(200)))
    first = ipicl.render(system, scene, (150, 200), precision=precision, queue=queue, backend="opencl")
    for _ in range(2):
        again = ipicl.render(system, scene, (150, 200), precision=precision, queue=queue, backend="opencl")
        assert np.array_equal(first, again)
    particles = ipicl.Particles(0.0, 0.0, 4e-3, 120e-6)
    a = ipicl.render(system, particles, (96, 96), precision=precision, queue=queue, backend="opencl")
    b = ipicl.render(system, particles, (96, 96), precision=precision, queue=queue, backend="opencl")
    assert np.array_equal(a, b)


def test_numpy_reference_is_deterministic():
    system = presets.bubble_tank()
    particles = ipicl.Particles([0.0, 2e-4], [0.0, 1e-4], [4e-3, 5e-3], [120e-6, 60e-6])
    a = ipicl.render(system, particles, (96, 96), backend="numpy")
    b = ipicl.render(system, particles, (96, 96), backend="numpy")
    assert np.array_equal(a, b)


def _cancelling_pair(amplitude=1.0, eps=0.0):
    """Two emitters at the same point with opposite amplitudes (up to eps): the coherent sum nearly vanishes."""
    system = presets.bubble_tank()
    return system, ipicl.Tracers([0.0, 0.0], [0.0, 0.0], [4e-3, 4e-3], [amplitude, -amplitude * (1 - eps)])


def test_single_precision_bound_under_destructive_interference(queue):
    """Where fields cancel, float32 keeps an absolute error of a few ulp of the incoherent sum, not a
    relative one: |I32 - I64| <= SINGLE_ATOL_INCOHERENT * N * sum_j |E_j|^2 (documented bound)."""
    _need_fp64(queue)
    system, scene = _cancelling_pair(eps=1e-3)
    shape = (96, 96)
    _, single, double = single_vs_double(system, scene, shape, queue)
    inc = ipicl.render(system, scene, shape, mode="incoherent_intensity", precision="double", queue=queue,
                       backend="opencl")
    assert np.max(np.abs(single - double)) <= SINGLE_ATOL_INCOHERENT * len(scene) * inc.max()


@pytest.mark.xfail(strict=True, reason=(
    "float32 cannot meet RENDER_RTOL['single'] = 1e-4 relative L2 where fields cancel: two emitters of "
    "amplitude 1 and -(1 - eps) at one point give a relative L2 error of 7e-5 (eps = 1e-2), 6.3e-4 "
    "(eps = 1e-3), 7.6e-3 (eps = 1e-4), measured on PoCL; the absolute error stays <= 1e-7 of the "
    "incoherent sum. Use precision='double' for such scenes."))
def test_single_precision_relative_error_under_destructive_interference(queue):
    _need_fp64(queue)
    system, scene = _cancelling_pair(eps=1e-3)
    err, _, _ = single_vs_double(system, scene, (96, 96), queue)
    assert err <= RENDER_RTOL["single"]


@pytest.mark.parametrize("amplitude", [1e-30, 1e-25, 1e16, 1e20])
def test_single_precision_amplitude_range(queue, amplitude):
    system = presets.bubble_tank()
    scene = ipicl.Tracers(0.0, 0.0, 4e-3, amplitude)
    ref = ipicl.render(system, scene, (64, 64), backend="numpy")
    try:
        img = ipicl.render(system, scene, (64, 64), precision="single", queue=queue, backend="opencl")
    except ValueError as err:
        assert "amplitude" in str(err)
        return
    assert np.all(np.isfinite(img))
    assert rel_l2(img, ref) <= RENDER_RTOL["single"]


def test_emitters_far_beyond_the_frame(queue):
    """PIs entirely outside the frame contribute exactly nothing; straddling ones are clipped, not lost."""
    system = presets.bubble_tank()
    shape = (64, 64)
    z = np.array([4e-3, 4e-3, 4e-3])
    x, y = system.from_pixels(np.array([-500.0, 32.0, 70.0]), np.array([32.0, 5000.0, 32.0]), z, shape)
    scene = ipicl.Tracers(x, y, z)
    img = ipicl.render(system, scene, shape, precision="single", queue=queue, backend="opencl")
    ref = ipicl.render(system, scene, shape, backend="numpy")
    assert img[:, :20].max() == 0 and ref[:, :20].max() == 0  # footprint of the one at col 70: 1.25 R + margin
    assert img.max() > 0
    assert rel_l2(img, ref) <= SINGLE_RTOL_MEASURED


def test_footprint_edge_decided_in_float32(queue):
    _need_fp64(queue)
    base = presets.single_lens()
    system = dataclasses.replace(base, aperture_diameter=0.011727698978337508, pixel_pitch=1.9992776664116047e-05,
                                 sensor_distance=0.17913158134559035, sensor_shape=(175, 155))
    scene = ipicl.Tracers(0.0014620386507185627, 0.00016854927998438498, 0.0013117516826353969,
                          88.54497935184499 + 11.355608882074815j)
    err, single, double = single_vs_double(system, scene, (175, 155), queue, mode="field")
    # pixel (88, 131) lies at 0.9999987 of the footprint radius
    assert abs(single[88, 131] - double[88, 131]) <= 1e-4 * np.abs(double).max()
    assert err <= RENDER_RTOL["single"]


def test_overflowing_amplitude_is_an_error_not_inf():
    system = presets.bubble_tank()
    with pytest.raises(ValueError, match="amplitude"):
        ipicl.render(system, ipicl.Tracers(0.0, 0.0, 4e-3, 1e200), (32, 32), backend="numpy")
