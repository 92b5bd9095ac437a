"""ipicl: particle position and size from interferometric particle images by an inverse problem."""

from .box import Box

__version__ = "0.1.0"

__all__ = ["Box", "__version__"]
