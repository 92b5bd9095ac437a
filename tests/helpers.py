"""Test helpers: the accuracy tolerances of every float32/float64 comparison, kept in one place."""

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
