"""Saturated camera frames: fits with and without the ``saturation`` setting, against ground truth.

Usage: python bench/saturation.py [--n 16] [--out bench/results/saturation.md]

Single particles (bubble preset, one per sensor-sized frame): x, y in [-1, 1] mm, z in [1, 8] mm, d in
[20, 300] um, Gaussian pixel noise of 1 % of the PI's peak, the frame then clipped at a fraction
(``--levels``) of that peak as a camera clips at full scale; boxes off by up to +-1 px. Frames: the
five-bubble overlapping frames of the tests (``synth.dense_frame``, seeds ``--frames``), noise 0.3 %
of the frame's peak, clipped at the 99.5th percentile. Each case is fitted with the same box with
no saturation given (every pixel taken at its value) and with ``saturation`` at the clip level.
"""

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402


def single_case(seed):
    """(system, noisy image normalised to a PI peak of 1, truth (4,), box)."""
    import ipicl
    from ipicl import presets, synth

    system = presets.bubble_tank()
    rng = np.random.default_rng(seed)
    p = synth.random_particles(rng, 1)
    d_px = system.d_pi(p.z[0]) / system.pixel_pitch
    shape = system.sensor_shape
    col, row = system.to_pixels(p.x, p.y, p.z, shape)
    half = int(0.65 * d_px) + 12
    r0, c0, n = int(row[0]) - half, int(col[0]) - half, 2 * half + 1
    img = np.zeros(shape)
    img[r0:r0 + n, c0:c0 + n] = ipicl.render(system, p, shape, window=(r0, c0, n, n), backend="numpy")
    img = img / img.max() + rng.normal(0.0, 0.01, shape)
    err = rng.uniform(-1, 1, 3)
    box = ipicl.Box(float(col[0] + err[0]), float(row[0] + err[1]), float(d_px + err[2]))
    return system, img, np.array([p.x[0], p.y[0], p.z[0], p.d[0]]), box


def frame_case(seed):
    """(system, noisy frame, truth (N, 4), boxes, clip level)."""
    import ipicl
    from ipicl import presets, synth

    system = presets.bubble_tank()
    shape = (220, 260)
    img, truth = synth.dense_frame(system, n=5, shape=shape, seed=seed, noise_var=0.0, z_range=(3e-3, 6e-3),
                                   d_range=(40e-6, 200e-6))
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, 0.003, shape)
    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    box_rng = np.random.default_rng(3)
    boxes = [ipicl.Box(float(c) + box_rng.uniform(-1, 1), float(r) + box_rng.uniform(-1, 1),
                       float(system.d_pi(z) / system.pixel_pitch) + box_rng.uniform(-1, 1))
             for c, r, z in zip(col, row, truth.z)]
    return system, img, np.stack([truth.x, truth.y, truth.z, truth.d], axis=1), boxes, float(np.quantile(img, 0.995))


def errors(system, fitted, truth):
    """|error| of x, y, z, d (um) and of z in pixel equivalents (dz per pixel of the PI size)."""
    e = np.abs(np.asarray(fitted, float) - truth) * 1e6
    return e, e[..., 2] * 1e-6 / system.dz_per_pixel(truth[..., 2])


def run_singles(n, levels, seed0):
    import ipicl

    rows = []
    for level in levels:
        for k in range(n):
            system, img, truth, box = single_case(seed0 + k)
            clipped = np.minimum(img, level)
            for given in (False, True):
                t = time.perf_counter()
                fit = ipicl.fit_particle(clipped, system, box, **({"saturation": level} if given else {}))
                e, ez_px = errors(system, [fit.x, fit.y, fit.z, fit.d], truth)
                rows.append(dict(level=level, given=given, err=e, ez_px=ez_px, status=fit.status,
                                 structure=fit.mismatch["structure"], clipped=int((img >= level).sum()),
                                 seconds=time.perf_counter() - t))
    return rows


