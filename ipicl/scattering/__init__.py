"""Scattering by spheres: glare-point geometry (geometric optics), Lorenz-Mie and Debye series."""

from .mie import mie_coefficients, mie_efficiencies, mie_S1S2, wiscombe_terms
from .debye import debye_coefficients, debye_S1S2, debye_tail_S1S2

__all__ = [
    "mie_coefficients",
    "mie_efficiencies",
    "mie_S1S2",
    "wiscombe_terms",
    "debye_coefficients",
    "debye_S1S2",
    "debye_tail_S1S2",
]
