"""Run time against error for the fit settings that matter; the Pareto front.

Usage: python bench/tradeoff.py [--n 12] [--workers 2]

The table 1 protocol (bench/table1.py) on n particles with +-1 px boxes, once per setting:
global search (grid size, DIRECT budget), local algorithm, tolerance, zero padding, aperture
terms, the polish stage (functional, fringe branches, point estimate, budget). Writes tradeoff.md and tradeoff.png.
"""

import argparse
import datetime
import os
import platform
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _host  # noqa: E402
import table1  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

SETTINGS = [
    ("default (residual polish by Levenberg-Marquardt, best branch, neighbours within dchi2 4)", {}),
    ("BOBYQA residual polish (polish_local=nlopt, before 2026-12-16)", dict(polish_local="nlopt")),
    ("no polish (paper stages)", dict(polish=False, ensemble=0)),
    ("no phase-free candidates", dict(phase_free=False)),
    ("SSIM polish + 1 restart (previous default)", dict(polish_functional="ssim", ensemble=1)),
    ("posterior mean over branches", dict(estimate="mean")),
    ("2 neighbour branches per side", dict(branches=2)),
    ("1 neighbour branch per side only (branch_dchi2=0, before 2026-12-16)", dict(branch_dchi2=0.0)),
    ("no neighbour branches", dict(branches=0)),
    ("polish budget 40", dict(polish_evals=40)),
    ("grid 30", dict(grid_steps=30)),
    ("grid 100", dict(grid_steps=100)),
    ("DIRECT-L 60", dict(global_search="direct", direct_evals=60)),
    ("DIRECT-L 150", dict(global_search="direct", direct_evals=150)),
    ("paper grid 50, no refinement", dict(grid_steps=50, grid_candidates=1)),
    ("SBPLX in every local search", dict(local_algorithm="sbplx", polish_local="nlopt")),
    ("COBYLA in every local search", dict(local_algorithm="cobyla", polish_local="nlopt")),
    ("Nelder-Mead in every local search", dict(local_algorithm="neldermead", polish_local="nlopt")),
    ("xtol 1e-3", dict(xtol=1e-3)),
    ("pad 1", dict(pad=1)),
    ("pad 4", dict(pad=4)),
    ("15 aperture terms", dict(terms=15)),
    ("OpenCL single", dict(backend="opencl", precision="single")),
]


def pareto(points):
    front = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for j, (t2, e2) in enumerate(points) if j != i):
            front.append(i)
    return front


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.1)
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    configs = [(label, 1, s) for label, s in SETTINGS]
    rows = table1.run(args.n, args.workers, args.noise_var, configs=configs)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = [c[0] for c in configs]
    pts = [(rows[k]["seconds"], rows[k]["median"][3]) for k in labels]
    front = set(pareto(pts))
    lines = [
        "# Fit settings: run time against error",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('tradeoff.py', sys.argv[1:])}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores, {args.workers} workers x 1 thread",
        f"- table 1 protocol, {args.n} bubbles, +-1 px boxes, noise variance {args.noise_var}; same particles and boxes for every row",
        "",
        "| setting | s / particle | median d err (um) | median z err (um) | median x err (um) | d outliers | "
        "d within 2 sigma | Pareto |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for i, k in enumerate(labels):
        r = rows[k]
        lines.append(f"| {k} | {r['seconds']:.2f} | {r['median'][3]:.3f} | {r['median'][2]:.2f} | {r['median'][0]:.2f} | "
                     f"{r['outliers']} / {r['n']} | {r['cover'][3]:.2f} | {'yes' if i in front else ''} |")
    b = rows["FFT+BB (+-1 px)"]
    lines += ["", f"FFT+BB on the same particles: median d error {b['median'][3]:.3f} um, {b['outliers']} outliers."]
    (out / "tradeoff.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for i, (k, (t, e)) in enumerate(zip(labels, pts)):
        ax.plot(t, e, "o", color="C3" if i in front else "C0")
        ax.annotate(k, (t, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
    f = sorted(front, key=lambda i: pts[i][0])
    ax.plot([pts[i][0] for i in f], [pts[i][1] for i in f], "-", color="C3", label="Pareto front")
    ax.set_xlabel("median s / particle (one core)")
    ax.set_ylabel("median |d error| (um)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "tradeoff.png", dpi=110)


if __name__ == "__main__":
    main()
