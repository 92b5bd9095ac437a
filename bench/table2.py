"""Paper table 2 protocol: dense frames of 20 particles, FFT+BB against the frame inverse problem.

Usage: python bench/table2.py [--frames 10] [--workers 2] [--noise-var 0.1] [--shape 560 560]
[--brightness physical|equal] [--system bubble_tank] [--settings '{"polish": false}']
[--out-dir bench/results]

Frames from ``ipicl.synth.dense_frame`` (bubble preset by default, ``--system`` another:
``NAME[@DEG]``, a preset of ``ipicl.presets`` or an optical-system TOML file, with its scattering
angle replaced by DEG degrees where given, e.g. ``single_lens@60`` for droplets in air; 20
particles, d in [20, 300] um, z in [1, 8] mm, source density about 0.27, noise of
``synth.add_noise``; ``--brightness equal`` scales every PI to the same peak, see
``synth.dense_frame``). Boxes: ground truth plus
errors uniform in +-1 px (centre and diameter), the same draws times 5 for +-5 px; FFT+BB uses the
+-1 px boxes. Reported: median |error| of x, y, z, d, d outliers (> 10 um), improvement factors,
wall time per frame (one core per worker), and the error against cumulative IoA (fig. 18).
``--settings`` (JSON) goes to ``ipicl.fit_frame`` as keyword arguments.

Writes table2.md and table2_particles.csv (one row per particle, lengths in metres: frame seed,
truth, cumulative IoA, FFT+BB d, both InvP estimates with their status, the frame's source
density, and the frame shape and noise variance, so that ``bench/table2_plots.py`` can re-render
any frame with :func:`make_frame`).
"""

import argparse
import csv
import datetime
import json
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
PAPER = {"FFT+BB (+-1 px)": "(6.45, 6.45), 81.4, 34.4, 25 outliers",
         "InvP (+-1 px)": "(1.68, 1.77), 3.15, 0.72, 5 outliers",
         "InvP (+-5 px)": "(10.5, 14.4), 61.8, 2.81, 10 outliers"}
SHAPE = (560, 560)


def system_for(spec="bubble_tank"):
    """The optical system ``NAME[@DEG]`` of a run: a preset's name or an optical-system TOML file,
    its scattering angle replaced by DEG degrees where given."""
    import dataclasses
    import math

    from ipicl import presets, systemfile

    name, _, deg = spec.partition("@")
    system = getattr(presets, name)() if name in presets.__all__ else systemfile.load_system(name)
    return dataclasses.replace(system, scattering_angle=math.radians(float(deg))) if deg else system


def make_frame(system, n, shape, seed, noise_var, brightness="physical"):
    """The benchmark's frame for ``seed``; the plots re-render frames with this very call."""
    from ipicl import synth

    return synth.dense_frame(system, n=n, shape=shape, seed=seed, noise_var=noise_var, brightness=brightness)


def box_errors(seed, n):
    """Uniform +-1 px draws (centre col, centre row, diameter) per particle, scaled per protocol."""
    return np.random.default_rng(seed + 1).uniform(-1, 1, (n, 3))


def truth_boxes(system, truth, shape, err, scale):
    """Ground-truth boxes moved by ``scale * err`` pixels."""
    import ipicl

    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    d_px = system.d_pi(truth.z) / system.pixel_pitch
    return [ipicl.Box(c + scale * e[0], r + scale * e[1], d + scale * e[2]) for c, r, d, e in zip(col, row, d_px, err)]


def run_frame(args):
    seed, noise_var, n, shape, settings, brightness, spec = args
    import ipicl
    from ipicl import synth

    system = system_for(spec)
    img, truth = make_frame(system, n, shape, seed, noise_var, brightness)
    err = box_errors(seed, n)
    out = dict(truth=np.c_[truth.x, truth.y, truth.z, truth.d], ioa=synth.cumulative_ioa(system, truth, shape),
               density=synth.source_density(system, truth, shape), status={}, uncertainty={})
    fft = []
    for b in truth_boxes(system, truth, shape, err, 1):
        try:
            res = ipicl.baseline.fft_bb(img, system, b)
            x, y = system.from_pixels(b.x_px, b.y_px, res.z, shape)
            fft.append((float(x), float(y), res.z, res.d))
        except ValueError:
            fft.append((np.nan,) * 4)
    out["FFT+BB (+-1 px)"] = (np.array(fft), 0.0)
    for label, scale in (("InvP (+-1 px)", 1), ("InvP (+-5 px)", 5)):
        boxes = truth_boxes(system, truth, shape, err, scale)
        t0 = time.perf_counter()
        res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=float(scale), **settings)
        P = res.particles
        out[label] = (np.c_[P.x, P.y, P.z, P.d], time.perf_counter() - t0)
        out["status"][label] = list(res.status)
        out["uncertainty"][label] = np.c_[tuple(res.uncertainty[k] for k in "xyzd")]
    return out


