"""Parameter sweeps over an optical system: where fringe aliasing limits sizing (paper fig. 12).

Each point renders one noise-free particle, sizes it with FFT+BB (box at the ground truth, so z is
exact) and with the inverse problem (box at the ground truth, tight bounds: the position is given,
as in the paper), and records both diameter errors next to the aliasing limit.
"""

import numpy as np

from .baseline import fft_bb
from .box import Box
from .fit import fit_particle
from .optics import aliasing_limit
from .render import render
from .scene import Particles

__all__ = ["aliasing_sweep"]


def _one(system, z, d, shape, fit_settings):
    col, row = system.to_pixels(0.0, 0.0, z, shape)
    box = Box(float(col), float(row), system.d_pi(z) / system.pixel_pitch)
    img = render(system, Particles(0.0, 0.0, z, d), shape, backend="numpy")
    try:
        d_fft = fft_bb(img, system, box).d
    except ValueError:
        d_fft = float("nan")
    fit = fit_particle(img, system, box, box_uncertainty_px=0.25, **fit_settings)
    return d_fft, fit.d, fit.status


def aliasing_sweep(system, z_values=None, d_values=None, d_fixed=100e-6, z_fixed=7e-3, **fit_settings):
    """Diameter error of FFT+BB and of the inverse problem across the aliasing limit.

    Parameters
    ----------
    system : OpticalSystem
    z_values : array_like, optional
        Depths (m) swept at ``d_fixed``; default 14 depths from where ``d_fixed`` is deep in
        aliasing (a third of its aliasing-free depth) to 8 mm. Each, and ``z_fixed``, must give
        a PI of 4 px up to the sensor's larger side.
    d_values : array_like, optional
        Diameters (m) swept at ``z_fixed``; default 15 values over 20-300 um.
    d_fixed, z_fixed : float
        The fixed diameter and depth of the two sweeps (m).
    **fit_settings
        Passed to :func:`ipicl.fit_particle`.

    Returns
    -------
    list of dict
        One row per point: ``sweep`` ("z" or "d"), ``z``, ``d``, ``alias_d`` (largest diameter free
        of aliasing at that z), ``aliased``, ``d_fft``, ``d_invp``, ``err_fft``, ``err_invp`` (m),
        ``status``.

    Examples
    --------
    >>> from ipicl import presets
    >>> rows = aliasing_sweep(presets.bubble_tank(), z_values=[5e-3], d_values=[], polish=False, ensemble=0)
    >>> rows[0]["aliased"]
    False
    """
    if z_values is None:
        z0 = aliasing_limit(system, d=d_fixed)
        z_values = np.linspace(max(z0 / 3, 0.3e-3), 8e-3, 14)
    if d_values is None:
        d_values = np.linspace(20e-6, 300e-6, 15)
    # each point renders a frame 1.5 PI diameters wide and fits in it: PIs from a few pixels
    # to the sensor's size
    z_all = np.concatenate([np.ravel(np.asarray(z_values, float)), [float(z_fixed)]])
    d_px = system.d_pi(z_all) / system.pixel_pitch
    bad = ~((d_px >= 4) & (d_px <= max(system.sensor_shape)))
    if bad.any():
        raise ValueError(f"z_values and z_fixed must give PIs of 4 to {max(system.sensor_shape)} px (the sensor), "
                         f"got z = {float(z_all[bad][0])!r} m: {float(d_px[bad][0]):.4g} px")
    d_all = np.concatenate([np.ravel(np.asarray(d_values, float)), [float(d_fixed)]])
    if not np.all(np.isfinite(d_all) & (d_all > 0)):
        raise ValueError("d_values and d_fixed must be finite diameters > 0 (m)")
    rows = []
    for sweep, pairs in (("z", [(z, d_fixed) for z in z_values]), ("d", [(z_fixed, d) for d in d_values])):
        for z, d in pairs:
            z, d = float(z), float(d)
            d_px = system.d_pi(z) / system.pixel_pitch
            n = int(d_px * 1.5 + 40) | 1
            d_fft, d_invp, status = _one(system, z, d, (n, n), fit_settings)
            limit = aliasing_limit(system, z=z)
            rows.append(dict(sweep=sweep, z=z, d=d, alias_d=limit, aliased=bool(d > limit), d_fft=d_fft,
                             d_invp=d_invp, err_fft=d_fft - d, err_invp=d_invp - d, status=status))
    return rows
