"""Debye series: oracles of numerics.md B.6, sum rule, bubble total-reflection branch (B.4)."""

import numpy as np
import pytest

from ipicl.scattering import debye_coefficients, debye_S1S2, debye_tail_S1S2, mie_coefficients, mie_S1S2
from ipicl.scattering.geometric import go_amplitudes, trace_rays
from ipicl.scattering.mie import amplitude_sums

# numerics.md B.6, "Computed here" tables (B&H convention; 7 significant digits), checked there
# against mpmath and miepython.  The bubble tables are labelled m = 0.750188 there; they are
# m = 1/1.333 = 0.7501875... (the rounded label shifts the phase 2 x dm ~ 1e-3 rad at x = 1000).
B6_TABLES = """
## m=1.333, x=100.0,
p=0 0 +5.231679e+03 +2.475118e+02i +5.231679e+03 +2.475118e+02i 
p=0 30 +2.997213e+01 +7.982625e+00i +1.795737e+01 +6.847705e+00i 
p=0 45 +1.920695e+01 +1.014146e+01i +7.188762e+00 +4.252766e+00i 
p=0 60 -8.891014e+00 +1.450981e+01i -1.849531e+00 +2.664843e+00i 
p=0 90 -5.703872e-01 -1.150301e+01i +2.007921e-01 +2.637877e+00i 
p=0 120 -3.597047e+00 -8.025595e+00i +2.254856e+00 +4.976508e+00i 
p=0 180 -6.215110e+00 +3.508102e+00i +6.215110e+00 -3.508102e+00i 
p=1 0 +1.171602e+02 -1.572556e+02i +1.171602e+02 -1.572556e+02i 
p=1 30 -9.711945e+01 -3.141248e+01i -1.041849e+02 -3.314542e+01i 
p=1 45 +4.888179e+01 +3.100415e+01i +5.759449e+01 +3.533336e+01i 
p=1 60 +2.797402e+01 +9.738357e+00i +3.716028e+01 +1.148425e+01i 
p=1 90 -4.912527e+00 +6.380343e-01i -8.589714e+00 +2.061573e+00i 
p=1 120 +3.600300e-01 +3.194945e-01i +1.062058e+00 +6.308421e-01i 
p=1 180 +2.500854e-02 -8.078741e-02i -2.500854e-02 +8.078741e-02i 
p=2 0 +5.269477e-05 -2.304788e-05i +5.269477e-05 -2.304788e-05i 
p=2 30 -5.894324e-06 -5.410428e-07i -5.691599e-05 +6.273094e-05i 
p=2 45 +1.077163e-05 +1.686922e-05i +2.536506e-04 +4.423048e-05i 
p=2 60 +2.682025e-05 -7.064613e-05i -3.142888e-04 -7.690029e-04i 
p=2 90 +9.402928e-04 +7.936773e-04i +9.264228e-03 +6.465276e-04i 
p=2 120 +1.635571e-01 +3.131226e-02i +1.382707e-02 -6.295139e-02i 
p=2 180 -2.805356e+01 -1.227916e+01i +2.805356e+01 +1.227916e+01i 
Mie 0 +5.299920e+03 +5.749135e+01i +5.299920e+03 +5.749135e+01i 
Mie 30 -6.267244e+01 -1.049490e+01i -8.001849e+01 -2.476189e+01i 
Mie 45 +6.937256e+01 +4.185249e+01i +6.537551e+01 +4.087410e+01i 
Mie 60 +1.691543e+01 +1.719800e+01i +3.132933e+01 +1.158021e+01i 
Mie 90 -5.815426e+00 -1.009855e+01i -6.581157e+00 +3.429148e+00i 
Mie 120 -9.727836e+00 +5.901215e+00i +6.918640e-01 +1.141525e+01i 
Mie 180 -2.477600e+01 -2.059767e+00i +2.477600e+01 +2.059767e+00i 
## m=1/1.333, x=100.0,
p=0 0 +5.346257e+03 +4.081488e+02i +5.346257e+03 +4.081488e+02i 
p=0 30 +4.512632e+01 -2.861945e+01i +5.250502e+01 -1.168257e+01i 
p=0 45 +3.778076e+01 -3.344148e+01i +4.856701e+01 -1.223532e+01i 
p=0 60 +4.434683e+01 +2.062177e+01i +2.551851e+01 +4.063812e+01i 
p=0 90 -1.716707e+00 +3.451236e+01i -8.591677e+00 +2.667680e+01i 
p=0 120 +4.355761e+00 +9.107016e+00i -1.185190e+00 -4.812668e+00i 
p=0 180 +6.208651e+00 -3.425959e+00i -6.208651e+00 +3.425959e+00i 
p=1 0 +4.131857e+01 -1.412089e+02i +4.131857e+01 -1.412089e+02i 
p=1 30 +7.602844e+01 +9.974968e+00i +8.133008e+01 +1.118929e+01i 
p=1 45 -2.847658e+01 +3.324034e+01i -3.390421e+01 +3.809557e+01i 
p=1 60 -1.707701e+01 +1.532030e+01i -2.313758e+01 +1.904216e+01i 
p=1 90 +4.358643e+00 +1.001453e+00i +7.368228e+00 +2.662187e+00i 
p=1 120 -5.755421e-01 -5.163940e-02i -1.370558e+00 -4.260166e-01i 
p=1 180 +1.484900e-01 +7.127262e-02i -1.484900e-01 -7.127262e-02i 
p=2 0 -1.043337e+02 -8.913103e+01i -1.043337e+02 -8.913103e+01i 
p=2 30 +1.352165e+01 -1.107278e+01i +2.699414e+00 -1.030457e+01i 
p=2 45 -1.361273e+01 -1.177703e+01i -4.929214e+00 -7.579265e+00i 
p=2 60 -2.055343e-02 -2.595170e+00i -9.670575e+00 +1.435978e+00i 
p=2 90 +8.108262e+00 +6.309145e-01i +1.018100e+00 -4.425791e-01i 
p=2 120 +3.402872e+00 +3.238872e+00i -3.902217e+00 -1.973807e+00i 
p=2 180 -1.617166e+00 -3.864873e+00i +1.617166e+00 +3.864873e+00i 
Mie 0 +5.069083e+03 +2.128297e+02i +5.069083e+03 +2.128297e+02i 
Mie 30 +1.266938e+02 +5.335380e+01i +1.319286e+02 +4.234542e+01i 
Mie 45 -3.738098e+01 +6.949598e+01i -1.140548e+01 +7.814402e+01i 
Mie 60 -5.047970e+01 -4.070464e+01i -7.955545e+01 -9.085057e+00i 
Mie 90 +9.470918e+00 +2.644366e+01i +1.535421e-01 +9.028572e+00i 
Mie 120 +8.565010e+00 +1.295534e+01i -3.942861e+00 -5.770001e+00i 
Mie 180 +6.284587e+00 -1.778301e+00i -6.284587e+00 +1.778301e+00i 
## m=1.333, x=1000.0,
p=0 0 +5.049715e+05 +7.078534e+03i +5.049715e+05 +7.078534e+03i 
p=0 30 +1.916410e+02 -2.058501e+02i +1.143275e+02 -1.218421e+02i 
p=0 45 -1.997298e+02 +8.027526e+01i -7.961993e+01 +3.154597e+01i 
p=0 60 +1.400410e+02 +9.570464e+01i +2.698621e+01 +1.872405e+01i 
p=0 90 +5.486089e+01 +1.011813e+02i -1.269377e+01 -2.325554e+01i 
p=0 120 -7.555556e+01 -4.499856e+01i +4.695020e+01 +2.793590e+01i 
p=0 180 +6.636133e+01 -2.625779e+01i -6.636133e+01 +2.625779e+01i 
p=1 0 +3.189179e+01 +1.960468e+03i +3.189179e+01 +1.960468e+03i 
p=1 30 +2.069362e+02 +9.973629e+02i +2.223255e+02 +1.068852e+03i 
p=1 45 -5.168660e+02 -2.385285e+02i -6.059892e+02 -2.783951e+02i 
p=1 60 +2.596345e+02 +4.696269e+01i +3.462845e+02 +6.070318e+01i 
p=1 90 +6.890690e+00 +4.832751e+00i +1.359591e+01 +8.862227e+00i 
p=1 120 +7.496861e-03 +1.277494e-02i +2.486428e-02 +3.669877e-02i 
p=1 180 +1.365599e-05 -3.010685e-06i -1.365545e-05 +3.010218e-06i 
p=2 0 -3.366949e-05 -1.462919e-05i -3.366959e-05 -1.462938e-05i 
p=2 30 -2.842451e-07 -2.873772e-07i -5.812531e-07 +5.431191e-08i 
p=2 45 +1.441591e-07 +5.259470e-08i +1.924826e-07 -1.120549e-07i 
p=2 60 -3.922085e-08 +1.434165e-07i +1.207081e-07 +1.739896e-07i 
p=2 90 +1.368090e-07 +5.571782e-07i +7.229640e-07 +3.390483e-07i 
p=2 120 -2.918534e-06 +5.360447e-07i -2.221857e-05 -4.978151e-07i 
p=2 180 -1.247833e+01 -8.536953e+01i +1.247833e+01 +8.536953e+01i 
Mie 0 +5.057029e+05 +8.720421e+03i +5.057029e+05 +8.720421e+03i 
Mie 30 +3.113719e+02 +8.573715e+02i +3.170278e+02 +9.738052e+02i 
Mie 45 -6.490282e+02 -2.165756e+02i -6.623655e+02 -3.100516e+02i 
Mie 60 +4.575648e+02 +1.156743e+02i +3.580493e+02 +5.796409e+01i 
Mie 90 +7.646852e+00 +1.367873e+02i +4.040908e+00 -1.273194e+01i 
Mie 120 -8.444631e+00 -9.463460e+01i +1.129428e+02 +3.893491e+01i 
Mie 180 +9.334923e+02 +4.702253e+01i -9.334923e+02 -4.702253e+01i 
## m=1/1.333, x=1000.0,
p=0 0 +5.061462e+05 +8.660315e+03i +5.061462e+05 +8.660315e+03i 
p=0 30 -2.596028e+01 -5.007301e+02i +1.397943e+02 -4.814362e+02i 
p=0 45 +2.169598e+01 +4.989428e+02i -2.085522e+02 +4.533990e+02i 
p=0 60 +2.202888e+02 -4.472113e+02i +4.238230e+02 -2.601553e+02i 
p=0 90 -1.128756e+02 -1.846769e+02i -5.413028e+01 -5.340667e+01i 
p=0 120 +9.252570e+01 +5.497916e+01i -2.940325e+01 -1.764386e+01i 
p=0 180 -6.636134e+01 +2.625781e+01i +6.636134e+01 -2.625781e+01i 
p=1 0 +1.666042e+02 +1.461449e+03i +1.666042e+02 +1.461449e+03i 
p=1 30 -7.640585e+02 +1.237764e+01i -8.189134e+02 +1.272144e+01i 
p=1 45 +4.226397e+02 -6.187716e+01i +4.952651e+02 -7.135388e+01i 
p=1 60 -1.381464e+02 +1.429888e+02i -1.853381e+02 +1.891480e+02i 
p=1 90 +8.159335e+00 +5.160770e-01i +1.559915e+01 +1.607430e+00i 
p=1 120 +1.486007e-02 -2.557059e-02i +4.959745e-02 -7.219157e-02i 
p=1 180 +1.066943e-05 +3.447277e-06i -1.066894e-05 -3.446893e-06i 
p=2 0 -4.177047e+03 -3.755271e+01i -4.177047e+03 -3.755271e+01i 
p=2 30 -2.161914e+02 +5.141797e+01i -9.414039e+01 +3.573510e+01i 
p=2 45 +1.199376e+02 -1.126151e+02i +4.245860e+01 -5.772112e+01i 
p=2 60 -4.877251e+01 -5.884093e+01i +4.710778e+01 -4.597934e+01i 
p=2 90 -5.204438e+01 +1.264119e+01i +3.756399e+01 -9.054557e+00i 
p=2 120 -1.796755e+01 +4.502568e+01i +1.371100e+01 -3.445755e+01i 
p=2 180 +4.146940e+01 +6.429325e+00i -4.146940e+01 -6.429325e+00i 
Mie 0 +4.982221e+05 +1.194988e+04i +4.982221e+05 +1.194988e+04i 
Mie 30 -4.566348e+02 +1.004692e+02i -4.379358e+02 -9.358408e+01i 
Mie 45 +2.318627e+02 -5.286682e+02i +6.032917e+01 -2.970373e+02i 
Mie 60 -5.512064e+02 +5.139669e+02i -2.195942e+02 +6.888625e+02i 
Mie 90 -1.946298e+02 -1.740514e+02i -3.492198e+01 -1.021776e+02i 
Mie 120 +4.702449e+01 +1.005964e+02i -1.470139e+01 -5.462557e+01i 
Mie 180 +3.784111e+02 -2.421853e+02i -3.784111e+02 +2.421853e+02i
"""


