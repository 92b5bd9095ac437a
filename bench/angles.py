"""Single-particle accuracy over the scattering angle, bubbles and droplets, for one or more
checkouts of the code side by side.

Usage: python bench/angles.py [--code DIR ...] [--particles 8] [--noise-var 0.001]
[--out bench/results/angles.md]

Tables 1 and 2 use one geometry: air bubbles in water at 99 deg, two glare points. Other
set-ups put one, three or four glare points on the camera: bubbles below the critical angle
(about 83 deg), where the reflection splits; droplets in air above about 83 deg (no refraction
reaches the camera until the rainbow, 138 deg) and near the rainbow (two second-order glare
points). For each medium and angle, ``--particles`` particles drawn as in table 1 (d in [20,
300] um, z in [1, 8] mm; seeds fixed), each alone at the centre of a 200 x 200 px frame
normalised to a maximum of 1 with Gaussian noise of variance ``--noise-var``, are fitted by
``fit_particle`` from a box moved by uniform draws in +-1 px (centre and diameter). Bubbles: the
``bubble_tank`` preset; droplets: ``single_lens`` (air, m = 1.333); both with the scattering
angle replaced. Each (medium, angle) runs in a fresh process per checkout, which imports
``ipicl`` from that checkout.

Reported per checkout: the median and largest |d error|, the particles off by more than 1 um
(a fringe-phase branch or more: 0.2-0.75 um of d at these angles) and by more than 10 um (the
paper's outliers), and how many got the status ``no_fringes`` (a code without that status
reports them ``ok``), and the fringe period each checkout's polish steps by at d = 100 um; with
the glare points above the renderer's threshold at d = 100 um.
"""

import argparse
import datetime
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402

# the preset of each medium (bench/table2.py's --system names), its scattering angle replaced
PRESET = {"bubble": "bubble_tank", "droplet": "single_lens"}
ANGLES_DEG = {
    "bubble": (30, 45, 60, 70, 80, 90, 99, 110, 130, 150),
    "droplet": (20, 30, 45, 60, 70, 80, 90, 120, 138, 140, 150, 160),
}
SHAPE = (200, 200)
SEED = 20261218


def child(medium, deg, n, noise_var):
    """Fit the angle's particles with the ``ipicl`` on ``sys.path``; print the results as JSON."""
    import ipicl
    from ipicl import fit
    from ipicl.scattering import emitter_table
    from table2 import system_for

    system = system_for(f"{PRESET[medium]}@{deg:g}")
    rng = np.random.default_rng([SEED, int(round(10 * deg))])
    rows = []
    for _ in range(n):
        d, z = rng.uniform(20e-6, 300e-6), rng.uniform(1e-3, 8e-3)
        col, row = (np.array(SHAPE[::-1]) - 1) / 2 + rng.uniform(-0.5, 0.5, 2)
        x, y = system.from_pixels(col, row, z, SHAPE)
        img = ipicl.render(system, ipicl.Particles(x, y, z, d), SHAPE, backend="numpy")
        img = img / img.max() + rng.normal(0.0, math.sqrt(noise_var), SHAPE)
        e = rng.uniform(-1, 1, 3)
        box = ipicl.Box(col + e[0], row + e[1], system.d_pi(z) / system.pixel_pitch + e[2])
        r = ipicl.fit_particle(img, system, box, box_uncertainty_px=1.0)
        rows.append({"d_err": r.d - d, "status": r.status, "seconds": r.seconds})
    period = fit._fringe_period(system, 100e-6)
    glare = int(emitter_table(system, [100e-6], system.scattering_angle)[2].sum())
    print(json.dumps({"rows": rows, "period": period, "glare_points": glare,
                      "source": str(Path(ipicl.__file__).parent)}))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--code", nargs="+", default=[str(ROOT)], help="checkouts to compare (default: this one)")
    parser.add_argument("--particles", type=int, default=8)
    parser.add_argument("--noise-var", type=float, default=0.001)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "angles.md"))
    args = parser.parse_args(argv)
    t_all = time.perf_counter()
    names = [_host.checkout_label(c) for c in args.code]
    rows = []
    per_code = [[] for _ in args.code]
    for medium, angles in ANGLES_DEG.items():
        for deg in angles:
            got = [_host.run_in_checkout(c, __file__, ["--child", medium, deg, args.particles, args.noise_var])
                   for c in args.code]
            cells = []
            for k, g in enumerate(got):
                err = np.abs([r["d_err"] for r in g["rows"]]) * 1e6
                per_code[k] += [dict(r, fringes=got[0]["glare_points"] > 1) for r in g["rows"]]
                cells += [f"{g['period'] * 1e6:.3f}" if g["period"] else "none", f"{np.median(err):.3f}",
                          f"{err.max():.2f}", str(int(np.sum(err > 1))), str(int(np.sum(err > 10))),
                          str(sum(r["status"] == "no_fringes" for r in g["rows"]))]
            rows.append(_host.row(medium, f"{deg:g}", str(got[0]["glare_points"]), *cells))
    head = []
    for n in names:
        head += [f"{n} period (um)", f"{n} median (um)", f"{n} max (um)", f"{n} > 1 um", f"{n} > 10 um",
                 f"{n} no_fringes"]
    lines = ["# Single particles over the scattering angle: bubbles and droplets", "",
             f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
             f"- command: `{_host.command('angles.py', sys.argv[1:] if argv is None else argv)}`",
             f"- host: {_host.cpu_name()}, {os.cpu_count()} cores; numpy float64 forward model; "
             f"total {(time.perf_counter() - t_all) / 60:.1f} min",
             f"- {args.particles} particles per angle (d in [20, 300] um, z in [1, 8] mm), each alone on "
             f"{SHAPE[0]} x {SHAPE[1]} px, noise variance {args.noise_var:g} of the normalised image, boxes "
             "+-1 px; bubbles: `bubble_tank`, droplets: `single_lens`, the scattering angle replaced",
             "- checkouts: " + ", ".join(f"`{n}` ({c})" for n, c in zip(names, args.code)),
             "- glare points (above the renderer's threshold) and fringe period: at d = 100 um", "",
             "|d error| of `fit_particle` per angle:", "",
             _host.row("medium", "angle (deg)", "glare points", *head),
             _host.row("---", "---:", "---:", *(["---:"] * len(head))), *rows, "",
             "All angles, and the particles with fringes (two glare points or more at d = 100 um):", "",
             _host.row("checkout", "particles", "median (um)", "> 1 um", "> 10 um", "no_fringes",
                       "with fringes", "> 1 um", "> 10 um", "median s / particle"),
             _host.row("---", *(["---:"] * 9))]
    for n, got in zip(names, per_code):
        err = np.abs([r["d_err"] for r in got]) * 1e6
        fringed = np.array([r["fringes"] for r in got])
        lines.append(_host.row(f"`{n}`", str(len(got)), f"{np.median(err):.3f}", str(int(np.sum(err > 1))),
                               str(int(np.sum(err > 10))), str(sum(r["status"] == "no_fringes" for r in got)),
                               str(int(fringed.sum())), str(int(np.sum(err[fringed] > 1))),
                               str(int(np.sum(err[fringed] > 10))), f"{np.median([r['seconds'] for r in got]):.2f}"))
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--child":
        child(sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]))
    else:
        main()
