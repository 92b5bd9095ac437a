"""Detection benchmark on the hand-labelled fj_ipi frames.

Precision, recall and F1 at a centre tolerance of 15 pixels (one-to-one Hungarian matching),
centre and radius errors of the matched PIs, per frame and overall, and run time per frame.
The defaults were chosen on frames 000000-000002 (the tuning split); frames 000003-000005 are
held out and reported apart. A second table scores the same detector on synthetic dense frames
(``ipicl.synth.dense_frame``) with known PI positions, and both tables also show the detector
without its second (re-search) pass. Writes bench/results/detection.md and overlay pictures
docs/img/detection_*.png.

Run from the repository root::

    PYTHONPATH=. python bench/detection.py
"""

import argparse
import datetime
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ipicl import presets, synth
from ipicl.detect import boxes_from_csv, detect, match_circles
from _host import cpu_name as _cpu_name

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "fj_ipi"
TOLERANCE_PX = 15.0
# Frames the defaults were chosen on; the others are held out.
TUNING = ("000000", "000001", "000002")
# Detector settings compared: the defaults and the defaults without the re-search pass.
VARIANTS = (("defaults", {}), ("without re-search (`research=None`)", {"research": None}))
# Synthetic frames: the bubble-tank set-up over a 1 mm deep sheet (PI radii 29-37 px, like the
# real frames), source density 0.3, two noise levels (variance in units of the frame maximum;
# 0.1 is the paper's), three seeds each.
SYNTH_SHAPE = (512, 512)
SYNTH_Z_M = (4.0e-3, 5.0e-3)
SYNTH_DENSITY = 0.3
SYNTH_NOISE_VAR = (0.01, 0.1)
SYNTH_SEEDS = (0, 1, 2)


def as_array(boxes):
    return np.array([[b.x_px, b.y_px, b.d_px / 2.0] for b in boxes]).reshape(-1, 3)


def frame_stats(det, gt):
    pairs = match_circles(det, gt, TOLERANCE_PX)
    tp = len(pairs)
    p = tp / len(det) if len(det) else 0.0
    r = tp / len(gt) if len(gt) else 0.0
    f1 = 2 * p * r / (p + r) if p + r else 0.0
    centre = np.hypot(*(det[pairs[:, 0], :2] - gt[pairs[:, 1], :2]).T) if tp else np.zeros(0)
    radius = det[pairs[:, 0], 2] - gt[pairs[:, 1], 2] if tp else np.zeros(0)
    return dict(n_gt=len(gt), n_det=len(det), tp=tp, p=p, r=r, f1=f1, centre=centre,
                radius=radius, pairs=pairs)


def prf(tp, n_det, n_gt):
    p = tp / max(n_det, 1)
    r = tp / max(n_gt, 1)
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def synthetic_rows():
    """Precision, recall and F1 of each variant on the synthetic frames, per noise level."""
    system = presets.bubble_tank()
    rows = []
    for var in SYNTH_NOISE_VAR:
        counts = {name: [0, 0, 0] for name, _ in VARIANTS}
        for seed in SYNTH_SEEDS:
            image, truth = synth.dense_frame(system, density=SYNTH_DENSITY, shape=SYNTH_SHAPE,
                                             seed=seed, z_range=SYNTH_Z_M, noise_var=var)
            col, row = system.to_pixels(truth.x, truth.y, truth.z, image.shape)
            r = 0.5 * np.atleast_1d(system.d_pi(truth.z)) / system.pixel_pitch
            gt = np.stack([col, row, r], axis=1)
            for name, kw in VARIANTS:
                det = as_array(detect(image, **kw))
                c = counts[name]
                c[0] += len(match_circles(det, gt, TOLERANCE_PX))
                c[1] += len(det)
                c[2] += len(gt)
        rows += [(var, name, *counts[name]) for name, _ in VARIANTS]
    return rows


def overlay(image, gt, det, pairs, path, max_side=800):
    """Ground truth (red, missed: bright red) vs detections (green, false: yellow), downscaled."""
    import imageio.v3 as iio
    from skimage.draw import circle_perimeter
    from skimage.transform import rescale

    img = np.asarray(image, float)
    # Square-root stretch up to a high percentile so that PIs near the noise floor show.
    top = max(np.percentile(img, 99.0), 1.0)
    grey = (np.clip(img / top, 0, 1) ** 0.5 * 255).astype(np.uint8)
    rgb = np.stack([grey] * 3, axis=-1)
    found_gt, true_det = set(pairs[:, 1]), set(pairs[:, 0])
    for j, (x, y, r) in enumerate(gt):
        colour = (255, 90, 90) if j in found_gt else (255, 0, 0)
        for dr in (0, 1):
            rr, cc = circle_perimeter(int(round(y)), int(round(x)), int(round(r)) + dr,
                                      shape=grey.shape)
            rgb[rr, cc] = colour
    for j, (x, y, r) in enumerate(det):
        colour = (0, 255, 0) if j in true_det else (255, 255, 0)
        for dr in (-3, -2):
            rr, cc = circle_perimeter(int(round(y)), int(round(x)), max(int(round(r)) + dr, 1),
                                      shape=grey.shape)
            rgb[rr, cc] = colour
    scale = min(1.0, max_side / max(rgb.shape[:2]))
    if scale < 1.0:
        rgb = (rescale(rgb / 255.0, scale, channel_axis=-1, anti_aliasing=True) * 255
               ).astype(np.uint8)
    iio.imwrite(path, rgb, optimize=True)


