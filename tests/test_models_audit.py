"""Physics and geometry against independent closed forms, on systems the presets do not cover.

References written out here, not taken from the package:

* Paraxial thin lens behind flat layers. A ray from the axis at depth ``D + z`` in the medium
  (index n, ``D`` the focal depth), refracted by Snell's law at each flat layer ``(t_i, n_i)``,
  reaches the lens at height ``h``; the lens bends it by ``-h / f`` and after ``s`` it is at
  ``h + s tan(u')``. The PI diameter is ``D_a |x_sensor / h|`` for a marginal ray, the PI centre
  is where the ray through the lens centre lands. In focus (``z = 0``) the marginal ray meets the
  axis on the sensor: ``1/f = 1/s + 1/b_f`` with ``b_f = (D / n) + sum(t_i / n_i)``.
* Two coherent points a distance ``Delta`` apart at the same depth give fringes of period
  ``lambda |B_tot| / Delta`` on the sensor (Fresnel kernel ``exp(i k x^2 / (2 B))`` with reduced
  ``B`` and vacuum ``k``); the light through a Gaussian-sum aperture ``T`` carries the power
  ``|S|^2 / (lambda B_1)^2 * integral |T|^2 dA``.
* van de Hulst rays: order p leaves the sphere at impact parameter ``a cos(tau)`` with deviation
  ``2 tau - 2 p tau'`` (``cos tau = m cos tau'``); the intensity is
  ``x^2 |eps|^2 sin(tau) cos(tau) / (sin(theta) |d theta' / d tau|)``,
  ``eps_0 = r``, ``eps_p = (1 - r^2)(-r)^(p-1)``, Fresnel ``r`` from the textbook formulas.
"""

import dataclasses
import math

import numpy as np
import pytest

from ipicl import presets
from ipicl.aperture import gaussian_expansion
from ipicl.optics import Layer, OpticalSystem, aliasing_limit
from ipicl.render import render
from ipicl.scattering import emitter_table, fringe_separation, glare_points
from ipicl.scattering.geometric import go_amplitudes, trace_rays
from ipicl.scene import Particles, Tracers
from ipicl.synth import dense_frame, source_density
from ipicl.systemfile import dumps_system, load_system

LAM, F, S2, DA, N, PITCH = 633e-9, 0.05, 0.08, 0.01, 1.5, 4e-6
LAYERS = ((0.003, 1.7), (0.02, 1.0))


def _odd(focal_length=F, **kw):
    params = dict(n_medium=N, layers=tuple(Layer(t, n) for t, n in LAYERS),
                  scattering_angle=math.radians(50.0), relative_index=1.2)
    params.update(kw)
    return OpticalSystem(LAM, focal_length, DA, S2, PITCH, (301, 400), **params)


def _focal_depth():
    b_f = F * S2 / (S2 - F)
    return N * (b_f - sum(t / n for t, n in LAYERS))


def _snell_trace(x0, z, u, f=F):
    """(height at the lens, height on the sensor) of a real ray leaving (x0, z) at angle u (rad)."""
    h = x0 + (_focal_depth() + z) * math.tan(u)
    invariant = N * math.sin(u)
    for t, n in LAYERS:
        h += t * math.tan(math.asin(invariant / n))
    slope = math.tan(math.asin(invariant)) - h / f
    return h, h + S2 * slope


def test_focal_depth_and_magnification_against_the_thin_lens_law():
    s = _odd()
    assert s.focal_depth == pytest.approx(_focal_depth(), rel=1e-14)
    # in focus the chief ray lands at -s / b_f times the height
    assert s.magnification == pytest.approx(-S2 / (F * S2 / (S2 - F)), rel=1e-14)
    h, x2 = _snell_trace(0.0, 0.0, 1e-7)
    assert abs(x2 / h) < 1e-9


@pytest.mark.parametrize("z", [-0.02, -5e-3, -1e-3, 1e-3, 4e-3, 1e-2, 0.1])
def test_d_pi_against_a_snell_ray_trace_and_its_inverse(z):
    s = _odd()
    h, x2 = _snell_trace(0.0, z, 1e-7)
    assert s.d_pi(z) == pytest.approx(DA * abs(x2 / h), rel=1e-8)
    side = 1 if z > 0 else -1
    assert s.z_from_d_pi(s.d_pi(z), side) == pytest.approx(z, rel=1e-10, abs=1e-15)


