"""Paper table 1 protocol: single particle images, FFT+BB against the inverse problem.

Usage: python bench/table1.py [--n 200] [--workers 2] [--noise-var 0.1] [--no-clip] [--out bench/results/table1.md]

On the bubble preset: n particles with x, y in [-1, 1] mm, z in [1, 8] mm, d in [20, 300] um, one
per frame (the sensor's shape), noise of ``ipicl.synth.add_noise`` (mean 0.1, variance
``--noise-var`` of the normalised image, clipped to [0, 1] unless ``--no-clip``). Box errors are drawn uniformly in
+-1 px for centre and diameter and the same draws times 5 give the +-5 px boxes; FFT+BB uses the
+-1 px boxes. Reported: median |error| of x, y, z, d, d outliers (> 10 um), improvement factors over
FFT+BB (for x, y, z the imposed box error), and the median wall time per particle (each worker a
single core: BLAS and OpenMP threads are pinned to one).
"""

import argparse
import datetime
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402
PAPER = {  # paper table 1: median errors (um) and outliers
    "FFT+BB (+-1 px)": None,
    "InvP (+-1 px)": (2.43, 0.38, 3.13, 0.16),
    "InvP (+-5 px)": (3.65, 0.47, 42.4, 0.85),
}


def make_case(seed, noise_var, clip=True):
    import ipicl
    from ipicl import presets, synth

    system = presets.bubble_tank()
    rng = np.random.default_rng(seed)
    p = synth.random_particles(rng, 1)
    truth = (float(p.x[0]), float(p.y[0]), float(p.z[0]), float(p.d[0]))
    shape = system.sensor_shape
    col, row = system.to_pixels(p.x, p.y, p.z)
    d_px = system.d_pi(p.z[0]) / system.pixel_pitch
    win = 0.5 * d_px * 1.3 + 12
    r0, c0 = int(row[0] - win), int(col[0] - win)
    n = int(2 * win) + 1
    img = np.zeros(shape)
    img[r0:r0 + n, c0:c0 + n] = ipicl.render(system, p, shape, window=(r0, c0, n, n), backend="numpy")
    obs = synth.add_noise(img, rng, var=noise_var, clip=clip)
    err = rng.uniform(-1, 1, 3)
    return system, obs, truth, (float(col[0]), float(row[0]), float(d_px)), err


def run_one(args):
    seed, noise_var, configs, clip = args
    import ipicl
    from ipicl.scattering.geometric import _trace_rays_memo
    from ipicl.scattering.glare import _emitter_table_memo

    system, obs, truth, (col, row, d_px), err = make_case(seed, noise_var, clip)
    out = {"truth": truth}
    box1 = ipicl.Box(col + err[0], row + err[1], d_px + err[2])
    try:
        fb = ipicl.baseline.fft_bb(obs, system, box1)
        zb = fb.z
        xb, yb = system.from_pixels(box1.x_px, box1.y_px, zb)
        out["FFT+BB (+-1 px)"] = ((float(xb), float(yb), zb, fb.d), 0.0, "ok", (np.nan,) * 4)
    except ValueError as exc:
        out["FFT+BB (+-1 px)"] = ((np.nan,) * 4, 0.0, f"failed: {exc}", (np.nan,) * 4)
    for label, scale, settings in configs:
        # each setting starts from cold glare-point memos: a setting run after another on the
        # same particle would otherwise reuse its evaluations and look faster than it is
        _emitter_table_memo.cache_clear()
        _trace_rays_memo.cache_clear()
        box = ipicl.Box(col + scale * err[0], row + scale * err[1], d_px + scale * err[2])
        t0 = time.perf_counter()
        fit = ipicl.fit_particle(obs, system, box, box_uncertainty_px=float(scale), **settings)
        out[label] = ((fit.x, fit.y, fit.z, fit.d), time.perf_counter() - t0, fit.status,
                      tuple(fit.uncertainty[k] for k in "xyzd"))
    return out


CONFIGS = [
    ("InvP (+-1 px)", 1, {}),
    ("InvP (+-5 px)", 5, {}),
    ("InvP (+-1 px), paper stages only", 1, dict(polish=False, ensemble=0)),
]


