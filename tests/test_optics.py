import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from ipicl import Layer, OpticalSystem, presets
from ipicl.optics import aliasing_limit, interface, propagation, thin_lens


def trace_marginal_ray(system, z):
    """Independent paraxial trace with Snell's law in real angles: PI diameter on the sensor (m).

    Launches the ray from an on-axis point that reaches the aperture edge and follows it
    through the particle's medium, each layer, the lens and the air gap to the sensor.
    """
    a = system.aperture_diameter / 2
    media = [(system.focal_depth + z, system.n_medium)] + [(l.thickness, l.n) for l in system.layers]
    # height at the lens per unit real angle in the particle's medium: sum t_i * (n0 / n_i)
    n0 = system.n_medium
    reach = sum(t * n0 / n for t, n in media)
    u0 = a / reach
    h = a
    u_air = u0 * n0  # Snell, paraxial, into air in front of the lens
    u_after = u_air - h / system.focal_lengths[0]
    h_sensor = h + system.sensor_distance * u_after
    return 2 * abs(h_sensor)


def test_single_lens_focal_plane():
    s = presets.single_lens()
    assert s.focal_depth == pytest.approx(1 / (1 / 0.105 - 1 / 0.200), rel=1e-12)
    assert s.focal_depth * 1e3 == pytest.approx(221.05, abs=0.005)


def test_preset_in_focus_and_self_consistent():
    s = presets.bubble_tank()
    assert abs(s.b_tot(0.0)) < 1e-15
    assert s.focal_depth * 1e3 == pytest.approx(117.92, abs=0.01)
    reduced = 0.1171 + 0.004 / 1.5 + s.focal_depth / 1.333
    assert reduced == pytest.approx(1 / (1 / 0.105 - 1 / 0.2118), rel=1e-12)
    assert s.magnification == pytest.approx(float(s.abcd(0.0)[0, 0]), rel=1e-12)


@pytest.mark.parametrize("z", [0.5e-3, 1e-3, 4e-3, 8e-3, -3e-3])
def test_d_pi_matches_independent_ray_trace(z):
    s = presets.bubble_tank()
    assert s.d_pi(z) == pytest.approx(trace_marginal_ray(s, z), rel=1e-10)


def test_d_pi_reference_numbers():
    s = presets.bubble_tank()
    px = s.pixel_pitch
    assert s.d_pi(1e-3) / px == pytest.approx(15, abs=0.5)
    assert s.d_pi(4e-3) / px == pytest.approx(59, abs=0.5)
    assert s.d_pi(8e-3) / px == pytest.approx(116, abs=0.5)


@pytest.mark.parametrize("z", [1e-3, 4e-3, 8e-3])
def test_dz_per_pixel_closed_form(z):
    s = presets.bubble_tank()
    b1 = float(s.b1(z))
    closed = s.pixel_pitch * s.n_medium * b1 ** 2 / (s.aperture_diameter * s.sensor_distance)
    assert s.dz_per_pixel(z) == pytest.approx(closed, rel=1e-6)
    assert 60e-6 < s.dz_per_pixel(z) < 75e-6


def test_z_from_d_pi_round_trip_both_sides():
    s = presets.bubble_tank()
    z = np.linspace(0.2e-3, 12e-3, 25)
    assert np.allclose(s.z_from_d_pi(s.d_pi(z)), z, rtol=0, atol=1e-12)
    assert np.allclose(s.z_from_d_pi(s.d_pi(-z), side=-1), -z, rtol=0, atol=1e-12)


def test_pixel_mapping():
    s = presets.bubble_tank()
    col, row = s.to_pixels(0.0, 0.0, 3e-3)
    assert (col, row) == ((1392 - 1) / 2, (1040 - 1) / 2)
    c1, r1 = s.to_pixels(1e-3, 2e-3, 0.0)
    assert c1 > col and r1 > row  # columns grow with +x, rows with +y
    assert (c1 - col) * s.object_pixel_size == pytest.approx(1e-3, rel=1e-12)
    cs, rs = s.to_pixels(1e-3, 2e-3, 0.0, shape=(100, 200))
    assert cs - 99.5 == pytest.approx(c1 - col) and rs - 49.5 == pytest.approx(r1 - row)
    x, y = s.from_pixels(cs, rs, 0.0, shape=(100, 200))
    assert (float(x), float(y)) == pytest.approx((1e-3, 2e-3), rel=1e-12)


def test_scattering_angle_off_axis():
    s = presets.single_lens()
    th = s.scattering_angle_at(2e-3, 1e-3)
    assert th == pytest.approx(s.scattering_angle + math.atan(2e-3 / (s.focal_depth + 1e-3)), rel=1e-12)


def test_matrices():
    assert np.allclose(propagation(0.3, 1.5), [[1, 0.2], [0, 1]])
    assert np.allclose(interface(1.0, 1.5), np.eye(2))
    assert np.allclose(thin_lens(0.05), [[1, 0], [-20, 1]])
    s = presets.bubble_tank()
    for z in (0.0, 5e-3):
        assert np.linalg.det(s.abcd(z)) == pytest.approx(1.0, abs=1e-12)


def test_astigmatic_system():
    s = presets.single_lens(focal_length=(0.105, 0.106))
    assert s.astigmatic
    dx, dy = s.d_pi_xy(3e-3)
    assert dx != dy
    assert s.d_pi(3e-3) == pytest.approx(0.5 * (dx + dy))


