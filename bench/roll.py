"""How well ``ipicl.detect.fringe_roll`` reads a rolled camera's fringe angle: its spectral-peak
method against the gradient structure tensor, side by side on the same frames.

Usage: python bench/roll.py [--frames 6] [--data ../shared/data/fj_ipi] [--out bench/results/roll.md]

Rendered frames (ground truth): for each optical system, ``--frames`` dense frames
(``synth.dense_frame``, 12 particles on 400 x 400 px, noise variance 0.001, seeds 0...) and as
many one-particle frames (160 x 160 px, noise variance 0.003 over a mean of 0.05, as the
fixtures of tests/test_pipeline.py), each turned by a roll drawn uniformly in [-10, 10] deg
(``frames_io.derotate`` by minus the roll). Systems: the bubble preset with table 2's draws (z
in 1-8 mm, d in 20-300 um: many PIs' fringes are past the Nyquist limit) and one-particle
frames at z 2-2.8 mm, d 60-250 um (the test fixtures); the droplet preset turned to 60 deg
(at its own 90 deg a droplet in air has one glare point and no fringes) with the same draws;
the fj_ipi system file at z 20-35 mm, d 20-220 um (fringes below the Nyquist limit; PIs of
50-80 px like the recorded ones), one-particle frames at z 20-25 mm. The angle is read on the true boxes, moved with the
turn, and on ``detect``'s boxes of the turned frame. Real frames (no ground truth for the
roll, but one camera): the fj_ipi frames' angles from ``detect``'s boxes, whose spread over the
six frames bounds the error of each method from above.
"""

import argparse
import dataclasses
import datetime
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402
from ipicl import Box, presets, synth, systemfile  # noqa: E402
from ipicl.detect import detect, fringe_roll  # noqa: E402
from ipicl.frames_io import derotate, original_pixels  # noqa: E402

METHODS = ("spectrum", "tensor")
# label: (system, dense frames' (z_range, d_range), one-particle frames' (z_range, d_range)), metres
SYSTEMS = {
    "bubble_tank": (presets.bubble_tank, ((1e-3, 8e-3), (20e-6, 300e-6)), ((2e-3, 2.8e-3), (60e-6, 250e-6))),
    "single_lens@60deg": (lambda: dataclasses.replace(presets.single_lens(), scattering_angle=math.radians(60.0)),
                          ((1e-3, 8e-3), (20e-6, 300e-6)), ((2e-3, 2.8e-3), (60e-6, 250e-6))),
    "fj_ipi.toml": (lambda: systemfile.load_system(ROOT / "ipicl" / "data" / "systems" / "fj_ipi.toml"),
                    ((20e-3, 35e-3), (20e-6, 220e-6)), ((20e-3, 25e-3), (20e-6, 220e-6))),
}


def read(image, boxes, method):
    """The angle (deg) ``method`` reads, NaN where it finds no PI to read it on."""
    try:
        return math.degrees(fringe_roll(image, boxes, method=method))
    except ValueError:
        return math.nan


def rendered(system, kind, seed, z_range, d_range):
    """(frame, PI columns, rows, diameters (px), shape) of one rendered frame of ``kind``
    ('dense' or 'single')."""
    if kind == "dense":
        shape = (400, 400)
        img, truth = synth.dense_frame(system, n=12, shape=shape, seed=seed, z_range=z_range, d_range=d_range,
                                       noise_var=0.001)
    else:
        shape = (160, 160)
        img, truth = synth.dense_frame(system, n=1, shape=shape, seed=seed, z_range=z_range, d_range=d_range,
                                       noise_var=0.003, noise_mean=0.05, overlap=False)
    col, row = system.to_pixels(truth.x, truth.y, truth.z, shape)
    d_px = system.d_pi(truth.z) / system.pixel_pitch
    return img, col, row, d_px, shape


def rendered_errors(frames):
    """{(system, kind, boxes): {method: errors (deg)}} over the rolled rendered frames."""
    out = {}
    for name, (make, *draws) in SYSTEMS.items():
        system = make()
        for kind, (z_range, d_range) in zip(("dense", "single"), draws):
            for seed in range(frames):
                roll = np.random.default_rng([20261225, seed]).uniform(-10.0, 10.0)
                img, col, row, d_px, shape = rendered(system, kind, seed, z_range, d_range)
                turned = derotate(img, -math.radians(roll))
                c, r = original_pixels(col, row, math.radians(roll), shape)
                sets = {"true": [Box(a, b, d) for a, b, d in zip(c, r, d_px)], "detected": detect(turned)}
                for which, boxes in sets.items():
                    for method in METHODS:
                        err = read(turned, boxes, method) - roll
                        out.setdefault((name, kind, which), {}).setdefault(method, []).append(err)
    return out


def real_angles(data):
    """{frame: {method: angle (deg)}} on the fj_ipi frames, {} where they are absent."""
    import imageio.v3 as iio

    out = {}
    for png in sorted(Path(data).glob("*.png")):
        img = iio.imread(png).astype(float)
        if img.ndim == 3:
            img = img[..., :3].mean(axis=-1)
        boxes = detect(img)
        out[png.stem] = {method: read(img, boxes, method) for method in METHODS}
    return out


def stats(errors):
    """'median |e| / p90 |e| / max |e| (failed)' of the errors (deg); NaN counts as failed."""
    e = np.abs(np.asarray(errors, float))
    ok = e[np.isfinite(e)]
    failed = int(e.size - ok.size)
    if not ok.size:
        return f"- ({failed} failed)"
    text = f"{np.median(ok):.2f} / {np.percentile(ok, 90):.2f} / {ok.max():.2f}"
    return text + (f" ({failed} failed)" if failed else "")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=6, help="rendered frames per system and kind")
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "fj_ipi"),
                        help="folder of the fj_ipi PNG frames (skipped where absent)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "roll.md"))
    args = parser.parse_args(argv)

    t0 = time.process_time()
    errors = rendered_errors(args.frames)
    real = real_angles(args.data) if Path(args.data).is_dir() else {}
    lines = [
        "# Fringe roll: spectral peaks against the structure tensor",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('roll.py', sys.argv[1:] if argv is None else argv)}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores; "
        f"{time.process_time() - t0:.0f} s CPU",
        "- methods: `fringe_roll(image, boxes, method=...)`; `auto` (the default) is `spectrum`, and "
        "`tensor` where no PI shows 3 fringes",
        "",
        "Rendered frames, roll drawn in [-10, 10] deg: |read - true| (deg), median / p90 / max over "
        f"{args.frames} frames; failed: no PI shows 3 fringes (`auto` then reads the tensor).",
        "",
        _host.row("system", "frames", "boxes", *METHODS),
        _host.row("---", "---", "---", *("---:" for _ in METHODS)),
    ]
    for (name, kind, which), per in errors.items():
        lines.append(_host.row(name, kind, which, *(stats(per[m]) for m in METHODS)))
    if real:
        lines += ["", f"Real frames (`{Path(args.data).name}`, detect's boxes): the angle (deg) each method "
                  "reads; one camera, so the spread over the frames bounds the error.", "",
                  _host.row("frame", *METHODS), _host.row("---", *("---:" for _ in METHODS))]
        for frame, per in real.items():
            lines.append(_host.row(frame, *(f"{per[m]:.2f}" for m in METHODS)))
        for label, fn in (("mean", np.nanmean), ("std over frames", np.nanstd)):
            lines.append(_host.row(f"**{label}**", *(f"{fn([per[m] for per in real.values()]):.2f}"
                                                   for m in METHODS)))
    else:
        lines += ["", f"Real frames: none found under `{args.data}`."]
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