def run_frames(seeds):
    import ipicl

    rows = []
    for seed in seeds:
        system, img, truth, boxes, level = frame_case(seed)
        clipped = np.minimum(img, level)
        for given in (False, True):
            t = time.perf_counter()
            res = ipicl.fit_frame(clipped, system, boxes, **({"saturation": level} if given else {}))
            p = res.particles
            e, ez_px = errors(system, np.stack([p.x, p.y, p.z, p.d], axis=1), truth)
            rows.append(dict(seed=seed, given=given, err=e, ez_px=ez_px, status=list(res.status),
                             clipped=int((img >= level).sum()), seconds=time.perf_counter() - t))
    return rows


def summary_row(label, errs, ez_px, statuses, seconds, extra=""):
    errs = np.asarray(errs)
    med = np.median(errs, axis=0)
    bad_d = int(np.sum(errs[:, 3] > 1.0))
    bad_z = int(np.sum(np.asarray(ez_px) > 1.0))
    ok = sum(s == "ok" for s in statuses)
    return _host.row(label, f"{med[0]:.2f}", f"{med[1]:.2f}", f"{med[2]:.1f}", f"{med[3]:.3f}",
                     f"{bad_d} / {len(errs)}", f"{bad_z} / {len(errs)}", f"{ok} / {len(errs)}", extra,
                     f"{np.median(seconds):.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16, help="single particles per clip level")
    ap.add_argument("--levels", type=float, nargs="+", default=(0.5, 0.25),
                    help="clip levels, fractions of the PI's peak")
    ap.add_argument("--frames", type=int, nargs="+", default=(21, 5, 8), help="seeds of the five-bubble frames")
    ap.add_argument("--seed", type=int, default=4100, help="first seed of the single particles")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "saturation.md"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    singles = run_singles(args.n, args.levels, args.seed)
    frames = run_frames(args.frames)
    lines = [
        "# Saturated frames: the `saturation` setting against ground truth",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('saturation.py', sys.argv[1:])}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores, one process, one thread; "
        f"forward model: numpy float64 reference path; total wall time {(time.perf_counter() - t0) / 60:.1f} min",
        "- protocol: bench/saturation.py's docstring. Each case fitted twice with the same box: the setting "
        "left out (every pixel taken at its value), and `saturation` at the clip level.",
        "",
        "Median |error| (um); d > 1 um and z > 1 px: the cases off by more than the single-particle test "
        "tolerances (z in pixel equivalents of the PI size, `system.dz_per_pixel`); structure: median of "
        "`mismatch[\"structure\"]` (about 1 for a model that explains the snippet); time: median seconds "
        "per fit (per frame for frames).",
        "",
        "| case | x | y | z | d | d > 1 um | z > 1 px | ok | structure | s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for level in args.levels:
        for given in (False, True):
            sel = [r for r in singles if r["level"] == level and r["given"] == given]
            clipped = int(np.median([r["clipped"] for r in sel]))
            label = (f"single, clipped at {level:g} of the peak (median {clipped} px), "
                     + ("`saturation` given" if given else "not given"))
            lines.append(summary_row(label, [r["err"] for r in sel], [r["ez_px"] for r in sel],
                                     [r["status"] for r in sel], [r["seconds"] for r in sel],
                                     f"{np.median([r['structure'] for r in sel]):.1f}"))
    for given in (False, True):
        sel = [r for r in frames if r["given"] == given]
        label = (f"{len(sel)} five-bubble frames, clipped at the 99.5th percentile, "
                 + ("`saturation` given" if given else "not given"))
        lines.append(summary_row(label, np.concatenate([r["err"] for r in sel]),
                                 np.concatenate([r["ez_px"] for r in sel]),
                                 [s for r in sel for s in r["status"]], [r["seconds"] for r in sel], "-"))
    lines += ["", "Per frame (|d error| um of each particle):", "",
              "| seed | saturated px | not given | `saturation` given |", "| ---: | ---: | --- | --- |"]
    for seed in args.frames:
        a, b = (next(r for r in frames if r["seed"] == seed and r["given"] == g) for g in (False, True))
        lines.append(_host.row(str(seed), str(a["clipped"]), " ".join(f"{v:.2f}" for v in a["err"][:, 3]),
                               " ".join(f"{v:.2f}" for v in b["err"][:, 3])))
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
