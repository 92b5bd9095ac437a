"""ipicl: particle position and size from interferometric particle images by an inverse problem."""

from . import optics, presets
from .box import Box
from . import baseline
from .optics import Layer, OpticalSystem
from .fit import fit_particle
from .frame import fit_frame
from .pipeline import fit_frames
from . import synth
from .render import render, render_each
from .scene import Emitters, Particles, Tracers

__version__ = "0.1.0"

__all__ = ["Box", "Emitters", "Layer", "OpticalSystem", "Particles", "Tracers", "baseline",
           "fit_frame", "fit_frames", "fit_particle", "optics", "synth", "presets", "render",
           "render_each", "__version__"]
