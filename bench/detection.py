"""Detection benchmark on the hand-labelled fj_ipi frames.

Precision, recall and F1 at a centre tolerance of 15 pixels (one-to-one Hungarian matching),
centre and radius errors of the matched PIs, per frame and overall, and run time per frame.
The defaults were chosen on frames 000000-000002 (the tuning split); frames 000003-000005 are
held out and reported apart. A second table scores the same detector on synthetic bubble
frames (``ipicl.synth.dense_frame``): dense 512 x 512 frames over a 1 mm deep sheet, and the
frames of ``ipicl demo`` (6 bubbles, 320 x 256, 2-5 mm, system given), against the disc of
each bubble's brightest glare point (``ipicl.plots.pi_circles``), with the diameter error of
the matched PIs and the share found within the demo's 2 px (centre and diameter). Both tables
also show the detector without its second (re-search) pass, and, with ``--compare REV``, the
detector of git revision REV. Writes bench/results/detection.md and overlay pictures
docs/img/detection_*.png.

Run from the repository root::

    PYTHONPATH=. python bench/detection.py [--compare REV]
"""

import argparse
import datetime
import importlib.util
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ipicl import presets, synth
from ipicl.detect import boxes_from_csv, detect, fringe_roll, match_circles
from ipicl.frames_io import derotate, derotated_pixels
from ipicl.plots import pi_circles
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
# The frames of `ipicl demo` (ipicl/cli.py, _demo_fit): 6 bubbles over 2-5 mm on 320 x 256 px,
# noise mean 0.05, the system and depth range passed to the detector; seed 7 is the demo's.
DEMO_SHAPE = (256, 320)
DEMO_Z_M = (2.0e-3, 5.0e-3)
DEMO_N = 6
DEMO_SEEDS = (7, 8, 9, 10, 11, 12)
# The demo uses detected boxes only if every one is within this distance (centre and diameter).
DEMO_TOL_PX = 2.0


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


def load_revision(rev):
    """``detect`` of ``ipicl/detect.py`` at git revision ``rev`` (other modules as they are)."""
    src = subprocess.check_output(["git", "-C", str(ROOT), "show", f"{rev}:ipicl/detect.py"])
    path = Path("/tmp") / f"ipicl_detect_{rev.replace('/', '_')}.py"
    path.write_bytes(src)
    spec = importlib.util.spec_from_file_location(f"ipicl._detect_{abs(hash(rev))}", path)
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "ipicl"
    spec.loader.exec_module(module)
    return module.detect


def synthetic_frames():
    """(set name, noise variance, image, truth (K, 3) col/row/radius, detector keywords)."""
    system = presets.bubble_tank()
    out = []
    for var in SYNTH_NOISE_VAR:
        for seed in SYNTH_SEEDS:
            image, truth = synth.dense_frame(system, density=SYNTH_DENSITY, shape=SYNTH_SHAPE,
                                             seed=seed, z_range=SYNTH_Z_M, noise_var=var)
            out.append(("dense", var, image, pi_circles(system, truth, image.shape), {}))
        for seed in DEMO_SEEDS:
            image, truth = synth.dense_frame(system, n=DEMO_N, shape=DEMO_SHAPE, seed=seed,
                                             z_range=DEMO_Z_M, noise_var=var, noise_mean=0.05)
            out.append(("demo", var, image, pi_circles(system, truth, image.shape),
                        {"system": system, "z_range_m": DEMO_Z_M}))
    for frame in out:
        frame[3][:, 2] *= 0.5  # diameter -> radius
    return out


