"""Reduced benchmark protocols (slow): regressions in accuracy are caught here.

Run with ``python -m pytest -m slow tests/test_slow_benchmarks.py``.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


@pytest.mark.slow
def test_reduced_table1():
    import table1

    rows = table1.run(n=20, workers=1, noise_var=0.1, configs=[("InvP (+-1 px)", 1, {})])
    inv = rows["InvP (+-1 px)"]
    fft = rows["FFT+BB (+-1 px)"]
    x, y, z, d = inv["median"]
    # the paper's InvP x (2.43 um) is met; y, z and d are not yet (issue 4): these bounds are the
    # measured level of bench/results/table1.md plus margin, to catch regressions
    assert x < 2.43
    assert y < 0.8 and z < 20 and d < 1.0
    assert inv["outliers"] <= 3
    assert d < fft["median"][3]


@pytest.mark.slow
def test_reduced_table2_frame():
    import ipicl
    from ipicl import presets, synth

    system = presets.bubble_tank()
    shape = (360, 360)
    img, truth = synth.dense_frame(system, n=8, shape=shape, seed=5, noise_var=0.001)
    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    rng = np.random.default_rng(6)
    e = rng.uniform(-1, 1, (len(truth), 3))
    boxes = [ipicl.Box(c + a, r + b, system.d_pi(z) / system.pixel_pitch + g)
             for c, r, z, (a, b, g) in zip(col, row, truth.z, e)]
    res = ipicl.fit_frame(img, system, boxes)
    err_d = np.abs(res.particles.d - truth.d)
    # regression bounds: this 8-particle frame measured a median of 1.86 um (2026-12-13; the
    # 80 particles of bench/results/table2_low_noise.md: 0.375 um)
    assert np.median(err_d) < 2e-6
    assert np.sum(err_d > 10e-6) <= 2
