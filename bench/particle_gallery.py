"""Gallery of rendered particle images (PIs), like fig. 10 of the paper.

For bubbles (``presets.bubble_tank()``, m = 1/1.333 at 99 deg) and droplets
(``presets.single_lens(scattering_angle=60 deg)``, m = 1.333 in air) it renders one particle for
every diameter d and depth z of a grid, with interference (``mode="intensity"``, what the camera
records) and without (``mode="incoherent_intensity"``: the glare points' discs added, paper
eq. 27), and writes ``docs/img/particles_bubbles.png`` and ``docs/img/particles_droplets.png``.
Panels whose fringes exceed the sensor's Nyquist frequency (``ipicl.optics.aliasing_limit``) are
marked "aliased"; grey levels are the modulus sqrt(I) (the paper's |G|); near-focus panels show the small PI with its Fresnel ripple; the dashed circles
are the geometric discs of diameter d_PI(z) centred on the glare points' images.

Usage::

    python bench/particle_gallery.py [--out docs/img] [--backend numpy|opencl]
"""

import argparse
import math
from pathlib import Path

import numpy as np

import ipicl
from ipicl import presets
from ipicl.optics import aliasing_limit
from ipicl.scattering import fringe_separation, glare_points

DIAMETERS = (20e-6, 50e-6, 120e-6, 300e-6)
DEPTHS = (1e-3, 2e-3, 4e-3, 8e-3)
MEDIA = {
    "bubbles": (lambda: presets.bubble_tank(), "air bubbles in water, m = 1/1.333, theta = 99 deg, f/4"),
    "droplets": (lambda: presets.single_lens(scattering_angle=math.radians(60.0)),
                 "water droplets in air, m = 1.333, theta = 60 deg, f/4"),
}


def render_panel(system, d, z, mode, n, backend):
    """n x n window of the sensor centred on one particle on the optical axis."""
    col, row = system.to_pixels(0.0, 0.0, z)
    r0 = int(round(float(row))) - n // 2
    c0 = int(round(float(col))) - n // 2
    img = ipicl.render(system, ipicl.Particles(0.0, 0.0, z, d), mode=mode, window=(r0, c0, n, n),
                       backend=backend, precision="double" if backend != "numpy" else "single")
    theta = float(system.scattering_angle_at(0.0, z))
    gp = glare_points(system, d, theta)
    centres = []
    for w in gp.w:
        c, r = system.to_pixels(-w * d / 2, 0.0, z)
        centres.append((float(c) - c0, float(r) - r0))
    return img, centres


def gallery(name, out_dir, backend):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    make, label = MEDIA[name]
    system = make()
    dw = fringe_separation(system.relative_index, system.scattering_angle)
    nz = len(DEPTHS)
    fig, axes = plt.subplots(len(DIAMETERS), 2 * nz, figsize=(2.0 * nz * 2, 2.05 * len(DIAMETERS) + 0.6))
    for i, d in enumerate(DIAMETERS):
        for j, z in enumerate(DEPTHS):
            r_px = 0.5 * system.d_pi(z) / system.pixel_pitch
            offset = 0.5 * d * dw * system.sensor_distance / float(system.b1(z)) / system.pixel_pitch
            n = int(2 * r_px + offset + 16) | 1
            f_px = 0.5 * d * dw / (system.wavelength * abs(float(system.b_tot(z)))) * system.pixel_pitch
            aliased = d > aliasing_limit(system, z=z)
            for k, mode in enumerate(("intensity", "incoherent_intensity")):
                img, centres = render_panel(system, d, z, mode, n, backend)
                ax = axes[i, 2 * j + k]
                amp = np.sqrt(img)  # shown as |G| (paper eq. 24), so the weaker glare point's disc shows
                ax.imshow(amp, cmap="gray", interpolation="nearest", vmin=0, vmax=amp.max() or 1)
                ax.set_xticks([])
                ax.set_yticks([])
                if k == 1:
                    for c, r in centres:
                        ax.add_patch(Circle((c, r), r_px, fill=False, ls="--", lw=0.6, color="tab:cyan"))
                title = (f"{f_px:.2f} cyc/px" if k == 0 else "no interference")
                ax.set_title(title, fontsize=7, color="red" if (aliased and k == 0) else "black")
                if aliased and k == 0:
                    for spine in ax.spines.values():
                        spine.set_edgecolor("red")
                        spine.set_linewidth(2)
                    ax.text(0.03, 0.04, "aliased", color="red", fontsize=7, transform=ax.transAxes,
                            bbox=dict(facecolor="white", alpha=0.7, lw=0, pad=1))
                if i == len(DIAMETERS) - 1:
                    ax.set_xlabel(f"z = {z * 1e3:g} mm, {n} px" if k == 0 else f"d_PI = {2 * r_px:.0f} px",
                                  fontsize=7)
            if j == 0:
                axes[i, 0].set_ylabel(f"d = {d * 1e6:g} um", fontsize=9)
    fig.suptitle(f"ipicl particle images: {label}; left of each pair with interference (fringe frequency "
                 "from eq. 1), right without (dashed: discs of d_PI at the glare points)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    out = Path(out_dir) / f"particles_{name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=72)
    plt.close(fig)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "img"))
    parser.add_argument("--backend", default="numpy", choices=("numpy", "opencl"))
    args = parser.parse_args(argv)
    for name in MEDIA:
        out = gallery(name, args.out, args.backend)
        print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB)")


if __name__ == "__main__":
    main()