def _parse_tables():
    cases = []
    for block in B6_TABLES.strip().split("## ")[1:]:
        lines = block.strip().splitlines()
        head = lines[0].replace(",", " ").split()
        m = eval(head[0].split("=")[1], {})
        x = float(head[1].split("=")[1])
        rows = []
        for line in lines[1:]:
            t = line.split()
            s1 = complex(float(t[2]), float(t[3][:-1]))
            s2 = complex(float(t[4]), float(t[5][:-1]))
            rows.append((t[0], float(t[1]), s1, s2))
        cases.append((m, x, rows))
    return cases


CASES = _parse_tables()


@pytest.mark.parametrize("m, x, rows", CASES, ids=[f"m={c[0]:.4f}-x={c[1]:g}" for c in CASES])
def test_debye_orders_match_numerics_tables(m, x, rows):
    theta = np.radians(sorted({r[1] for r in rows}))
    s1_p, s2_p = debye_S1S2(m, x, theta, [0, 1, 2], reflection="raw")
    s1_m, s2_m = mie_S1S2(m, x, theta)
    for label, deg, ref1, ref2 in rows:
        j = int(np.argmin(np.abs(theta - np.radians(deg))))
        if label == "Mie":
            got1, got2, scale = s1_m[j], s2_m[j], np.abs(s1_m).max()
        else:
            p = int(label[2:])
            got1, got2, scale = s1_p[p, j], s2_p[p, j], np.abs(s1_p[p]).max()
        # 7 printed digits: 1e-6 of the value, plus 1e-7 of the order's largest amplitude for
        # values that are themselves rounding-level small (p = 2 of droplets at forward angles).
        for got, ref in ((got1, ref1), (got2, ref2)):
            assert abs(got - ref) <= 1e-6 * abs(ref) + 1e-7 * scale, (label, deg, got, ref)


