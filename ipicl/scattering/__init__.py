"""Scattering by spheres: glare-point geometry (geometric optics), Lorenz-Mie and Debye series."""

from .mie import mie_coefficients, mie_efficiencies, mie_S1S2, wiscombe_terms
from .debye import debye_coefficients, debye_S1S2, debye_tail_S1S2
from .geometric import fringe_separation, go_amplitudes, ray_families, trace_rays
from .glare import GlarePoints, clear_cache, emitter_table, glare_points

__all__ = [
    "mie_coefficients",
    "mie_efficiencies",
    "mie_S1S2",
    "wiscombe_terms",
    "debye_coefficients",
    "debye_S1S2",
    "debye_tail_S1S2",
    "fringe_separation",
    "go_amplitudes",
    "ray_families",
    "trace_rays",
    "GlarePoints",
    "glare_points",
    "emitter_table",
    "clear_cache",
]
