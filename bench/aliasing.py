"""Paper fig. 12 sweeps: FFT+BB against the inverse problem across the fringe-aliasing limit.

Usage: python bench/aliasing.py [--out-dir bench/results]

d = 100 um with z swept from deep in aliasing to 8 mm, and z = 7 mm with d swept over 20-300 um,
on the bubble preset; noise-free images, ground-truth position given. Writes aliasing.csv,
aliasing.md and aliasing.png.
"""

import argparse
import csv
import datetime
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ipicl import presets
from ipicl.sweeps import aliasing_sweep

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    system = presets.bubble_tank()
    t0 = time.perf_counter()
    rows = aliasing_sweep(system)
    elapsed = time.perf_counter() - t0
    with (out / "aliasing.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        "# Aliasing sweeps (paper fig. 12), bubble preset",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('aliasing.py', sys.argv[1:])}`",
        f"- host: {platform.processor() or platform.machine()}; numpy float64 forward model; {elapsed:.0f} s",
        "- noise-free PIs, box at the ground truth (FFT+BB gets the exact z; InvP bounds +-0.25 px)",
        "",
        "| sweep | z (mm) | d (um) | aliasing-free up to d (um) | aliased | FFT+BB error (um) | InvP error (um) | InvP status |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | --- |",
    ]
    for r in rows:
        lines.append(f"| {r['sweep']} | {r['z'] * 1e3:.2f} | {r['d'] * 1e6:.1f} | {r['alias_d'] * 1e6:.0f} | "
                     f"{'yes' if r['aliased'] else 'no'} | {r['err_fft'] * 1e6:+.2f} | {r['err_invp'] * 1e6:+.3f} | {r['status']} |")
    for sweep in ("z", "d"):
        sel = [r for r in rows if r["sweep"] == sweep]
        for aliased in (True, False):
            part = [r for r in sel if r["aliased"] == aliased]
            if part:
                fft = np.nanmedian([abs(r["err_fft"]) for r in part]) * 1e6
                inv = np.nanmedian([abs(r["err_invp"]) for r in part]) * 1e6
                lines.append(f"\n{sweep} sweep, {'aliased' if aliased else 'not aliased'} ({len(part)} points): "
                             f"median |error| FFT+BB {fft:.2f} um, InvP {inv:.3f} um")
    (out / "aliasing.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, sweep, key, label in ((axes[0], "z", "z", "z (mm)"), (axes[1], "d", "d", "d (um)")):
        sel = [r for r in rows if r["sweep"] == sweep]
        xs = np.array([r[key] for r in sel]) * (1e3 if key == "z" else 1e6)
        ax.semilogy(xs, np.abs([r["err_fft"] for r in sel]) * 1e6 + 1e-4, "o-", label="FFT+BB")
        ax.semilogy(xs, np.abs([r["err_invp"] for r in sel]) * 1e6 + 1e-4, "s-", label="InvP")
        aliased = [x for x, r in zip(xs, sel) if r["aliased"]]
        if aliased:
            ax.axvspan(min(aliased), max(aliased), color="red", alpha=0.12, label="aliased")
        ax.set_xlabel(label)
        ax.set_ylabel("|d error| (um)")
        ax.set_title("d = 100 um, z swept" if sweep == "z" else "z = 7 mm, d swept")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "aliasing.png", dpi=110)


if __name__ == "__main__":
    main()