@pytest.mark.parametrize("m", [1.333, 1.5, 0.75, 1 / 1.333])
@pytest.mark.parametrize("x", [100.0, 1000.0, 2500.0])
def test_sum_of_orders_and_tail_is_mie_coefficients(m, x):
    a_m, b_m = mie_coefficients(m, x)
    a, b, a_t, b_t = debye_coefficients(m, x, 2, reflection="raw")
    n = np.arange(1, a_m.size + 1)
    # The raw series converges for n < m x (all n for droplets); numerics.md B.3 item 6.
    conv = n < m * x
    assert np.max(np.abs(a.sum(0) + a_t - a_m)[conv]) < 2e-9
    assert np.max(np.abs(b.sum(0) + b_t - b_m)[conv]) < 2e-9
    a, b, a_t, b_t = debye_coefficients(m, x, 2, reflection="physical")
    assert np.max(np.abs(a.sum(0) + a_t - a_m)) < 2e-9
    assert np.max(np.abs(b.sum(0) + b_t - b_m)) < 2e-9


@pytest.mark.parametrize("m, x", [(1.333, 1500.0), (1 / 1.333, 1500.0), (1.5, 300.0)])
def test_sum_of_order_amplitudes_and_tail_is_mie(m, x):
    theta = np.radians([0.0, 10.0, 33.0, 60.0, 85.0, 120.0, 150.0, 180.0])
    s1_p, s2_p = debye_S1S2(m, x, theta, [0, 1, 2, 3])
    t1, t2 = debye_tail_S1S2(m, x, theta, 3)
    s1, s2 = mie_S1S2(m, x, theta)
    scale = np.abs(s1).max()
    assert np.max(np.abs(s1_p.sum(0) + t1 - s1)) < 1e-9 * scale
    assert np.max(np.abs(s2_p.sum(0) + t2 - s2)) < 1e-9 * scale


