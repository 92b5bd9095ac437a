"""Wall time of one table-2 frame fitted on its own with ``fit_frame(..., workers=W)``, for one or
more checkouts of the code side by side.

Usage: python bench/latency.py [--code DIR ...] [--frames 10] [--scales 1 5] [--workers 2]
[--noise-var 0.001] [--system bubble_tank] [--out bench/results/latency.md]

Each (frame, box uncertainty) is fitted by every ``--code`` checkout (default: this one) in turn,
each in a fresh process that imports ``ipicl`` from that checkout, so the checkouts meet the
same machine load; the frames and boxes are those of ``bench/table2.py`` (its seeds, its box
error draws, its ``--system NAME[@DEG]``). This is the issue's latency measure: a user
waiting for one 20-particle frame, the clusters shared out to ``--workers`` processes. Reported per frame: each checkout's wall
seconds (process start-up excluded, worker start-up included) and the largest relative
difference of x, y, z, d against the first checkout (0 where the schedules give the same
answer); then the medians, their ratio and the frames within 30 s.
"""

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402


def child(seed, scale, workers, noise_var, spec):
    """Fit one frame of the system ``spec`` with the ``ipicl`` on ``sys.path``; print wall
    seconds and x, y, z, d as JSON."""
    import table2
    import ipicl

    system = table2.system_for(spec)
    img, truth = table2.make_frame(system, 20, table2.SHAPE, seed, noise_var)
    boxes = table2.truth_boxes(system, truth, table2.SHAPE, table2.box_errors(seed, 20), scale)
    t0 = time.perf_counter()
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=scale, workers=workers)
    wall = time.perf_counter() - t0
    p = res.particles
    d_err = np.abs(p.d - truth.d)
    print(json.dumps({"wall": wall, "xyzd": np.c_[p.x, p.y, p.z, p.d].tolist(),
                      "outliers": int(np.sum(d_err > 10e-6)), "source": str(Path(ipicl.__file__).parent)}))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--code", nargs="+", default=[str(ROOT)], help="checkouts to time (default: this one)")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--seed", type=int, default=700)
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 5.0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.001)
    parser.add_argument("--system", default="bubble_tank", help="NAME[@DEG], as bench/table2.py")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "latency.md"))
    args = parser.parse_args(argv)
    speed = [_host.speed_reference()]
    t_all = time.perf_counter()
    names = [_host.checkout_label(c) for c in args.code]
    rows, walls = [], {s: [[] for _ in args.code] for s in args.scales}
    for scale in args.scales:
        for f in range(args.frames):
            seed = args.seed + 10 * f
            got = [_host.run_in_checkout(c, __file__, ["--child", seed, scale, args.workers, args.noise_var,
                                                               args.system])
                   for c in args.code]
            ref = np.array(got[0]["xyzd"])
            diffs = [float(np.max(np.abs(np.array(g["xyzd"]) - ref) / np.abs(ref))) for g in got]
            for k, g in enumerate(got):
                walls[scale][k].append(g["wall"])
            rows.append(_host.row(str(seed), f"+-{scale:g} px", *(f"{g['wall']:.1f}" for g in got),
                            *(f"{d:.1e}" for d in diffs[1:]), " / ".join(str(g["outliers"]) for g in got)))
    speed.append(_host.speed_reference())
    num, others = ["---:"] * len(names), ["---:"] * (len(names) - 1)
    lines = ["# Latency: one table-2 frame at a time, clusters on worker processes", "",
             f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
             f"- command: `{_host.command('latency.py', sys.argv[1:] if argv is None else argv)}`",
             f"- host: {_host.cpu_name()}, {os.cpu_count()} cores; `fit_frame(..., workers={args.workers})`, "
             f"numpy float64 forward model; total {(time.perf_counter() - t_all) / 60:.1f} min",
             _host.speed_line(*speed),
             f"- {args.frames} frames x 20 particles (bench/table2.py seeds from {args.seed}), noise variance "
             f"{args.noise_var:g}, system {args.system}; each frame fitted by each checkout in turn, "
             "each in a fresh process",
             "- checkouts: " + ", ".join(f"`{n}` ({c})" for n, c in zip(names, args.code)), "",
             _host.row("frame", "box", *(f"{n} (s)" for n in names), *(f"max rel diff {n}" for n in names[1:]),
                 "d outliers"),
             _host.row("---:", "---", *num, *others, "---"), *rows, "",
             _host.row("box", *(f"{n} median (s)" for n in names), *(f"{n} / {names[0]}" for n in names[1:]),
                 "frames <= 30 s"),
             _host.row("---", *num, *others, "---")]
    for scale in args.scales:
        med = [float(np.median(w)) for w in walls[scale]]
        lines.append(_host.row(f"+-{scale:g} px", *(f"{m:.1f}" for m in med), *(f"{m / med[0]:.2f}" for m in med[1:]),
                         " / ".join(str(int(np.sum(np.array(w) <= 30.0))) for w in walls[scale])))
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "--child":
        child(int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), sys.argv[6])
    else:
        main()
