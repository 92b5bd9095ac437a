"""Run time and peak memory of ``ipicl.fit_frame`` against particle count and source density.

Usage: python bench/scaling.py [--workers 2] [--noise-var 0.001] [--settings '{"polish": false}']
[--quick] [--seed 900] [--out-dir bench/results]

Frames of the table 2 protocol (``table2.make_frame``: bubble preset, d in [20, 300] um, z in
[1, 8] mm; boxes from the ground truth with +-1 px uniform errors, ``table2.truth_boxes``).
``synth.dense_frame`` fixes either n or the source density S, not both, so the frame is a square
drawn twice with the same seed: first with the side that gives the target S for the expected PI
area, then with the side that gives it for the PI area actually drawn (z and d do not depend on
the frame shape, only the positions do). The S of each frame is measured and reported.

(a) n = 10, 20, 50, 100, 200 at S = 0.27 (the frame grows with n); a power law t ~ n^a is fitted.
(b) n = 20 at S = 0.05, 0.1, 0.2, 0.3, 0.45, 0.6.
``--quick``: n = 10, 20 and S = 0.1, 0.3 only.

Each frame is fitted in a fresh worker process (one thread); its peak memory is the peak resident
set of the fit (``ru_maxrss`` after the fit, the peak reset through ``/proc/self/clear_refs`` just
before it) minus the resident set just before the fit. Writes scaling.md and scaling.png.
"""

import argparse
import datetime
import inspect
import json
import multiprocessing
import os
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import table2  # noqa: E402
import _host  # noqa: E402
from _host import cpu_name  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COUNTS, DENSITY = (10, 20, 50, 100, 200), 0.27
DENSITIES, COUNT = (0.05, 0.1, 0.2, 0.3, 0.45, 0.6), 20
QUICK_COUNTS, QUICK_DENSITIES = (10, 20), (0.1, 0.3)
OUTLIER_UM = 10.0


def expected_pi_area(system):
    """Mean PI disc area (px^2) over the depths ``synth.dense_frame`` draws from (uniform in z)."""
    from ipicl import synth

    z_range = inspect.signature(synth.dense_frame).parameters["z_range"].default
    z = np.linspace(*z_range, 2001)
    return float(np.mean(np.pi / 4 * (system.d_pi(z) / system.pixel_pitch) ** 2))


def square_side(system, n, density):
    """First guess of the frame side (px); ``fit_one`` corrects it for the PI area drawn."""
    return int(np.ceil(np.sqrt(n * expected_pi_area(system) / density)))


def _rss_kib():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise OSError("no VmRSS in /proc/self/status")