def test_bubble_debye_terms_stay_finite_at_x_10000():
    a, b, a_t, b_t = debye_coefficients(0.75, 10000.0, 3, reflection="raw")
    for arr in (a, b, a_t, b_t):
        assert np.all(np.isfinite(arr))
    # Transmission through an evanescent region underflows to zero instead of overflowing.
    n = np.arange(1, a.shape[1] + 1)
    assert np.all(np.abs(a[1, n > 0.75 * 10000.0 + 200]) < 1e-25)


def _windowed(m, x, theta, coef_a, coef_b, centre, half_width):
    n = np.arange(1, coef_a.size + 1)
    win = np.where(np.abs(n - centre) < half_width, np.cos(0.5 * np.pi * (n - centre) / half_width) ** 2, 0.0)
    return amplitude_sums(coef_a * win, coef_b * win, theta)


@pytest.mark.parametrize("deg", [30.0, 45.0, 60.0])
def test_bubble_reflection_below_critical_angle_is_physical_tir(deg):
    # numerics.md B.4: for m < 1 and theta < 82.79 deg the reflected ray is totally reflected;
    # the physical p = 0 term must agree with GO on the physical TIR branch, raw Debye must not.
    m, x = 1 / 1.333, 5000.0
    theta = np.radians([deg])
    rays = trace_rays(m, theta, (0,))
    centre = x * rays.w[0, 0] - 0.5
    for pol, col in (("perpendicular", 0), ("parallel", 1)):
        s_go = go_amplitudes(m, x, rays, pol)[0, 0]
        got = {}
        for mode in ("physical", "raw"):
            a, b, _, _ = debye_coefficients(m, x, 0, reflection=mode)
            got[mode] = _windowed(m, x, theta, a[0], b[0], centre, 150.0)[col][0]
        ratio = got["physical"] / s_go
        assert abs(abs(ratio) - 1.0) < 0.03
        assert abs(np.angle(ratio)) < np.radians(10.0)
        assert abs(np.angle(got["raw"] / s_go)) > np.radians(30.0)


def test_raw_and_physical_agree_for_droplets():
    theta = np.radians([20.0, 50.0])
    raw = debye_S1S2(1.333, 300.0, theta, [0, 1], reflection="raw")
    phys = debye_S1S2(1.333, 300.0, theta, [0, 1], reflection="physical")
    assert np.array_equal(raw[0], phys[0]) and np.array_equal(raw[1], phys[1])


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="reflection"):
        debye_coefficients(1.333, 10.0, 2, reflection="other")
    with pytest.raises(ValueError, match="p_max"):
        debye_coefficients(1.333, 10.0, -1)
    with pytest.raises(ValueError, match="m must be"):
        debye_S1S2(1.0, 10.0, 0.5, 0)
    with pytest.raises(ValueError, match="theta"):
        debye_S1S2(1.333, 10.0, 4.0, 0)