def main(argv=None):
    import imageio.v3 as iio

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "detection.md")
    ap.add_argument("--overlays", default="0,3", help="frame indices to draw, comma separated")
    args = ap.parse_args(argv)

    frames = sorted(args.data.glob("*.png"))
    if not frames:
        sys.exit(f"no frames under {args.data}")
    rows, all_c, all_r = [], [], []
    totals = dict(n_gt=0, n_det=0, tp=0, time=0.0)
    draw = {int(s) for s in args.overlays.split(",") if s}
    for i, png in enumerate(frames):
        image = iio.imread(png)
        gt = as_array(boxes_from_csv(png.with_suffix(".csv")))
        detect(image[:64, :64])  # warm-up (imports, FFT plans) outside the timing
        t0 = time.perf_counter()
        boxes = detect(image)
        dt = time.perf_counter() - t0
        det = as_array(boxes)
        s = frame_stats(det, gt)
        variants = [s] + [frame_stats(as_array(detect(image, **kw)), gt) for _, kw in VARIANTS[1:]]
        rows.append((png.stem, s, dt, variants))
        all_c.append(s["centre"])
        all_r.append(s["radius"])
        for k in ("n_gt", "n_det", "tp"):
            totals[k] += s[k]
        totals["time"] += dt
        if i in draw:
            overlay(image, gt[:, :3], det, s["pairs"],
                    ROOT / "docs" / "img" / f"detection_{png.stem}.png")

    P = totals["tp"] / max(totals["n_det"], 1)
    R = totals["tp"] / max(totals["n_gt"], 1)
    F = 2 * P * R / (P + R) if P + R else 0.0
    c, r = np.concatenate(all_c), np.concatenate(all_r)

    def fmt_err(c, r):
        return (f"{np.median(c):.2f} | {np.percentile(c, 90):.2f} | {np.median(r):+.2f} | "
                f"{np.median(np.abs(r)):.2f}")

    lines = [
        "# Detection benchmark (fj_ipi frames)",
        "",
        f"- Date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- CPU: {platform.processor() or platform.machine()}, "
        f"{_cpu_name()}; Python {platform.python_version()}, numpy {np.__version__}",
        f"- Command: `PYTHONPATH=. {Path(sys.executable).name} bench/detection.py`"
        " (from the repository root)",
        "- Detector: `ipicl.detect.detect(image)` with default settings (no system, no tuning "
        "per frame).",
        f"- Matching: one-to-one (Hungarian), centre tolerance {TOLERANCE_PX:g} px. "
        "Centre error: distance between matched centres; radius error: detected minus "
        "labelled radius (labels are hand-drawn circles).",
        "",
        "| frame | labelled | detected | matched | precision | recall | F1 | centre err median (px) "
        "| centre err p90 (px) | radius err median (px) | abs radius err median (px) | time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s, dt, _ in rows:
        err = fmt_err(s["centre"], s["radius"]) if s["tp"] else "- | - | - | -"
        lines.append(f"| {name} | {s['n_gt']} | {s['n_det']} | {s['tp']} | {s['p']:.3f} | "
                     f"{s['r']:.3f} | {s['f1']:.3f} | {err} | {dt:.2f} |")
    lines.append(f"| **all** | {totals['n_gt']} | {totals['n_det']} | {totals['tp']} | "
                 f"**{P:.3f}** | **{R:.3f}** | **{F:.3f}** | {fmt_err(c, r)} | "
                 f"{totals['time'] / len(rows):.2f} (mean) |")
    lines += ["", "## Tuning and held-out frames", "",
              f"Defaults chosen on frames {', '.join(TUNING)} (tuning); the others are held out.",
              "", "| detector | frames | labelled | detected | matched | precision | recall | F1 |",
              "|---|---|---|---|---|---|---|---|"]
    for v, (vname, _) in enumerate(VARIANTS):
        for split, keep in (("tuning", lambda n: n in TUNING),
                            ("held out", lambda n: n not in TUNING), ("all", lambda n: True)):
            sel = [x[3][v] for x in rows if keep(x[0])]
            tp, nd, ng = (sum(x[k] for x in sel) for k in ("tp", "n_det", "n_gt"))
            p, r, f = prf(tp, nd, ng)
            lines.append(f"| {vname} | {split} | {ng} | {nd} | {tp} | {p:.3f} | {r:.3f} | "
                         f"{f:.3f} |")
    lines += ["", "## Synthetic dense frames", "",
              f"`ipicl.synth.dense_frame(presets.bubble_tank(), density={SYNTH_DENSITY:g}, "
              f"shape={SYNTH_SHAPE}, z_range={SYNTH_Z_M}, noise_var=...)`, seeds "
              f"{', '.join(map(str, SYNTH_SEEDS))}; truth centres from `system.to_pixels`, radii "
              "from `system.d_pi(z)`; same matching.",
              "", "| noise variance | detector | true PIs | detected | matched | precision | recall "
              "| F1 |", "|---|---|---|---|---|---|---|---|"]
    for var, vname, tp, nd, ng in synthetic_rows():
        p, r, f = prf(tp, nd, ng)
        lines.append(f"| {var:g} | {vname} | {ng} | {nd} | {tp} | {p:.3f} | {r:.3f} | {f:.3f} |")
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
