"""Optical systems of published experiments, made self-consistent.

See ``docs/optics.md`` for the reasoning behind each number.
"""

import math

from .optics import Layer, OpticalSystem

__all__ = ["bubble_tank", "single_lens"]

# the paper's camera and laser, shared by both set-ups: 532 nm, 105 mm lens at f/4, 6.45 um pixels
_PAPER_CAMERA = dict(wavelength=532e-9, focal_length=0.105, aperture_diameter=0.105 / 4, pixel_pitch=6.45e-6)


def bubble_tank(**overrides):
    """The bubble experiment of the paper (Sax et al.), self-consistent.

    lambda = 532 nm, f = 105 mm at f/4, sensor 211.8 mm behind the lens (PCO Pixelfly,
    6.45 um pixels, 1392 x 1040), 117.1 mm of air and a 4 mm glass wall (n = 1.5) in front of a
    water tank (n = 1.333); the focal plane lies about 117.9 mm inside the water, which is what
    makes z = 0 in focus (the paper's 208.3 mm is the reduced distance 1 / (1/f - 1/211.8 mm)).
    Scattering angle 99 deg, air bubbles in water (m = 1 / 1.333).

    Parameters
    ----------
    **overrides
        Any :class:`~ipicl.optics.OpticalSystem` field to replace.

    Returns
    -------
    OpticalSystem

    Examples
    --------
    >>> from ipicl import presets
    >>> s = presets.bubble_tank()
    >>> round(s.focal_depth * 1e3, 1)
    117.9
    """
    params = dict(
        _PAPER_CAMERA,
        sensor_distance=0.2118,
        sensor_shape=(1040, 1392),
        n_medium=1.333,
        layers=(Layer(0.004, 1.5, "glass"), Layer(0.1171, 1.0, "air")),
        scattering_angle=math.radians(99.0),
        relative_index=1.0 / 1.333,
        polarisation="perpendicular",
    )
    params.update(overrides)
    return OpticalSystem(**params)


def single_lens(**overrides):
    """The single-lens validation case of the paper (section 3.3): f = 105 mm, f/4, sensor at 200 mm, air.

    The focal plane is then 221.05 mm in front of the lens. Droplets in air (m = 1.333) at 90 deg,
    where a water droplet shows one glare point (reflection; refraction reaches at most 83 deg):
    its PI has no fringes and a fit reports ``no_fringes``. For droplet sizing pass a forward
    angle, e.g. ``single_lens(scattering_angle=math.radians(60))``.

    Returns
    -------
    OpticalSystem

    Examples
    --------
    >>> from ipicl import presets
    >>> round(presets.single_lens().focal_depth * 1e3, 2)
    221.05
    """
    params = dict(
        _PAPER_CAMERA,
        sensor_distance=0.200,
        sensor_shape=(1024, 1280),
        n_medium=1.0,
        layers=(),
        scattering_angle=math.radians(90.0),
        relative_index=1.333,
    )
    params.update(overrides)
    return OpticalSystem(**params)