@pytest.mark.parametrize("z", [-0.03, -8e-3, 8e-3, 0.05])
def test_astigmatic_d_pi_per_axis_and_inverse(z):
    fx, fy = 0.05, 0.0505
    s = _odd(focal_length=(fx, fy))
    b_f = 1.0 / (0.5 * (1 / fx + 1 / fy) - 1 / S2)
    b1 = b_f + z / N
    want = [DA * abs(b1 + S2 * (1 - b1 / f)) / b1 for f in (fx, fy)]
    assert np.allclose(s.d_pi_xy(z), want, rtol=1e-12)
    assert s.z_from_d_pi(s.d_pi(z), 1 if z > 0 else -1) == pytest.approx(z, rel=1e-10)


@pytest.mark.parametrize("shape", [(301, 400), (100, 121), (7, 8), (1, 1)])
def test_pixel_mapping_follows_the_chief_ray_and_round_trips(shape):
    s = _odd()
    z, x0, y0 = -3e-3, 1e-4, -6e-5

    def lens_height(u):
        return _snell_trace(x0, z, u)[0]

    lo, hi = -1e-2, 1e-2                  # chief ray: the one through the lens centre
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if lens_height(mid) > 0 else (mid, hi)
    x2 = _snell_trace(x0, z, mid)[1]      # inverted image: x2 < 0 for x0 > 0
    col, row = s.to_pixels(x0, y0, z, shape)
    c0, r0 = (shape[1] - 1) / 2, (shape[0] - 1) / 2
    # the real ray is off the paraxial one by ~u^2 (u ~ 5e-4 rad here)
    assert float(col - c0) * PITCH == pytest.approx(-x2, rel=1e-6)
    assert float(row - r0) * PITCH == pytest.approx(-x2 * y0 / x0, rel=1e-6)
    x, y = s.from_pixels(col, row, z, shape)
    assert (float(x), float(y)) == pytest.approx((x0, y0), rel=1e-12)


def test_aliasing_limit_against_the_two_point_fringe_period():
    s = _odd(focal_length=(0.05, 0.0505))
    dw = fringe_separation(1.2, math.radians(50.0))
    for z in (3e-3, 6e-3):
        b1 = 1.0 / (0.5 * (1 / 0.05 + 1 / 0.0505) - 1 / S2) + z / N
        b_x = abs(b1 + S2 * (1 - b1 / 0.05))
        d = aliasing_limit(s, z=z)
        # fringe period lambda |B| / (d dw / 2) equals two pixels
        assert LAM * b_x / (d * dw / 2) == pytest.approx(2 * PITCH, rel=1e-12)
        assert aliasing_limit(s, d=d) == pytest.approx(z, rel=1e-10)


def _row_period(img, row, c0, half):
    sig = img[row - 3:row + 4].mean(axis=0)[int(c0) - half:int(c0) + half + 1]
    sig = (sig - sig.mean()) * np.hanning(sig.size)
    pad = 64
    spec = np.abs(np.fft.rfft(sig, sig.size * pad))
    k = 2 * pad + int(np.argmax(spec[2 * pad:]))
    return sig.size * pad / k


@pytest.mark.parametrize("z", [15e-3, -12e-3])
def test_rendered_tracer_power_centre_and_fringe_period(z):
    s = _odd()
    shape = (181, 200)
    b1, bt, _ = s._paraxial(z)
    A, B = gaussian_expansion(15)
    t = np.linspace(0.0, 3.0, 60001)
    profile = np.abs((A[None, :] * np.exp(-B[None, :] * t[:, None] ** 2)).sum(axis=1)) ** 2
    area = np.pi * (DA / 2) ** 2 * float(np.sum(0.5 * (profile[1:] * t[1:] + profile[:-1] * t[:-1]) * np.diff(t)) * 2)
    img = render(s, Tracers(0.0, 0.0, z), shape, backend="numpy", terms=15, footprint=4.0, margin=100.0)
    assert img.sum() == pytest.approx(area / (LAM * b1) ** 2, rel=2e-4)

    x0, y0 = 1.3e-4, -0.7e-4
    img = render(s, Tracers(x0, y0, z), shape, backend="numpy", terms=15)
    col, row = s.to_pixels(x0, y0, z, shape)
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    assert (img * cc).sum() / img.sum() == pytest.approx(float(col), abs=2e-3)
    assert (img * rr).sum() / img.sum() == pytest.approx(float(row), abs=2e-3)

    sep = 40e-6
    img = render(s, Tracers([-sep / 2, sep / 2], 0.0, z), shape, backend="numpy", terms=15)
    c0, r0 = s.to_pixels(0.0, 0.0, z, shape)
    period = _row_period(img, int(round(float(r0))), float(c0), int(0.35 * s.d_pi(z) / PITCH))
    assert period == pytest.approx(LAM * abs(bt) / sep / PITCH, rel=0.01)


@pytest.mark.parametrize("system", [_odd(focal_length=(0.05, 0.051)), presets.bubble_tank()],
                         ids=["odd", "bubble_tank"])
