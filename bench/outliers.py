"""Table 2's diameter outliers: missed by the search, or preferred by the data?

Usage: python bench/outliers.py PARTICLES_CSV [--label inv1|inv5] [--out bench/results/table2_outliers.md]

``PARTICLES_CSV`` is a ``table2_particles.csv`` written by ``bench/table2.py``. For every particle
whose InvP diameter (``--label inv1``: the +-1 px boxes, ``inv5``: +-5 px) is off by more than 10 um,
its frame is rendered again (``table2.make_frame``, same seed, noise and brightness) and the
particle's likelihood is compared at its true parameters and at the fitted ones, with every other
particle of the frame in place at its true parameters and with its true field (the exact frame model
but for this one particle):

    delta_chi2 = (residual(truth) - residual(fit)) * sum((obs - mean(obs))^2) / noise_var

over the particle's snippet, its coupling (phase to the others' fields) fitted at both points
(``fit._Problem.p_residual``). ``delta_chi2 > 0``: the snippet is explained better by the wrong
diameter than by the truth, so no search over this likelihood can recover it (noise-limited at
this brightness); ``delta_chi2 < 0``: the truth is a better optimum the search did not find.
The noise variance is the CSV's (the frames clip intensities to [0, 1], so it is approximate
where a PI is saturated or dark).
"""

import argparse
import csv
import datetime
import os
import platform
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402
import table2  # noqa: E402


def classify(rows, label):
    """One dict per outlier of ``label`` among the CSV rows of one frame (all rows of that seed)."""
    from ipicl.fit import FitSettings, _Problem, snippet_window
    from ipicl.frame import _background

    r0 = rows[0]
    # CSVs written before table2.py's --system are of the bubble preset
    system = table2.system_for(r0.get("system", "bubble_tank"))
    shape = (int(r0["rows"]), int(r0["cols"]))
    seed, noise_var = int(r0["seed"]), float(r0["noise_var"])
    if r0["brightness"] != "physical" or not noise_var > 0:
        raise ValueError(f"frame {seed}: brightness must be 'physical' (the others' true fields are rendered as is) "
                         f"and noise_var > 0, got {r0['brightness']!r} and {noise_var}")
    img, truth = table2.make_frame(system, len(rows), shape, seed, noise_var, r0["brightness"])
    scale = 1 if label == "inv1" else 5
    boxes = table2.truth_boxes(system, truth, shape, table2.box_errors(seed, len(rows)), scale)
    st = FitSettings()
    out = []
    for r in rows:
        i = int(r["particle"])
        t = np.array([truth.x[i], truth.y[i], truth.z[i], truth.d[i]])
        if not np.allclose(t, [float(r[k]) for k in "xyzd"], rtol=1e-7, atol=0):
            raise ValueError(f"frame {seed}: particle {i} of the CSV is not the one make_frame renders")
        fitted = np.array([float(r[f"{label}_{k}"]) for k in "xyzd"])
        if not abs(fitted[3] - t[3]) > 10e-6:
            continue
        window = snippet_window(shape, boxes[i], float(scale))
        others = [j for j in range(len(rows)) if j != i]
        bg = _background(system, shape, window, truth[others], st)
        prob = _Problem(img, system, boxes[i], float(scale), st, background=bg, window=window)
        total = float(((prob.obs - prob.obs.mean()) ** 2).sum())
        f_true, f_fit = prob.p_residual(t), prob.p_residual(fitted)
        out.append(dict(seed=seed, particle=i, d=t[3] * 1e6, z=t[2] * 1e3, ioa=float(r["ioa"]),
                        status=r[f"{label}_status"], err=(fitted[3] - t[3]) * 1e6, f_true=f_true, f_fit=f_fit,
                        dchi2=(f_true - f_fit) * total / noise_var, pixels=prob.obs.size))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("csv")
    parser.add_argument("--label", choices=("inv1", "inv5"), default="inv1")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "table2_outliers.md"))
    args = parser.parse_args()
    frames = {}
    with open(args.csv, newline="") as fh:
        for r in csv.DictReader(fh):
            frames.setdefault(r["seed"], []).append(r)
    found = [o for rows in frames.values() for o in classify(sorted(rows, key=lambda r: int(r["particle"])),
                                                             args.label)]
    limited = [o for o in found if o["dchi2"] > 0]
    box = "+-1 px" if args.label == "inv1" else "+-5 px"
    lines = [
        f"# Table 2 outliers ({box} boxes): missed by the search, or preferred by the data?",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('outliers.py', sys.argv[1:])}`",
        f"- host: {platform.machine()}, {_host.cpu_name()}, {os.cpu_count()} cores; forward model: numpy float64",
        f"- {len(found)} particles with |d error| > 10 um in {len(frames)} frames; the likelihood of each at its "
        "truth and at its fit, every other particle at its truth (see the script's docstring)",
        f"- noise-limited (delta chi2 > 0, the data prefer the fit): **{len(limited)} of {len(found)}**; "
        f"missed by the search (delta chi2 < 0): {len(found) - len(limited)}",
        "",
        "| frame | particle | d (um) | z (mm) | IoA | status | d error (um) | residual truth | residual fit "
        "| delta chi2 | pixels |",
        "| ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for o in sorted(found, key=lambda o: -o["dchi2"]):
        lines.append(f"| {o['seed']} | {o['particle']} | {o['d']:.1f} | {o['z']:.2f} | {o['ioa']:.2f} | {o['status']} "
                     f"| {o['err']:+.1f} | {o['f_true']:.5f} | {o['f_fit']:.5f} | {o['dchi2']:+.1f} | {o['pixels']} |")
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
