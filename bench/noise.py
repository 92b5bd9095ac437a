"""Paper fig. 16 protocol: how the inverse-problem result moves as noise is added.

Usage: python bench/noise.py [--particles 3] [--repeats 3]

For a few bubbles of the preset, the noise-free fit is the reference; Gaussian white noise (not
clipped) of increasing variance is added and the particle refitted from the same box. SNR as the
paper defines it: the mean intensity of the fringe maxima (local maxima of the noise-free PI above
half its maximum, image normalised to 1) over the noise variance. Reported: median |change| of
x, y, z, d per SNR level. Writes noise.md and noise.png.
"""

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

import ipicl
from ipicl import presets

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402
SNRS = (60, 30, 15, 8, 5, 3.5, 2.6)
CASES = ((3.0e-3, 60e-6), (5.0e-3, 150e-6), (6.5e-3, 250e-6), (4.0e-3, 100e-6), (7.5e-3, 40e-6))


def fringe_peak_mean(img):
    peaks = (img == ndimage.maximum_filter(img, size=3)) & (img > 0.5 * img.max())
    return float(img[peaks].mean())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    system = presets.bubble_tank()
    shape = (200, 200)
    rng = np.random.default_rng(7)
    t_start = time.perf_counter()
    changes = {snr: [] for snr in SNRS}
    for z, d in CASES[:args.particles]:
        x, y = system.from_pixels(100.2, 99.7, z, shape)
        clean = ipicl.render(system, ipicl.Particles(x, y, z, d), shape, backend="numpy")
        clean = clean / clean.max()
        col, row = system.to_pixels(x, y, z, shape)
        box = ipicl.Box(float(col) + 0.6, float(row) - 0.5, system.d_pi(z) / system.pixel_pitch + 0.7)
        ref = ipicl.fit_particle(clean, system, box)
        ref_p = np.array([ref.x, ref.y, ref.z, ref.d])
        peak = fringe_peak_mean(clean)
        for snr in SNRS:
            var = peak / snr
            for _ in range(args.repeats):
                noisy = clean + rng.normal(0.0, np.sqrt(var), shape)
                fit = ipicl.fit_particle(noisy, system, box)
                changes[snr].append(np.abs(np.array([fit.x, fit.y, fit.z, fit.d]) - ref_p))
    elapsed = time.perf_counter() - t_start
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Noise robustness (paper fig. 16 protocol), bubble preset",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('noise.py', sys.argv[1:])}`",
        f"- host: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {elapsed / 60:.1f} min",
        f"- {args.particles} bubbles x {args.repeats} noise draws per SNR; reference: the noise-free fit from the same +-1 px box",
        "",
        "| SNR | x (um) | y (um) | z (um) | d (um) |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    med = {}
    for snr in SNRS:
        m = np.median(np.array(changes[snr]), axis=0) * 1e6
        med[snr] = m
        lines.append(f"| {snr:g} | {m[0]:.3f} | {m[1]:.3f} | {m[2]:.2f} | {m[3]:.3f} |")
    lines += ["", "Median |change| against the noise-free result; paper: sub-pixel position and sub-um d down to SNR 2.6."]
    (out / "noise.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, name in enumerate(("x", "y", "z", "d")):
        ax.semilogy(SNRS, [med[s][k] + 1e-4 for s in SNRS], "o-", label=name)
    ax.set_xscale("log")
    ax.invert_xaxis()
    ax.set_xlabel("SNR")
    ax.set_ylabel("median |change| (um)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "noise.png", dpi=110)


if __name__ == "__main__":
    main()