@pytest.mark.parametrize("shape", [(101, 120), (100, 121)])
def test_window_and_oversample_are_crops_and_finer_pixels(system, shape):
    p = Particles([1e-5, -4e-5], [2e-5, 0.0], [3e-3, 4e-3], [60e-6, 90e-6])
    full = render(system, p, shape, backend="numpy")
    win = render(system, p, shape, backend="numpy", window=(10, 7, 50, 61))
    assert np.allclose(win, full[10:60, 7:68], rtol=0, atol=1e-13 * full.max())
    # oversample 2 = the same camera with half the pitch, 2 x 2 fine pixels summed
    kw = dict(backend="numpy", footprint=4.0, margin=60.0)
    coarse = render(system, p, shape, oversample=2, **kw)
    fine = render(dataclasses.replace(system, pixel_pitch=system.pixel_pitch / 2), p,
                  (2 * shape[0], 2 * shape[1]), **kw)
    fine = fine.reshape(shape[0], 2, shape[1], 2).sum(axis=(1, 3))
    assert np.allclose(coarse, fine, rtol=0, atol=1e-12 * coarse.max())


def _van_de_hulst(m, p, theta, samples=200001):
    """[(w, I_perp / x^2, I_par / x^2)] of the order-p rays at theta, by brute-force root finding."""
    lo = math.acos(m) if (m < 1 and p >= 1) else 0.0
    tau = np.linspace(lo, math.pi / 2, samples)[1:-1]
    dev = 2 * tau - (2 * p * np.arccos(np.cos(tau) / m) if p else 0.0)
    out = []
    for q in (1, -1):
        for k in range(-3, 4):
            f = dev - (2 * math.pi * k + q * theta)
            for i in np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)[0]:
                t = tau[i] - f[i] * (tau[i + 1] - tau[i]) / (f[i + 1] - f[i])
                rate = (f[i + 1] - f[i]) / (tau[i + 1] - tau[i])
                cos_i, cos_t = math.sin(t), math.sqrt(max(m * m - math.cos(t) ** 2, 0.0))
                row = [q * math.cos(t)]
                for r in ((cos_i - cos_t) / (cos_i + cos_t), (m * m * cos_i - cos_t) / (m * m * cos_i + cos_t)):
                    eps = r if p == 0 else (1 - r * r) * (-r) ** (p - 1)
                    row.append(eps ** 2 * math.sin(t) * math.cos(t) / (math.sin(theta) * abs(rate)))
                out.append(tuple(row))
    return sorted(out)


@pytest.mark.parametrize("m", [1.1, 1.5, 1 / 1.333, 0.6])
@pytest.mark.parametrize("deg", [17.0, 55.0, 95.0, 130.0, 165.0])
def test_glare_positions_and_go_intensities_against_van_de_hulst(m, deg):
    theta = math.radians(deg)
    rays = trace_rays(m, np.array([theta, theta]), (0, 1, 2))
    amp = {pol: go_amplitudes(m, 1.0, rays, pol)[:, 0] for pol in ("perpendicular", "parallel")}
    for p in (0, 1, 2):
        want = [(math.cos(theta / 2),)] if p == 0 else _van_de_hulst(m, p, theta)
        sel = (rays.p == p) & rays.exists[:, 0]
        assert sel.sum() == len(want)
        got = sorted(zip(rays.w[sel, 0], np.abs(amp["perpendicular"][sel]) ** 2, np.abs(amp["parallel"][sel]) ** 2))
        for g, w in zip(got, want):
            assert g[0] == pytest.approx(w[0], abs=1e-6)
            if p:
                assert g[1:] == pytest.approx(w[1:], rel=2e-3, abs=1e-9)


def test_total_reflection_glare_point_has_unit_fresnel_magnitude():
    # bubble below the critical angle 2 acos(m): |S_0| = x |r| / 2 with |r| = 1
    m, theta = 1 / 1.333, math.radians(60.0)
    rays = trace_rays(m, np.array([theta, theta]), (0,))
    for pol in ("perpendicular", "parallel"):
        assert abs(go_amplitudes(m, 800.0, rays, pol)[0, 0]) == pytest.approx(400.0, rel=1e-12)


