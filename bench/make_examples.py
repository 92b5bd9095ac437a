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


def system_files():
    """The presets as TOML files, and an assumed system for the fj_ipi frames."""
    import math

    from ipicl.systemfile import save_system

    systems = OUT / "systems"
    systems.mkdir(exist_ok=True)
    save_system(presets.bubble_tank(), systems / "bubble_tank.toml",
                "ipicl preset bubble_tank: the paper's bubble experiment, made self-consistent (docs/optics.md)")
    save_system(presets.single_lens(), systems / "single_lens.toml",
                "ipicl preset single_lens: the paper's single-lens validation case (section 3.3)\n"
                "At 90 deg a water droplet in air shows one glare point (reflection; refraction reaches\n"
                "at most 83 deg): no fringes, fits get the status no_fringes. For droplet sizing use a\n"
                "forward angle, e.g. scattering_angle_deg = 60 (bench/results/angles.md).")
    fj = presets.single_lens(
        focal_length=0.105, aperture_diameter=0.0375, sensor_distance=0.127, pixel_pitch=5.3e-6,
        sensor_shape=(1024, 1280), scattering_angle=math.radians(60.0), relative_index=1.333, n_medium=1.0)
    save_system(fj, systems / "fj_ipi.toml",
                "Optical system for the fj_ipi frames (../shared/data/fj_ipi): water droplets in air at 60 deg,\n"
                "105 mm lens, 1280 x 1024 sensor (published).\n"
                "ASSUMED (not published with the frames): wavelength 532 nm, pixel pitch 5.3 um, perpendicular\n"
                "polarisation.\n"
                "CHOSEN TO MATCH THE FRAMES (not published either): sensor 127 mm behind the lens (object at\n"
                "about 606 mm, magnification 0.21) and f/2.8. The recorded PIs are full, sharp-edged discs: the\n"
                "two glare points' discs almost coincide, which needs a small magnification over a wide aperture\n"
                "(their offset on the sensor over the PI diameter grows as magnification / aperture angle). The\n"
                "earlier guess (sensor at 200 mm, f/8) rendered lens-shaped overlaps with ringing rims.\n"
                "The camera is also rolled by about 7 deg against the scattering plane (the fringes are tilted):\n"
                "fit with `ipicl fit --roll auto` (bench/results/real_frames.md).")

if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    demo_tracers()
    system_files()