def write_particles(path, jobs, frames):
    """One CSV row per particle (metres); the frame columns repeat so the file stands alone."""
    cols = ["seed", "particle", "x", "y", "z", "d", "ioa", "fft_d"]
    for tag in ("inv1", "inv5"):
        cols += [f"{tag}_{k}" for k in ("x", "y", "z", "d", "status", "ux", "uy", "uz", "ud")]
    cols += ["density", "rows", "cols", "noise_var", "brightness", "system"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for (seed, noise_var, _, shape, _, brightness, spec), f in zip(jobs, frames):
            for i, t in enumerate(f["truth"]):
                row = [seed, i, *(f"{v:.9g}" for v in t), f"{f['ioa'][i]:.6g}", f"{f['FFT+BB (+-1 px)'][0][i, 3]:.9g}"]
                for label in ("InvP (+-1 px)", "InvP (+-5 px)"):
                    row += [f"{v:.9g}" for v in f[label][0][i]] + [f["status"][label][i]]
                    row += [f"{v:.9g}" for v in f["uncertainty"][label][i]]
                row += [f"{f['density']:.6g}", shape[0], shape[1], noise_var, brightness, spec]
                w.writerow(row)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--particles", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=700)
    parser.add_argument("--shape", type=int, nargs=2, default=SHAPE, metavar=("ROWS", "COLS"))
    parser.add_argument("--brightness", choices=("physical", "equal"), default="physical",
                        help="PI brightness of the synthetic frames (synth.dense_frame)")
    parser.add_argument("--system", default="bubble_tank", help="NAME[@DEG]: a preset or a system TOML file, "
                        "and the scattering angle (degrees) to put in it")
    parser.add_argument("--settings", type=json.loads, default={}, help="JSON object of ipicl.fit_frame keywords")
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    shape = tuple(args.shape)
    speed = [_host.speed_reference()]
    t0 = time.perf_counter()
    system_for(args.system)
    jobs = [(args.seed + 10 * i, args.noise_var, args.particles, shape, args.settings, args.brightness, args.system)
            for i in range(args.frames)]
    with ProcessPoolExecutor(args.workers) as ex:
        frames = list(ex.map(run_frame, jobs))
    elapsed = time.perf_counter() - t0
    speed.append(_host.speed_reference())
    truth = np.concatenate([f["truth"] for f in frames])
    ioa = np.concatenate([f["ioa"] for f in frames])
    labels = list(PAPER)
    lines = [
        f"# Table 2 protocol: dense frames ({'bubble preset' if args.system == 'bubble_tank' else args.system})",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        # quoted: the recorded command must re-run as is, JSON settings included
        f"- command: `{_host.command('table2.py', sys.argv[1:])}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores, {args.workers} workers x 1 thread; "
        f"total {elapsed / 60:.1f} min",
        _host.speed_line(*speed),
        f"- {args.frames} frames x {args.particles} particles, {shape[1]} x {shape[0]} px, source density "
        f"{np.mean([f['density'] for f in frames]):.2f} (mean), noise variance {args.noise_var}, "
        f"PI brightness {args.brightness}",
        f"- fit_frame settings: `{json.dumps(args.settings)}`",
        "",
        "| method | x (um) | y (um) | z (um) | d (um) | d outliers | s / frame | paper |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    # |error| (um) per particle and method, the rows of every table below
    errs = {label: np.abs(np.concatenate([f[label][0] for f in frames]) - truth) * 1e6 for label in labels}
    meds = {}
    for label in labels:
        err = errs[label]
        med = np.nanmedian(err, axis=0)
        meds[label] = med
        outliers = int(np.sum(~(err[:, 3] <= 10)))
        secs = np.median([f[label][1] for f in frames])
        lines.append(f"| {label} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} | {med[3]:.3f} | {outliers} / {len(err)} | "
                     f"{secs:.1f} | {PAPER[label]} |")
    lines += ["", "Improvement factors over FFT+BB (+-1 px):", "", "| method | x | y | z | d |", "| --- | ---: | ---: | ---: | ---: |"]
    for label in labels[1:]:
        f = meds[labels[0]] / meds[label]
        lines.append(f"| {label} | {f[0]:.1f} | {f[1]:.1f} | {f[2]:.1f} | {f[3]:.1f} |")
    lines += ["", "By reported status (a particle's status is all a user sees of its reliability):", "",
              "| method | status | n | d outliers | median d (um) | median z (um) |", "| --- | --- | ---: | ---: | ---: | ---: |"]
    for label in labels[1:]:
        err = errs[label]
        status = np.array([s for f in frames for s in f["status"][label]])
        for name in sorted(set(status)):
            sel = status == name
            lines.append(f"| {label} | {name} | {sel.sum()} | {int(np.sum(~(err[sel, 3] <= 10)))} | "
                         f"{np.nanmedian(err[sel, 3]):.3f} | {np.nanmedian(err[sel, 2]):.2f} |")
    lines += ["", "Reported uncertainty: share of particles with |error| <= 2 x uncertainty (0.95 for a calibrated",
              "Gaussian standard deviation), isolated (IoA 0) and overlapped:", "",
              "| method | particles | x | y | z | d |", "| --- | --- | ---: | ---: | ---: | ---: |"]
    for label in labels[1:]:
        err = errs[label]
        unc = np.concatenate([f["uncertainty"][label] for f in frames]) * 1e6
        for name, sel in (("isolated", ioa == 0), ("overlapped", ioa > 0)):
            ok = sel & np.isfinite(unc).all(axis=1)
            if ok.any():
                c = (err[ok] <= 2 * unc[ok]).mean(axis=0)
                lines.append(f"| {label} | {name} ({ok.sum()}) | {c[0]:.2f} | {c[1]:.2f} | {c[2]:.2f} | {c[3]:.2f} |")
    lines += ["", "Median |d error| (um) against cumulative IoA (fig. 18):", "", "| IoA | n | FFT+BB | InvP +-1 px |", "| --- | ---: | ---: | ---: |"]
    fft_d, inv_d = errs[labels[0]][:, 3], errs[labels[1]][:, 3]
    for lo, hi in ((0, 1e-9), (1e-9, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, 1.01)):
        sel = (ioa >= lo) & (ioa < hi)
        if sel.any():
            lines.append(f"| {lo:.1f}-{min(hi, 1):.1f} | {sel.sum()} | {np.nanmedian(fft_d[sel]):.2f} | {np.nanmedian(inv_d[sel]):.3f} |")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table2.md").write_text("\n".join(lines) + "\n")
    write_particles(out / "table2_particles.csv", jobs, frames)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
