"""Isolated real PIs fitted on the frame turned by its one roll, and by the roll where each lies.

The fj_ipi frames' fringe direction turns with the row (``bench/roll_field.py``); ``ipicl fit
--roll auto`` turns a frame by one angle, the median over its PIs. Here every isolated PI of
detector score >= 0.5 (an overlap cluster of one, ``ipicl.frame.overlap_clusters`` with the
margin of ``bench/real_frames.py``) is fitted twice with ``ipicl.fit_particle`` (box uncertainty
3 px, ``box_reference="brightest"``, ``saturation=255``, ``ensemble=0``): on the frame turned by
``fringe_roll`` and on the frame turned by the angle that the frame's least-squares plane of PI
angles (``ipicl.detect.fringe_roll_field``) gives at the PI's centre. Lower residual (``mismatch["residual"]``,
the least-squares misfit share of the snippet's variance) and lower ``P_dia`` (minus the spectral
correlation) fit better. The plane is fitted to the same PIs' angles, so this says whether a
position-dependent roll explains the frames better, not how well one drawn from other PIs would.

Run from the repository root::

    PYTHONPATH=. python bench/roll_local.py [--data ../shared/data/fj_ipi] [--workers 2]
"""

import argparse
import datetime
import math
import os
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
from roll_field import SYSTEM  # noqa: E402

U_PX = 3.0
SATURATION = 255.0


def fit_turned(args):
    import ipicl
    from ipicl.frames_io import derotate, derotated_boxes, read_frame
    from ipicl.systemfile import load_system

    path, box, angle = args
    img = read_frame(path)
    moved = derotated_boxes([box], angle, img.shape, expand=True)[0]
    turned = derotate(img, angle, expand=True, saturation=SATURATION)
    fit = ipicl.fit_particle(turned, load_system(SYSTEM), moved, box_uncertainty_px=U_PX, ensemble=0,
                             box_reference="brightest", saturation=SATURATION)
    return fit.mismatch["residual"], fit.mismatch["diameter"], fit.status, fit.d


def main(argv=None):
    from ipicl.detect import _roll_at, detect, fringe_roll, fringe_roll_field
    from ipicl.frame import overlap_clusters
    from ipicl.frames_io import read_frame

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "fj_ipi")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "roll_local.md")
    args = ap.parse_args(argv)
    frames = sorted(args.data.glob("*.png"))
    if not frames:
        raise SystemExit(f"no frames (*.png) in {args.data}")
    jobs, meta = [], []
    for f in frames:
        img = read_frame(f)
        boxes = detect(img)
        roll = fringe_roll(img, boxes)
        field = fringe_roll_field(img, boxes)
        for cluster in overlap_clusters(boxes, U_PX + 4.0):
            b = boxes[cluster[0]]
            if len(cluster) != 1 or b.score < 0.5:
                continue
            local = _roll_at(field, img.shape, b.x_px, b.y_px)
            jobs += [(f, b, roll), (f, b, local)]
            meta.append((f.stem, b.x_px, b.y_px, math.degrees(roll), math.degrees(local)))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        res = list(ex.map(fit_turned, jobs))
    wall = time.perf_counter() - t0
    one, loc = res[0::2], res[1::2]
    r1, r2 = np.array([r[0] for r in one]), np.array([r[0] for r in loc])
    p1, p2 = np.array([r[1] for r in one]), np.array([r[1] for r in loc])
    off = np.abs(np.array([m[4] - m[3] for m in meta]))
    lines = [
        "# Isolated fj_ipi PIs: one roll per frame against the roll where each PI lies",
        "",
        f"- Date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- CPU: {_host.cpu_name()}; numpy {np.__version__}; {args.workers} processes, {wall:.0f} s wall for the fits",
        f"- Command: `{_host.command('roll_local.py', sys.argv[1:] if argv is None else argv)}`",
        f"- System: `{SYSTEM.relative_to(ROOT)}` (assumed set-up); fits: `fit_particle(turned frame, system, moved box, "
        f"box_uncertainty_px={U_PX:g}, ensemble=0, box_reference='brightest', saturation={SATURATION:g})`",
        "- One roll: `fringe_roll(frame, detect(frame))`; local: the frame's plane of PI angles "
        "(`fringe_roll_field(frame, detect(frame))`) at the PI's centre.",
        "",
        "| PIs | residual lower with the local roll | median residual, one roll -> local | "
        "P_dia lower with the local roll | median P_dia, one roll -> local | median change of the residual |",
        "|---|---|---|---|---|---|",
    ]
    for name, sel in (("all", np.ones(len(meta), bool)), ("local roll > 1 deg from the frame's", off > 1.0),
                      ("local roll within 1 deg of the frame's", off <= 1.0)):
        if sel.any():
            lines.append(f"| {name} ({sel.sum()}) | {int((r2[sel] < r1[sel]).sum())} | {np.median(r1[sel]):.4f} -> "
                         f"{np.median(r2[sel]):.4f} | {int((p2[sel] < p1[sel]).sum())} | {np.median(p1[sel]):.4f} -> "
                         f"{np.median(p2[sel]):.4f} | {np.median(r2[sel] - r1[sel]):+.4f} |")
    lines += ["", "| frame | col | row | one roll (deg) | local (deg) | residual | P_dia | d change (um) | status |",
              "|---|---|---|---|---|---|---|---|---|"]
    for m, a, b in zip(meta, one, loc):
        lines.append(f"| {m[0]} | {m[1]:.0f} | {m[2]:.0f} | {m[3]:.2f} | {m[4]:.2f} | {a[0]:.4f} -> {b[0]:.4f} | "
                     f"{a[1]:.3f} -> {b[1]:.3f} | {(b[3] - a[3]) * 1e6:+.2f} | {a[2]} / {b[2]} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