def synthetic_rows(variants):
    """Counts and diameter errors of each variant on the synthetic frames, per set and noise."""
    frames = synthetic_frames()
    rows = []
    for name in ("dense", "demo"):
        for var in SYNTH_NOISE_VAR:
            for vname, fn, kw in variants:
                tp = nd = ng = strict = 0
                dd = []
                for fname, fvar, image, gt, extra in frames:
                    if fname != name or fvar != var:
                        continue
                    det = as_array(fn(image, **extra, **kw))
                    pairs = match_circles(det, gt, TOLERANCE_PX)
                    d_err = 2.0 * (det[pairs[:, 0], 2] - gt[pairs[:, 1], 2])
                    c_err = np.hypot(*(det[pairs[:, 0], :2] - gt[pairs[:, 1], :2]).T)
                    tp, nd, ng = tp + len(pairs), nd + len(det), ng + len(gt)
                    strict += int(np.sum((c_err <= DEMO_TOL_PX) & (np.abs(d_err) <= DEMO_TOL_PX)))
                    dd.extend(d_err)
                rows.append((name, var, vname, tp, nd, ng, np.array(dd), strict))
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
    ap.add_argument("--compare", metavar="REV", default=None,
                    help="also score ipicl/detect.py of this git revision (e.g. a commit)")
    args = ap.parse_args(argv)

    variants = [(name, detect, kw) for name, kw in VARIANTS]
    if args.compare:
        variants.append((f"revision `{args.compare}` (defaults)", load_revision(args.compare), {}))
    frames = sorted(args.data.glob("*.png"))
    if not frames:
        sys.exit(f"no frames under {args.data}")
    rows, all_c, all_r, turned = [], [], [], []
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
        s["time"] = dt
        variants_stats = [s]
        for _, fn, kw in variants[1:]:
            fn(image[:64, :64], **kw)
            t0 = time.perf_counter()
            det_v = as_array(fn(image, **kw))
            variants_stats.append(dict(frame_stats(det_v, gt), time=time.perf_counter() - t0))
        rows.append((png.stem, s, dt, variants_stats))
        # the same detector on the frame turned by its fringe roll, labels moved with it
        # (derotate as `ipicl fit --roll` would if it detected after the turn)
        angle = fringe_roll(image, boxes)
        cols, rws = derotated_pixels(gt[:, 0], gt[:, 1], angle, image.shape, expand=True)
        det_t = as_array(detect(derotate(image, angle, expand=True)))
        turned.append((png.stem, angle, frame_stats(det_t, np.c_[cols, rws, gt[:, 2]])))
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
        f"- Host: {platform.node()}",
        f"- Command: `PYTHONPATH=. {Path(sys.executable).name} bench/detection.py"
        f"{''.join(' ' + a for a in (sys.argv[1:] if argv is None else argv))}`"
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
              "Time: mean seconds per frame, each variant timed in the same run.",
              "", "| detector | frames | labelled | detected | matched | precision | recall | F1 "
              "| time (s) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for v, (vname, _, _) in enumerate(variants):
        for split, keep in (("tuning", lambda n: n in TUNING),
                            ("held out", lambda n: n not in TUNING), ("all", lambda n: True)):
            sel = [x[3][v] for x in rows if keep(x[0])]
            tp, nd, ng = (sum(x[k] for x in sel) for k in ("tp", "n_det", "n_gt"))
            p, r, f = prf(tp, nd, ng)
            t = np.mean([x["time"] for x in sel])
            lines.append(f"| {vname} | {split} | {ng} | {nd} | {tp} | {p:.3f} | {r:.3f} | "
                         f"{f:.3f} | {t:.2f} |")
    tp, nd, ng = (sum(t[2][k] for t in turned) for k in ("tp", "n_det", "n_gt"))
    lines += ["", "## Frames turned by their fringe roll", "",
              "`detect(derotate(image, fringe_roll(image, boxes), expand=True))`, the labels moved "
              "with the turn (`derotated_pixels`): the cubic interpolation changes the grey-level "
              "statistics the detector relies on (quantisation step, pixel noise), which is why "
              "`ipicl fit --roll` detects on the frame as recorded and moves the boxes instead.", "",
              "| frame | roll (deg) | labelled | detected | matched | precision | recall | F1 |",
              "|---|---|---|---|---|---|---|---|"]
    for name, angle, st in turned:
        lines.append(f"| {name} | {np.degrees(angle):.2f} | {st['n_gt']} | {st['n_det']} | {st['tp']} | "
                     f"{st['p']:.3f} | {st['r']:.3f} | {st['f1']:.3f} |")
    p, r, f = prf(tp, nd, ng)
    lines.append(f"| **all** | | {ng} | {nd} | {tp} | **{p:.3f}** | **{r:.3f}** | **{f:.3f}** |")
    lines += ["", "## Synthetic bubble frames", "",
              "Truth: the disc of each bubble's brightest glare point, "
              "`ipicl.plots.pi_circles(system, truth, shape)` (what `ipicl demo` judges "
              "detections against); same matching. d error: detected minus true diameter of "
              f"the matched PIs. Within {DEMO_TOL_PX:g} px: share of the true PIs found with "
              f"centre and diameter both within {DEMO_TOL_PX:g} px (what `ipicl demo` needs to "
              "use the detected boxes).", "",
              f"- dense: `synth.dense_frame(presets.bubble_tank(), density={SYNTH_DENSITY:g}, "
              f"shape={SYNTH_SHAPE}, z_range={SYNTH_Z_M}, noise_var=...)`, seeds "
              f"{', '.join(map(str, SYNTH_SEEDS))}; `detect(image)`.",
              f"- demo: `synth.dense_frame(presets.bubble_tank(), n={DEMO_N}, shape={DEMO_SHAPE}, "
              f"z_range={DEMO_Z_M}, noise_var=..., noise_mean=0.05)`, seeds "
              f"{', '.join(map(str, DEMO_SEEDS))}; `detect(image, system, z_range_m={DEMO_Z_M})`.",
              "", "| frames | noise variance | detector | true PIs | detected | matched | precision "
              "| recall | F1 | d error median (px) | abs d error median (px) "
              f"| within {DEMO_TOL_PX:g} px |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, var, vname, tp, nd, ng, dd, strict in synthetic_rows(variants):
        p, r, f = prf(tp, nd, ng)
        derr = (f"{np.median(dd):+.1f} | {np.median(np.abs(dd)):.1f}" if dd.size else "- | -")
        lines.append(f"| {name} | {var:g} | {vname} | {ng} | {nd} | {tp} | {p:.3f} | {r:.3f} | "
                     f"{f:.3f} | {derr} | {strict / max(ng, 1):.2f} |")
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