def summarise(results, labels):
    rows = {}
    for label in labels:
        est = np.array([r[label][0] for r in results], dtype=float)
        truth = np.array([r["truth"] for r in results], dtype=float)
        err = np.abs(est - truth) * 1e6
        secs = np.array([r[label][1] for r in results])
        failed = sum(1 for r in results if r[label][2].startswith("failed"))
        unc = np.array([r[label][3] for r in results], dtype=float) * 1e6
        # share of particles whose error lies within twice the reported uncertainty (0.95 if
        # the uncertainty were a calibrated Gaussian standard deviation); nan where none is reported
        has = np.isfinite(unc).all(axis=1)
        cover = (err[has] <= 2 * unc[has]).mean(axis=0) if has.any() else np.full(4, np.nan)
        rows[label] = dict(median=np.nanmedian(err, axis=0), outliers=int(np.sum(~(err[:, 3] <= 10))),
                           near=int(np.sum(err[:, 3] <= 0.1)),
                           seconds=float(np.median(secs)), failed=failed, n=len(results), cover=cover)
    return rows


def write_table(rows, args, elapsed, speed, path):
    base = rows["FFT+BB (+-1 px)"]
    lines = [
        "# Table 1 protocol: single particle images (bubble preset)",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('table1.py', sys.argv[1:])}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores, {args.workers} worker "
        f"process(es), one thread each; forward model: numpy float64 reference path",
        _host.speed_line(*speed),
        f"- {args.n} particles, x, y in [-1, 1] mm, z in [1, 8] mm, d in [20, 300] um; noise: normalised "
        f"image + N(0.1, variance {args.noise_var}), {'not clipped' if args.no_clip else 'clipped to [0, 1]'}; total wall time {elapsed / 60:.1f} min",
        "",
        "Median |error| (um); outliers: |d error| > 10 um (failed fits count as outliers); d within 0.1 um:",
        "on the true fringe branch (a branch is one fringe period of d, 0.36 um at the median); time: median",
        "wall seconds per particle on one core. FFT+BB x, y, z are the box's own (imposed) errors.",
        "",
        "| method | x | y | z | d | d outliers | d within 0.1 um | failed | s / particle | paper x, y, z, d |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for label, r in rows.items():
        m = r["median"]
        paper = PAPER.get(label)
        lines.append(f"| {label} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[3]:.3f} | {r['outliers']} / {r['n']} | "
                     f"{r['near']} / {r['n']} | {r['failed']} | {r['seconds']:.2f} | {', '.join(map(str, paper)) if paper else '-'} |")
    lines += ["", "Reported uncertainty: share of particles with |error| <= 2 x uncertainty (0.95 for a calibrated",
              "Gaussian standard deviation):", "", "| method | x | y | z | d |", "| --- | ---: | ---: | ---: | ---: |"]
    for label, r in rows.items():
        if label.startswith("InvP") and np.isfinite(r["cover"]).all():
            c = r["cover"]
            lines.append(f"| {label} | {c[0]:.2f} | {c[1]:.2f} | {c[2]:.2f} | {c[3]:.2f} |")
    lines += ["", "Improvement factors (FFT+BB median error / InvP median error):", "",
              "| method | x | y | z | d |", "| --- | ---: | ---: | ---: | ---: |"]
    for label, r in rows.items():
        if label.startswith("InvP"):
            f = base["median"] / r["median"]
            lines.append(f"| {label} | {f[0]:.1f} | {f[1]:.1f} | {f[2]:.1f} | {f[3]:.1f} |")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def run(n=200, workers=2, noise_var=0.1, seed=20260, configs=CONFIGS, clip=True):
    jobs = [(seed + i, noise_var, configs, clip) for i in range(n)]
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            results = list(ex.map(run_one, jobs))
    else:
        results = [run_one(j) for j in jobs]
    return summarise(results, ["FFT+BB (+-1 px)"] + [c[0] for c in configs])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=20260)
    parser.add_argument("--no-clip", action="store_true",
                        help="leave the noisy image unclipped (the clipping's share of the errors)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "table1.md"))
    args = parser.parse_args()
    speed = [_host.speed_reference()]
    t0 = time.perf_counter()
    rows = run(args.n, args.workers, args.noise_var, args.seed, clip=not args.no_clip)
    elapsed = time.perf_counter() - t0
    speed.append(_host.speed_reference())
    print(write_table(rows, args, elapsed, speed, args.out))


if __name__ == "__main__":
    main()
