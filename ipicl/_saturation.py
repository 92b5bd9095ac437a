"""The camera's saturation level: one check for every function that takes it."""

import numbers

import numpy as np


def saturation_level(value):
    """``value`` as a float, the level (image units) at and above which the camera clipped a pixel.

    Raises
    ------
    ValueError
        If ``value`` is not a finite real number (a bool or a string is not).
    """
    if isinstance(value, (bool, np.bool_)) or not (isinstance(value, numbers.Real) and np.isfinite(value)):
        raise ValueError(f"saturation must be a finite number (image units: the level at which the camera clips), "
                         f"got {value!r}")
    return float(value)
