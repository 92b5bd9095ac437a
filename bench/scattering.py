"""Benchmark and validation summary of ipicl.scattering; also draws docs/img/scattering_glare_points.png.

Run from the repository root:

    PYTHONPATH=. python bench/scattering.py

Writes bench/results/scattering.md (CPU, date, command, tables).
"""

import datetime
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from _host import cpu_name
from ipicl.scattering import (clear_cache, debye_S1S2, debye_tail_S1S2, emitter_table, glare_points,
                              mie_S1S2, trace_rays)

ROOT = Path(__file__).resolve().parent.parent
WAVELENGTH = 532e-9
SYSTEMS = {
    "droplet (m = 1.333, air)": SimpleNamespace(wavelength=WAVELENGTH, n_medium=1.0, relative_index=1.333,
                                                 scattering_angle=np.radians(60.0), polarisation="perpendicular"),
    "bubble (m = 1/1.333, water)": SimpleNamespace(wavelength=WAVELENGTH, n_medium=1.333,
                                                    relative_index=1 / 1.333,
                                                    scattering_angle=np.radians(60.0),
                                                    polarisation="perpendicular"),
}



def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def timing_rows():
    rng = np.random.default_rng(0)
    n = 10_000
    d = rng.uniform(10e-6, 300e-6, n)
    theta = np.radians(rng.uniform(30.0, 80.0, n))
    rows = []
    for name, system in SYSTEMS.items():
        clear_cache()
        start = time.perf_counter()
        emitter_table(system, d, theta)
        cold = time.perf_counter() - start
        cached = best_of(lambda: emitter_table(system, d, theta), 5)
        single = best_of(lambda: emitter_table(system, d[:1], theta[:1]), 200)
        direct = best_of(lambda: glare_points(system, d[0], theta[0]), 5)
        rows.append((name, cold, cached, single, direct))
    return rows


def interpolation_rows():
    rng = np.random.default_rng(1)
    rows = []
    for name, system in SYSTEMS.items():
        for lo, hi in ((30.0, 75.0), (95.0, 170.0)):
            n = 150
            d = rng.uniform(10e-6, 300e-6, n)
            theta = np.radians(rng.uniform(lo, hi, n))
            w, amp, valid = emitter_table(system, d, theta, threshold=0.0)
            errs = []
            for i in range(n):
                gp = glare_points(system, d[i], theta[i])
                for j in np.flatnonzero(valid[i]):
                    k = int(np.argmin(np.abs(gp.w - w[i, j])))
                    errs.append(abs(abs(amp[i, j]) / abs(gp.amplitude[k]) - 1.0))
            errs = np.array(errs)
            rows.append((name, f"{lo:.0f}-{hi:.0f}", errs.size, np.median(errs), np.percentile(errs, 95), errs.max()))
    return rows


def oracle_rows():
    rows = []
    angles = np.radians([0.0, 30.0, 45.0, 60.0, 90.0, 120.0, 180.0])
    try:
        import miepython
    except ImportError:
        miepython = None
    for m in (1.333, 1 / 1.333):
        for x in (1000.0, 2500.0, 10000.0):
            if miepython is not None:
                n_terms = miepython.core.wiscombe_terms(x)
                s1, _ = mie_S1S2(m, x, angles, n_terms=n_terms)
                r1, _ = miepython.S1_S2(m, x, np.cos(angles), norm="wiscombe")
                mie_err = float(np.max(np.abs(s1 - np.conj(r1)) / np.abs(r1)))
            else:
                mie_err = float("nan")
            s1, _ = mie_S1S2(m, x, angles)
            p1, _ = debye_S1S2(m, x, angles, [0, 1, 2])
            t1, _ = debye_tail_S1S2(m, x, angles, 2)
            sum_err = float(np.max(np.abs(p1.sum(0) + t1 - s1)) / np.abs(s1).max())
            rows.append((m, x, mie_err, sum_err))
    return rows


def plot(path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    theta = np.radians(np.linspace(0.0, 180.0, 1441))
    colours = {0: "tab:blue", 1: "tab:red", 2: "tab:green"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, (title, m) in zip(axes, (("droplet, m = 1.333", 1.333), ("bubble, m = 1/1.333", 1 / 1.333))):
        rays = trace_rays(m, theta, (0, 1, 2))
        seen = set()
        for i, fam in enumerate(rays.families):
            ok = rays.exists[i]
            if ok.sum() < 2:
                continue
            label = f"p = {fam.p}" if fam.p not in seen else None
            seen.add(fam.p)
            ax.plot(np.degrees(theta[ok]), rays.w[i, ok], ".", ms=1.5, color=colours[fam.p], label=label)
        ax.axvline(np.degrees(2 * np.arccos(min(m, 1 / m))), color="0.6", lw=0.8, ls="--")
        ax.set_title(title)
        ax.set_xlabel("scattering angle θ (deg)")
        ax.set_xlim(0, 180)
        ax.grid(alpha=0.3)
        ax.legend(markerscale=6, loc="lower center")
    axes[0].set_ylabel("glare-point position w = q cos τ (radius units)")
    fig.suptitle("Geometric-optics glare points (dashed: 82.79°, end of p = 1)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main():
    command = "PYTHONPATH=. " + sys.executable + " " + " ".join(sys.argv)
    timings = timing_rows()
    interp = interpolation_rows()
    oracles = oracle_rows()
    lines = [
        "# ipicl.scattering benchmark",
        "",
        f"- CPU: {cpu_name()} ({platform.machine()}), Python {platform.python_version()}, numpy {np.__version__}",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{command}`",
        "",
        "## emitter_table timing (10^4 particles, d uniform 10-300 um, theta uniform 30-80 deg, 532 nm)",
        "",
        "| system | cold (table build + eval) s | cached 10^4 ms | cached single particle us | direct glare_points (1 particle) ms |",
        "|---|---|---|---|---|",
    ]
    for name, cold, cached, single, direct in timings:
        lines.append(f"| {name} | {cold:.2f} | {cached * 1e3:.1f} | {single * 1e6:.0f} | {direct * 1e3:.1f} |")
    lines += [
        "",
        "## Interpolation error of the cached magnitudes vs direct evaluation (| |S_table| / |S_direct| - 1 |)",
        "",
        "| system | theta range (deg) | glare points | median | 95 % | max |",
        "|---|---|---|---|---|---|",
    ]
    for name, rng, count, med, p95, mx in interp:
        lines.append(f"| {name} | {rng} | {count} | {med:.2e} | {p95:.2e} | {mx:.2e} |")
    lines += [
        "",
        "## Accuracy against oracles (angles 0, 30, 45, 60, 90, 120, 180 deg)",
        "",
        "| m | x | Mie vs conj(miepython), max per-value rel. | (sum p<=2 + tail - Mie) / max abs S |",
        "|---|---|---|---|",
    ]
    for m, x, mie_err, sum_err in oracles:
        lines.append(f"| {m:.6f} | {x:g} | {mie_err:.1e} | {sum_err:.1e} |")
    out = ROOT / "bench" / "results" / "scattering.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    plot(ROOT / "docs" / "img" / "scattering_glare_points.png")
    return out


if __name__ == "__main__":
    main()
