"""Test helpers: the accuracy tolerances of every float32/float64 comparison, kept in one place,
and a runner for scripts that must start their own worker processes."""

import os
import subprocess
import sys

import numpy as np

#: relative L2 error allowed between an OpenCL path and the float64 numpy reference
RENDER_RTOL = {"double": 1e-5, "single": 1e-4}


def rel_l2(a, b):
    """||a - b|| / ||b|| (0 when both vanish)."""
    a = np.asarray(a)
    b = np.asarray(b)
    nb = np.linalg.norm(b)
    if nb == 0:
        return float(np.linalg.norm(a))
    return float(np.linalg.norm(a - b) / nb)


# ---- particle-image physics and stability tests (tests/test_particle_images.py, tests/test_stability*.py)

#: relative error allowed between the FFT-measured fringe frequency of a rendered PI and
#: (d/2)|dw| / (lambda |B_tot|) (paper eq. 1-2)
FRINGE_FREQ_RTOL = 0.01
#: fringe frequencies above this fraction of the sensor's Nyquist frequency are not measured
#: (point-sampled Fresnel ripple and the negative-frequency image bias a sub-bin FFT estimate)
FRINGE_NYQUIST_FRACTION = 0.8
#: fewest fringes across the PI for a frequency measurement
FRINGE_MIN_COUNT = 3.0
#: smallest PI (pixels) for a frequency measurement: near focus (z = 1 mm, 15 px) the PI's own
#: Fresnel ripple is sampled at a few pixels per period and moves the FFT peak by ~1 %
FRINGE_MIN_PI_PX = 24
#: intersection over union of the thresholded no-interference PI and the union of shifted discs
PI_SUPPORT_IOU = 0.95
#: relative error of a glare point's plateau ratio and of the fringe visibility vs |S_a / S_b|^2
GP_RATIO_RTOL = 0.02
#: emitter_table (interpolated C_p) vs glare_points (direct) amplitude magnitude
GP_TABLE_RTOL = 0.03
#: float32 (OpenCL single) vs float64 reference, relative L2, for scenes whose intensity is not
#: dominated by destructive interference (measured <= 2e-5, bench/results/stability.md)
SINGLE_RTOL_MEASURED = 1e-5
#: float32 absolute error bound per pixel, in units of the incoherent intensity sum_j |E_j|^2 * N
#: (what single precision can guarantee where fields of N emitters cancel)
SINGLE_ATOL_INCOHERENT = 1e-6
#: ssim vs skimage.metrics.structural_similarity
SSIM_ATOL = 1e-6


def run_script(folder, text, timeout=240):
    """Run the Python source ``text`` as ``folder/script.py`` in a fresh interpreter, in
    ``folder`` and with its temporary files there (``TMPDIR``): spawned workers re-import a
    script, which no in-process call can show. Returns the ``subprocess.CompletedProcess``."""
    script = folder / "script.py"
    script.write_text(text)
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, TMPDIR=str(folder)), cwd=folder)
