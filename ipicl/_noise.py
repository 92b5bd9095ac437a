"""Pixel noise of a frame: the robust estimates that detection and the frame fit share."""

import math

import numpy as np


def quantisation_step(img):
    """Smallest grey-level step the frame (M, N) can represent (0 for continuous-valued frames)."""
    values = np.unique(img[::3, ::3])
    if values.size < 2:
        return 0.0
    return float(np.median(np.diff(values)[:64]))


def difference_noise(img, pairs=None):
    """Robust (MAD) standard deviation of the pixel noise of a frame (M, N), from the differences
    of horizontally neighbouring pixels: over every pair, or over the pairs where the boolean
    ``pairs`` (M, N - 1) is set. Differences remove a slowly varying background, the MAD the odd
    bright structure."""
    d = np.diff(img, axis=1)
    d = d.ravel() if pairs is None else d[pairs]
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))