def test_astigmatic_z_from_d_pi_beyond_the_foci_and_refused_between():
    s = presets.single_lens(focal_length=(0.105, 0.106))
    # each axis's own PI vanishes at its focus: independent of the foci's closed form
    for axis, z_f in zip((0, 1), s._axis_foci()):
        assert s.d_pi_xy(z_f)[axis] < 1e-9 * s.d_pi_xy(z_f)[1 - axis]
    z_near, z_far = sorted(s._axis_foci())
    assert z_near < 0 < z_far
    z = np.r_[z_far + np.linspace(0.2e-3, 8e-3, 9)]
    assert np.allclose(s.z_from_d_pi(s.d_pi(z)), z, rtol=0, atol=1e-12)
    assert np.allclose(s.z_from_d_pi(s.d_pi(z_near - z + z_far), side=-1), z_near - z + z_far, rtol=0, atol=1e-12)
    # between the foci the mean diameter is the same at 1 mm and 2 mm: no z is the answer
    with pytest.raises(ValueError, match="astigmatic"):
        s.z_from_d_pi(s.d_pi(1e-3))
    with pytest.raises(ValueError, match="astigmatic"):
        s.z_from_d_pi(10 * s.pixel_pitch, side=-1)


def test_z_from_d_pi_of_no_diameters_is_empty_on_both_sides():
    s = presets.bubble_tank()
    for side in (1, -1):
        assert s.z_from_d_pi(np.array([]), side=side).shape == (0,)


@pytest.mark.parametrize("call", [
    lambda s: s.to_pixels(np.nan, 0.0, 4e-3),
    lambda s: s.to_pixels(0.0, np.inf, 4e-3),
    lambda s: s.from_pixels(np.nan, 10.0, 4e-3),
    lambda s: s.from_pixels(10.0, [1.0, np.nan], 4e-3),
])
def test_pixel_mapping_refuses_non_finite_positions(call):
    with pytest.raises(ValueError, match="must be finite"):
        call(presets.bubble_tank())


def test_aliasing_limit_consistent():
    s = presets.bubble_tank()
    d = aliasing_limit(s, z=5e-3)
    assert d > 0
    assert aliasing_limit(s, d=d) == pytest.approx(5e-3, rel=1e-9)
    assert aliasing_limit(s, z=7e-3) > d  # more defocus: coarser fringes, larger d allowed


@pytest.mark.parametrize("field,value,match", [
    ("wavelength", float("nan"), "wavelength"),
    ("wavelength", 5.0, "wavelength"),
    ("aperture_diameter", 0.0, "aperture_diameter"),
    ("aperture_diameter", 0.5, "aperture_diameter"),
    ("sensor_distance", 0.05, "sensor_distance"),
    ("pixel_pitch", -1e-6, "pixel_pitch"),
    ("sensor_shape", (0, 10), "sensor_shape"),
    ("scattering_angle", 4.0, "scattering_angle"),
    ("relative_index", 1.0, "relative_index"),
    ("polarisation", "circular", "polarisation"),
    ("layers", (Layer(1.0, 1.5),), "focal plane"),
])
def test_bad_system_input(field, value, match):
    with pytest.raises(ValueError, match=match):
        presets.bubble_tank(**{field: value})


def test_bad_layer_and_z():
    with pytest.raises(ValueError, match="Layer.thickness"):
        Layer(-1e-3, 1.5)
    s = presets.bubble_tank()
    with pytest.raises(ValueError, match="z must be"):
        s.d_pi(float("nan"))
    with pytest.raises(ValueError, match="z must be"):
        s.d_pi(-1.0)
    with pytest.raises(ValueError, match="d_pi"):
        s.z_from_d_pi(-1e-6)
    with pytest.raises(ValueError, match="side"):
        s.z_from_d_pi(1e-4, side=0)
    assert isinstance(dataclasses.replace(s, pixel_pitch=3e-6), OpticalSystem)


@pytest.mark.parametrize("system", [presets.bubble_tank(), presets.single_lens(focal_length=(0.105, 0.106))])
def test_paraxial_closed_form_matches_matrices(system):
    z = np.linspace(-0.5e-3, 9e-3, 7)
    b1, btx, bty = system._paraxial(z)
    assert np.allclose(b1, system.b1(z), rtol=1e-14, atol=0)
    assert np.allclose(btx, system.b_tot(z, "x"), rtol=1e-12, atol=1e-18)
    assert np.allclose(bty, system.b_tot(z, "y"), rtol=1e-12, atol=1e-18)
    assert np.allclose(system.m1(z, "x")[..., 0, 0], 1.0, rtol=0, atol=1e-15)


def test_depths_of_pi_sizes_give_those_sizes_and_skip_the_unreachable():
    from ipicl.systemfile import load_system

    root = Path(__file__).resolve().parents[1]
    for s in (presets.bubble_tank(), load_system(root / "ipicl" / "data" / "systems" / "fj_ipi.toml")):
        zs = s.depths_of_pi_sizes((16, 64, 1e7))
        assert len(zs) == 2 and zs[0] < zs[1]
        assert np.allclose([s.d_pi(z) / s.pixel_pitch for z in zs], [16, 64], rtol=1e-9)
    # the far fj_ipi camera's PIs of 64 px lie tens of mm from focus, which `system show` now names
    rows = dict((label, value) for label, value, _ in s.describe())
    assert 20 < rows["z where d_PI = 64 px"] < 40


@pytest.mark.parametrize("sizes", [(16, -1), (np.nan,), (0,)])
def test_depths_of_pi_sizes_refuses_sizes_that_are_not_diameters(sizes):
    with pytest.raises(ValueError, match="sizes_px must be finite PI diameters > 0"):
        presets.bubble_tank().depths_of_pi_sizes(sizes)