def _reset_peak():
    """Reset the kernel's peak RSS to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def fit_one(job):
    """Synthesise and fit one frame in this (fresh) process; timings and errors of the fit."""
    import ipicl
    from ipicl import presets, synth

    system = presets.bubble_tank()
    shape = (job["side"], job["side"])
    _, truth = table2.make_frame(system, job["n"], shape, job["seed"], job["noise_var"])
    area = synth.source_density(system, truth, shape) * shape[0] * shape[1]
    side = int(round(np.sqrt(area / job["target"])))
    shape = (side, side)
    img, truth = table2.make_frame(system, job["n"], shape, job["seed"], job["noise_var"])
    boxes = table2.truth_boxes(system, truth, shape, table2.box_errors(job["seed"], job["n"]), 1)
    # without the reset the peak would be the frame synthesis' when that is the larger one
    reset = _reset_peak()
    rss0 = _rss_kib()
    t0 = time.perf_counter()
    res = ipicl.fit_frame(img, system, boxes, box_uncertainty_px=1.0, **job["settings"])
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    P = res.particles
    d_err = np.abs(P.d - truth.d) * 1e6
    z_err = np.abs(P.z - truth.z) * 1e6
    return dict(job, shape=shape, density=synth.source_density(system, truth, shape), clusters=len(res.clusters),
                largest=max(len(c) for c in res.clusters), wall=wall, peak_mib=(peak - rss0) / 1024,
                peak_reset=reset, d_med=float(np.nanmedian(d_err)), z_med=float(np.nanmedian(z_err)),
                outliers=int(np.sum(~(d_err <= OUTLIER_UM))), failed=sum(s == "failed" for s in res.status))


def power_law(rows):
    """Exponent and prefactor of t = c n^a, least squares in log-log."""
    a, log_c = np.polyfit(np.log([r["n"] for r in rows]), np.log([r["wall"] for r in rows]), 1)
    return float(a), float(np.exp(log_c))


def table(rows):
    lines = ["| n | shape | target S | S | clusters | largest | s / frame | s / particle | peak MiB | median d err (um) | "
             "median z err (um) | d outliers | failed |",
             "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['n']} | {r['shape'][1]} x {r['shape'][0]} | {r['target']:g} | {r['density']:.3f} | {r['clusters']} | "
                     f"{r['largest']} | {r['wall']:.1f} | {r['wall'] / r['n']:.2f} | {r['peak_mib']:.1f} | "
                     f"{r['d_med']:.3f} | {r['z_med']:.2f} | {r['outliers']} / {r['n']} | {r['failed']} |")
    return lines


def plot(rows_a, rows_b, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    n = np.array([r["n"] for r in rows_a])
    t = np.array([r["wall"] for r in rows_a])
    ax1.plot(n, t, "o-", label=f"fit_frame, S = {DENSITY}")
    per_particle = t[n == 20][0] / 20
    ax1.plot([0, n.max()], [0, per_particle * n.max()], "--", color="grey", label="linear through n = 20")
    ax1.set_xlabel("particles per frame")
    ax1.set_ylabel("s / frame (one core)")
    ax1.set_xlim(left=0)
    ax1.set_ylim(0, 1.1 * max(t.max(), per_particle * n.max()))
    ax1.legend()
    ax2.plot([r["density"] for r in rows_b], [r["wall"] for r in rows_b], "o-", color="C1", label=f"n = {COUNT}")
    ax2.set_xlabel("measured source density S")
    ax2.set_ylabel("s / frame (one core)")
    ax2.set_ylim(0, 1.1 * max(r["wall"] for r in rows_b))
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.001)
    parser.add_argument("--settings", type=json.loads, default={}, help="JSON object of ipicl.fit_frame keywords")
    parser.add_argument("--quick", action="store_true", help="n = 10, 20 and S = 0.1, 0.3 only")
    parser.add_argument("--seed", type=int, default=900)
    parser.add_argument("--out-dir", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    from ipicl import presets

    system = presets.bubble_tank()
    counts, densities = (QUICK_COUNTS, QUICK_DENSITIES) if args.quick else (COUNTS, DENSITIES)
    specs = [("a", n, DENSITY) for n in counts] + [("b", COUNT, s) for s in densities]
    jobs = [dict(part=part, n=n, target=s, side=square_side(system, n, s), seed=args.seed + 10 * k,
                 noise_var=args.noise_var, settings=args.settings) for k, (part, n, s) in enumerate(specs)]
    t_start = time.perf_counter()
    # spawn and one task per child: a fresh interpreter per frame, so the peak RSS is that frame's;
    # the largest frames first keep the workers busy to the end
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.workers, mp_context=ctx, max_tasks_per_child=1) as ex:
        futures = {id(j): ex.submit(fit_one, j) for j in sorted(jobs, key=lambda j: -j["n"] * j["side"] ** 2)}
        rows = [futures[id(j)].result() for j in jobs]
    elapsed = time.perf_counter() - t_start
    rows_a = [r for r in rows if r["part"] == "a"]
    rows_b = [r for r in rows if r["part"] == "b"]
    a, c = power_law(rows_a)
    memory = ("peak RSS of the fit (ru_maxrss after it, reset through /proc/self/clear_refs just before it) "
              "minus the RSS just before it" if all(r["peak_reset"] for r in rows) else
              "ru_maxrss after the fit minus the RSS just before it; the peak could not be reset, so it "
              "includes the frame synthesis")
    lines = [
        "# Dense frames: run time and memory against particle count and source density (bubble preset)",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('scaling.py', sys.argv[1:])}`",
        f"- host: {cpu_name()}, {os.cpu_count()} cores, {args.workers} workers x 1 thread, one fresh process per "
        f"frame; total {elapsed / 60:.1f} min",
        f"- fit_frame settings: `{json.dumps(args.settings)}`; boxes: ground truth +-1 px (uniform), "
        "box_uncertainty_px 1",
        f"- noise variance {args.noise_var} (synth.add_noise): at the paper's 0.1 (standard deviation 0.32 of the "
        "brightest PI) dim particles vanish in the noise (bench/results/table2.md against table2_low_noise.md), "
        "so the errors would measure the noise, not the fit",
        "- square frames, side chosen for the target S from the PI area drawn for the seed; S below is measured",
        f"- memory: {memory}",
        "- d outliers: |d error| > 10 um; failed: status \"failed\" (box estimate kept)",
        "",
        f"## (a) particle count at S = {DENSITY} (target)",
        "",
        *table(rows_a),
        "",
        f"Power law fitted to (a): t = {c:.3g} s x n^{a:.2f} (exponent {a:.2f}; 1 is linear in n).",
        "",
        f"## (b) source density at n = {COUNT}",
        "",
        *table(rows_b),
    ]
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.md").write_text("\n".join(lines) + "\n")
    plot(rows_a, rows_b, out / "scaling.png")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
