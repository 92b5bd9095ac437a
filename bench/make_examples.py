"""Write the bundled example scenes under ipicl/data/ (run once; the files are committed).

Usage: python bench/make_examples.py
"""

from pathlib import Path

import numpy as np

from ipicl import presets
from ipicl.io import write_table

OUT = Path(__file__).resolve().parents[1] / "ipicl" / "data"


def demo_tracers(n=120, shape=(1024, 1280), seed=2026):
    """A dense DPTV tracer frame: n emitters, PI diameters 15-120 px, random phases."""
    system = presets.bubble_tank()
    rng = np.random.default_rng(seed)
    z = rng.uniform(1e-3, 8.2e-3, n)
    col = rng.uniform(0, shape[1] - 1, n)
    row = rng.uniform(0, shape[0] - 1, n)
    x, y = system.from_pixels(col, row, z, shape)
    amp = rng.uniform(0.5, 1.5, n) * np.exp(2j * np.pi * rng.random(n))
    write_table(OUT / "demo_tracers.csv", {"x": x, "y": y, "z": z, "amplitude_re": amp.real,
                                           "amplitude_im": amp.imag})


if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    demo_tracers()
