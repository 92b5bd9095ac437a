"""Mismatch functionals on degenerate images, ssim vs scikit-image, and bad inputs across the API
(issue 7): every rejected input raises ValueError naming the parameter; degenerate images give a
clear ValueError or a finite value, never NaN.  Known gaps are strict xfails (see the report in
docs/accuracy.md).
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ipicl
from ipicl import presets
from ipicl.mismatch import diameter_mismatch, position_mismatch, ssim

from helpers import SSIM_ATOL

skimage_metrics = pytest.importorskip("skimage.metrics")

RNG = np.random.default_rng(0)
OBS = RNG.random((32, 40))
DEGENERATE = {
    "constant": np.full((32, 40), 3.0),
    "zeros": np.zeros((32, 40)),
    "saturated": np.full((32, 40), 4095.0),
    "half-saturated": np.where(RNG.random((32, 40)) > 0.5, 4095.0, 1000.0),
    "one-pixel": np.pad(np.ones((1, 1)), ((15, 16), (20, 19))),
    "tiny": OBS * 1e-300,
}


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.integers(7, 48), cols=st.integers(7, 48), scale=st.floats(1e-3, 1e4),
       offset=st.floats(-1e3, 1e3), seed=st.integers(0, 2 ** 31 - 1), batch=st.integers(1, 3))
def test_ssim_equals_skimage(rows, cols, scale, offset, seed, batch):
    rng = np.random.default_rng(seed)
    obs = offset + scale * rng.random((rows, cols))
    sims = offset + scale * (0.7 * rng.random((batch, rows, cols)) + 0.3 * (obs - offset) / scale)
    data_range = float(obs.max() - obs.min()) or 1.0
    got = ssim(sims, obs, data_range)
    for k in range(batch):
        ref = skimage_metrics.structural_similarity(sims[k], obs, data_range=data_range)
        assert abs(got[k] - ref) <= SSIM_ATOL


@pytest.mark.parametrize("name", sorted(DEGENERATE))
@pytest.mark.parametrize("role", ["sim", "obs", "both"])
def test_mismatch_on_degenerate_images_is_finite(name, role):
    img = DEGENERATE[name]
    sim = img if role in ("sim", "both") else OBS
    obs = img if role in ("obs", "both") else OBS
    for value in (position_mismatch(sim, obs), diameter_mismatch(sim, obs)):
        assert np.isfinite(value) and -1.0 - 1e-12 <= value <= 1.0 + 1e-12
    with np.errstate(invalid="raise", divide="raise", over="raise"):
        value = ssim(sim, obs, 1.0)
    assert np.isfinite(value)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_observation_rejected(bad):
    obs = OBS.copy()
    obs[3, 4] = bad
    for fn in (position_mismatch, diameter_mismatch):
        with pytest.raises(ValueError, match="obs"):
            fn(OBS, obs)
    with pytest.raises(ValueError, match="obs"):
        ssim(OBS, obs, 1.0)


def test_all_nan_simulation_never_nan():
    """position_mismatch / diameter_mismatch map a non-finite candidate to the neutral value 0."""
    sim = np.full_like(OBS, np.nan)
    for fn in (position_mismatch, diameter_mismatch):
        try:
            value = fn(sim, OBS)
        except ValueError as err:
            assert "sim" in str(err)
        else:
            assert np.isfinite(value)


def test_ssim_nan_simulation():
    value = None
    try:
        value = ssim(np.full_like(OBS, np.nan), OBS, 1.0)
    except ValueError as err:
        assert "sim" in str(err)
        return
    assert np.isfinite(value)


@pytest.mark.parametrize("data_range", [np.inf, "1.0", np.array([1.0, 2.0])])
def test_ssim_bad_data_range(data_range):
    with pytest.raises(ValueError, match="data_range"):
        ssim(OBS, OBS, data_range)


@pytest.mark.parametrize("data_range", [0.0, -1.0, np.nan])
def test_ssim_nonpositive_data_range(data_range):
    with pytest.raises(ValueError, match="data_range"):
        ssim(OBS, OBS, data_range)


@pytest.mark.parametrize("fn", [position_mismatch, diameter_mismatch])
def test_mismatch_shape_errors(fn):
    with pytest.raises(ValueError, match="sim"):
        fn(np.zeros((3, 32, 41)), OBS)
    with pytest.raises(ValueError, match="obs"):
        fn(np.zeros((5, 5)), np.zeros((5, 5)))
    with pytest.raises(ValueError, match="obs"):
        fn(np.zeros((0, 0)), np.zeros((0, 0)))


# ------------------------------------------------------------------ bad inputs, ValueError naming it
SYSTEM = presets.bubble_tank()
TRACER = ipicl.Tracers(0.0, 0.0, 4e-3)

SYSTEM_CASES = [
    ("wavelength", np.nan), ("wavelength", 1e-3), ("pixel_pitch", 0.0), ("pixel_pitch", 1e-3),
    ("sensor_shape", (0, 5)), ("sensor_shape", (5, 5, 5)), ("sensor_shape", (5.5, 5)),
    ("scattering_angle", 4.0), ("scattering_angle", np.nan), ("relative_index", 1.0),
    ("relative_index", -1.0), ("polarisation", "circular"), ("n_medium", -1.0),
    ("aperture_diameter", 1.0), ("aperture_diameter", 0.0), ("sensor_distance", 0.05),
    ("focal_length", 0.0), ("focal_length", (0.1, 0.1, 0.1)), ("layers", (1,)),
    ("sensor_shape", (None, 3)), ("sensor_shape", 5), ("sensor_shape", (True, 5)), ("sensor_shape", (np.inf, 5)),
    ("layers", None), ("layers", "glass"), ("polarisation", np.array(["parallel"])),
]


@pytest.mark.parametrize("field,value", SYSTEM_CASES, ids=[f"{f}={v!r}" for f, v in SYSTEM_CASES])
def test_bad_optical_system(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(SYSTEM, **{field: value})


RENDER_CASES = [
    ("footprint", np.nan), ("footprint", 5.0), ("margin", np.nan), ("margin", -1.0),
    ("oversample", 0), ("oversample", 2.5), ("oversample", "2"), ("terms", 7), ("mode", "x"),
    ("precision", "half"), ("window", (0, 0, 4)), ("window", (0, 0, 0, 4)),
    ("window", (np.nan, 0, 4, 4)), ("window", (np.inf, 0, 4, 4)), ("groups", [0.5]), ("groups", ["a"]),
]


@pytest.mark.parametrize("name,value", RENDER_CASES, ids=[f"{n}={v!r}" for n, v in RENDER_CASES])
def test_bad_render_arguments_name_the_parameter(name, value):
    with pytest.raises(ValueError, match=name):
        ipicl.render(SYSTEM, TRACER, (16, 16), backend="numpy", **{name: value})


@pytest.mark.parametrize("name,value", [("oversample", np.nan), ("footprint", "2"), ("margin", "1")])
def test_render_argument_type_errors(name, value):
    with pytest.raises(ValueError, match=name):
        ipicl.render(SYSTEM, TRACER, (16, 16), backend="numpy", **{name: value})


@pytest.mark.parametrize("shape", [16, (np.inf, 16), (True, True), (16, np.nan)])
def test_render_bad_shape(shape):
    with pytest.raises(ValueError, match="shape"):
        ipicl.render(SYSTEM, TRACER, shape, backend="numpy")


@pytest.mark.parametrize("window", [(0.5, 0, 4, 4), (100, 100, 4, 4), (-20, 0, 4, 4)])
def test_render_window_outside_or_fractional(window):
    with pytest.raises(ValueError, match="window"):
        ipicl.render(SYSTEM, TRACER, (16, 16), backend="numpy", window=window)


def test_render_zero_particles():
    img = ipicl.render(SYSTEM, ipicl.Particles([], [], [], []), (16, 16), backend="numpy")
    assert img.shape == (16, 16) and not img.any()


def test_render_zero_tracers():
    img = ipicl.render(SYSTEM, ipicl.Tracers([], [], []), (16, 16), backend="numpy")
    assert img.shape == (16, 16) and not img.any()


def test_mie_fractional_n_terms():
    from ipicl.scattering import mie_S1S2
    with pytest.raises(ValueError, match="n_terms"):
        mie_S1S2(1.5, 10.0, 0.1, n_terms=2.5)


def test_dz_per_pixel_at_focus():
    with pytest.raises(ValueError, match="z"):
        SYSTEM.dz_per_pixel(0.0)


SCATTER_CASES = [
    ("m", dict(m=np.nan)), ("m", dict(m=1.0)), ("m", dict(m=1.5 + 0.1j)), ("x", dict(x=0.0)),
    ("x", dict(x=np.inf)), ("theta", dict(theta=-0.1)), ("theta", dict(theta=np.nan)),
    ("theta", dict(theta=[[0.1]])), ("n_terms", dict(n_terms=0)),
]


@pytest.mark.parametrize("name,kw", SCATTER_CASES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(SCATTER_CASES)])
def test_bad_mie_arguments(name, kw):
    from ipicl.scattering import mie_S1S2
    args = dict(m=1.5, x=10.0, theta=0.1)
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        mie_S1S2(**args)


def test_bad_scattering_arguments():
    from ipicl.scattering import debye_S1S2, emitter_table, glare_points
    with pytest.raises(ValueError, match="p must"):
        debye_S1S2(1.5, 10.0, 0.1, -1)
    with pytest.raises(ValueError, match="reflection"):
        debye_S1S2(1.5, 10.0, 0.1, 1, reflection="x")
    with pytest.raises(ValueError, match="d must"):
        glare_points(SYSTEM, 0.0)
    with pytest.raises(ValueError, match="theta"):
        glare_points(SYSTEM, 1e-4, 4.0)
    with pytest.raises(ValueError, match="orders"):
        glare_points(SYSTEM, 1e-4, orders=())
    with pytest.raises(ValueError, match="threshold"):
        emitter_table(SYSTEM, [1e-4], 1.0, threshold=np.nan)
    with pytest.raises(ValueError, match="theta"):
        emitter_table(SYSTEM, [1e-4, 2e-4], [1.0, 1.0, 1.0])


@pytest.mark.parametrize("kw,name", [
    (dict(d=np.nan), "d"), (dict(d=np.inf), "d"), (dict(d=0.0), "d"), (dict(z=np.nan), "z"),
    (dict(x=1j), "x"), (dict(y="a"), "y"),
])
def test_bad_particles(kw, name):
    args = dict(x=0.0, y=0.0, z=1e-3, d=1e-4)
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        ipicl.Particles(**args)


def test_bad_optics_queries():
    from ipicl.optics import aliasing_limit
    with pytest.raises(ValueError, match="z"):
        SYSTEM.to_pixels(0.0, 0.0, np.nan)
    with pytest.raises(ValueError, match="z must be"):
        SYSTEM.d_pi(-1.0)
    with pytest.raises(ValueError, match="d_pi"):
        SYSTEM.z_from_d_pi(-1.0)
    with pytest.raises(ValueError, match="z"):
        aliasing_limit(SYSTEM, z=math.nan)
    with pytest.raises(ValueError, match="d must"):
        aliasing_limit(SYSTEM, d=-1e-4)
