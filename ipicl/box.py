"""Bounding boxes of particle images: what a detector hands to the inverse problem."""

from dataclasses import dataclass
import math

__all__ = ["Box"]


@dataclass(frozen=True)
class Box:
    """A detected particle image (PI): centre and diameter in pixels.

    Parameters
    ----------
    x_px : float
        Column of the PI centre (pixels, origin at the centre of the top-left pixel).
    y_px : float
        Row of the PI centre (pixels).
    d_px : float
        PI diameter (pixels), > 0.
    score : float, optional
        Detector confidence in [0, 1] (1 for boxes given by hand or read from a file).

    Examples
    --------
    >>> from ipicl import Box
    >>> Box(640.0, 512.0, 59.0)
    Box(x_px=640.0, y_px=512.0, d_px=59.0, score=1.0)
    """

    x_px: float
    y_px: float
    d_px: float
    score: float = 1.0

    def __post_init__(self):
        for name in ("x_px", "y_px", "d_px", "score"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"Box.{name} must be a real number, got {value!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"Box.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.d_px <= 0:
            raise ValueError(f"Box.d_px must be > 0 pixels, got {self.d_px!r}")
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"Box.score must be in [0, 1], got {self.score!r}")