@pytest.mark.parametrize("m, n_medium, pol, d, deg", [
    (1 / 1.333, 1.333, "parallel", 206e-6, 82.5),
    (1 / 1.333, 1.333, "perpendicular", 60e-6, 82.5),
    (1 / 1.333, 1.333, "parallel", 206e-6, 81.5),
    (1.333, 1.0, "perpendicular", 105e-6, 82.5),
    (1.333, 1.0, "perpendicular", 105e-6, 81.5),
    (1.333, 1.0, "parallel", 211e-6, 140.5),
])
def test_emitter_table_matches_glare_points_next_to_a_ray_edge(m, n_medium, pol, d, deg):
    """Next to the critical angle (82.79 deg), grazing refraction and the rainbow the Debye-to-GO
    correction grows by orders of magnitude within a degree; the cached table must still give
    the amplitudes of the direct evaluation (the 1 deg grid alone was off 12x at 82.5 deg)."""
    from types import SimpleNamespace

    system = SimpleNamespace(wavelength=532e-9, n_medium=n_medium, relative_index=m,
                             scattering_angle=1.0, polarisation=pol)
    theta = math.radians(deg)
    gp = glare_points(system, d, theta)
    w, amp, valid = emitter_table(system, [d, d], [theta, theta])
    table = dict(zip(np.round(w[0][valid[0]], 9), amp[0][valid[0]]))
    strong = np.abs(gp.amplitude) > 1e-3 * np.abs(gp.amplitude).max()
    for wi, ai in zip(gp.w[strong], gp.amplitude[strong]):
        assert abs(table[round(float(wi), 9)] - ai) <= 0.03 * abs(ai)


@pytest.mark.parametrize("system", [presets.bubble_tank(), presets.single_lens(), presets.single_lens(
    scattering_angle=math.radians(60.0)), _odd(focal_length=(0.05, 0.0512345678901), polarisation="parallel",
                                              scattering_angle=0.1234567890123)])
def test_system_files_round_trip_exactly(system, tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(dumps_system(system))
    back = load_system(path)
    assert back == system and back.focal_depth == system.focal_depth


def test_dense_frame_truth_density_and_seed():
    s = _odd(scattering_angle=math.radians(40.0))
    shape = (120, 131)
    kw = dict(density=0.05, shape=shape, z_range=(2e-3, 6e-3), d_range=(30e-6, 60e-6), noise_var=0.0)
    img, truth = dense_frame(s, seed=3, **kw)
    again, truth2 = dense_frame(s, seed=3, **kw)
    assert np.array_equal(img, again) and np.array_equal(truth.x, truth2.x)
    assert source_density(s, truth, shape) >= 0.05
    col, row = s.to_pixels(truth.x, truth.y, truth.z, shape)
    r = 0.5 * s.d_pi(truth.z) / PITCH
    assert np.all((col - r >= 1 - 1e-9) & (col + r <= shape[1] - 2 + 1e-9))
    assert np.all((row - r >= 1 - 1e-9) & (row + r <= shape[0] - 2 + 1e-9))


@pytest.mark.parametrize("angle_deg", [None, 60.0])
@pytest.mark.parametrize("d", [60e-6, 150e-6])
@pytest.mark.parametrize("x_p", [0.0, 0.5e-3, -1e-3, 3e-3])
def test_aperture_field_of_an_off_axis_particle_is_lorenz_mie(angle_deg, d, x_p):
    """The emitters' field across the aperture against Lorenz-Mie's far field, an independent
    reference: ``S(theta(x_a)) exp(i k (x_a - x_p)^2 / (2 B_1))``, with ``theta(x_a)`` the scattering
    angle of the direction from the particle to the aperture point ``x_a`` (the particle seen
    from the lens centre at ``x_p - x_a``) and the centre's paraxial spherical wave. On the axis the
    glare-point model correlated 0.98 with it; 1 mm off the axis only 0.37-0.88 before the
    line-of-sight phase (the glare points' plane tilted with the chief ray)."""
    import ipicl
    from ipicl.scattering import mie_S1S2

    system = presets.bubble_tank() if angle_deg is None else presets.single_lens(
        scattering_angle=math.radians(angle_deg))
    k = 2 * math.pi / system.wavelength
    x_a = np.linspace(-1.0, 1.0, 801) * system.aperture_diameter / 2
    z = 5e-3
    b1 = float(system.b1(z))
    em = ipicl.Particles(x_p, 0.0, z, d).emitters(system)
    model = sum(a * np.exp(1j * k * (x_a - x_j) ** 2 / (2 * b1)) for a, x_j in zip(em.amplitude, em.x))
    s1, s2 = mie_S1S2(system.relative_index, math.pi * d * system.n_medium / system.wavelength,
                      system.scattering_angle_at(x_p - x_a, z))
    mie = (s1 if system.polarisation == "perpendicular" else s2) * np.exp(1j * k * (x_a - x_p) ** 2 / (2 * b1))
    corr = abs(np.vdot(mie, model)) / (np.linalg.norm(mie) * np.linalg.norm(model))
    assert corr > 0.97
