"""Paper figs. 18 and 19 from the per-particle CSV of bench/table2.py (no fitting).

Usage: python bench/table2_plots.py [--csv bench/results/table2_particles.csv] [--out-dir bench/results]
[--tag low_noise]

fig18_error_vs_ioa.png: |d error| of FFT+BB and InvP (+-1 px) against the cumulative IoA of each
particle, every particle plus the median per IoA bin (IoA = 0 on its own, then bins of 0.2).
fig19_frames.png: the two frames of the largest mean IoA, re-rendered from their seed with
``table2.make_frame`` (the call table2.py used), each particle's PI circle coloured by its d error
(< 1 um, 1-10 um, > 10 um), InvP (+-1 px) on the left and FFT+BB on the right.
"""

import argparse
import csv
import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import table2  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METHODS = (("InvP (+-1 px)", "inv1_d", "C0"), ("FFT+BB (+-1 px)", "fft_d", "C3"))
CATEGORIES = (("< 1 um", 0.0, 1.0, "limegreen"), ("1-10 um", 1.0, 10.0, "gold"), ("> 10 um", 10.0, np.inf, "red"))
BIN_EDGES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
FLOOR_UM = 1e-3


def read_particles(path):
    """The CSV as a dict of column arrays (numbers as float, status columns as str)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path} holds no particles")
    cols = {}
    for key in rows[0]:
        vals = [r[key] for r in rows]
        text = key.endswith("status") or key in ("brightness", "system")
        cols[key] = np.array(vals) if text else np.array(vals, dtype=float)
    return cols


def d_error_um(p, key):
    return np.abs(p[key] - p["d"]) * 1e6


def category_colour(err_um):
    for _, lo, hi, colour in CATEGORIES:
        if lo <= err_um < hi:
            return colour
    return "grey"  # no estimate (FFT+BB found no peak)


def fig18(p, path, plt):
    ioa = p["ioa"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, (label, key, colour) in enumerate(METHODS):
        err = d_error_um(p, key)
        ok = np.isfinite(err)
        # offset the two scatters a little so that equal IoA values stay readable
        ax.scatter(ioa[ok] + (k - 0.5) * 0.006, np.maximum(err[ok], FLOOR_UM), s=12, alpha=0.5, color=colour,
                   label=f"{label} ({(~ok).sum()} without estimate)" if (~ok).any() else label)
        centres, meds = [], []
        groups = [(0.0, ioa == 0)] + [(0.5 * (lo + hi), (ioa > lo) & (ioa <= hi))
                                       for lo, hi in zip(BIN_EDGES[:-1], BIN_EDGES[1:])]
        for centre, sel in groups:
            sel = sel & ok
            if sel.any():
                centres.append(centre)
                meds.append(max(np.median(err[sel]), FLOOR_UM))
        ax.plot(centres, meds, "s-", color=colour, lw=2, ms=7, label=f"{label}: median per bin")
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.axhline(10.0, color="orange", ls="--", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("cumulative IoA")
    ax.set_ylabel("|d error| (um)")
    ax.set_title(f"{len(ioa)} particles, {len(np.unique(p['seed']))} frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig19(p, path, plt):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    # CSVs written before table2.py's --system are of the bubble preset
    system = table2.system_for(str(p["system"][0]) if "system" in p else "bubble_tank")
    seeds = np.unique(p["seed"])
    mean_ioa = [p["ioa"][p["seed"] == s].mean() for s in seeds]
    chosen = [seeds[i] for i in np.argsort(mean_ioa)[::-1][:2]]
    fig, axes = plt.subplots(len(chosen), 2, figsize=(11, 5.5 * len(chosen)), squeeze=False)
    for ax_row, seed in zip(axes, chosen):
        sel = p["seed"] == seed
        shape = (int(p["rows"][sel][0]), int(p["cols"][sel][0]))
        brightness = str(p["brightness"][sel][0]) if "brightness" in p else "physical"
        img, truth = table2.make_frame(system, int(sel.sum()), shape, int(seed), float(p["noise_var"][sel][0]),
                                       brightness)
        if not np.allclose(np.c_[truth.x, truth.y, truth.z, truth.d], np.c_[p["x"][sel], p["y"][sel], p["z"][sel], p["d"][sel]],
                           rtol=1e-6, atol=1e-12):
            raise ValueError(f"frame {int(seed)} re-renders other particles than the CSV holds: ipicl.synth changed")
        col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
        d_px = system.d_pi(truth.z) / system.pixel_pitch
        for ax, (label, key, _) in zip(ax_row, METHODS):
            err = d_error_um(p, key)[sel]
            ax.imshow(img, cmap="gray")
            for c, r, d, e in zip(col, row, d_px, err):
                ax.add_patch(Circle((c, r), 0.5 * d, fill=False, lw=1.6, edgecolor=category_colour(e)))
            counts = [int(np.sum((err >= lo) & (err < hi))) for _, lo, hi, _ in CATEGORIES]
            handles = [Line2D([], [], color=colour, lw=2, label=f"{name}: {k}")
                       for (name, _, _, colour), k in zip(CATEGORIES, counts)]
            if (~np.isfinite(err)).any():
                handles.append(Line2D([], [], color="grey", lw=2, label=f"no estimate: {int((~np.isfinite(err)).sum())}"))
            ax.legend(handles=handles, fontsize=8, loc="upper right")
            ax.set_title(f"{label}, seed {int(seed)}, mean IoA {p['ioa'][sel].mean():.2f}, "
                         f"S = {p['density'][sel][0]:.2f}", fontsize=9)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", default=str(ROOT / "bench" / "results" / "table2_particles.csv"))
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    parser.add_argument("--tag", default="", help="suffix of the output names (e.g. low_noise)")
    args = parser.parse_args()
    p = read_particles(args.csv)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tag = f"_{args.tag}" if args.tag else ""
    f18, f19 = out / f"fig18_error_vs_ioa{tag}.png", out / f"fig19_frames{tag}.png"
    fig18(p, f18, plt)
    fig19(p, f19, plt)
    print(f"wrote {f18} and {f19}")


if __name__ == "__main__":
    main()
