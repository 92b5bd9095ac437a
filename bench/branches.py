"""Which fringe branch the data prefer: the fit's, or the truth's (table 1 protocol).

Usage: python bench/branches.py [--n 200] [--workers 2] [--noise-var 0.1] [--out bench/results/branches.md]

The likelihood of a PI has minima one fringe-phase period apart in d (~0.36 um for the bubble
preset, with z moving ~10 um along the valley between them). For each particle of
``bench/table1.py`` (same seeds and +-1 px boxes), ``ipicl.fit_particle`` with default settings,
then a bounded local fit (BOBYQA, 120 evaluations) of the same residual started from the true
parameters, with d held within a third of a period of the truth: the best point of the truth's
own branch. Reported per branch offset of the fit (its d error in periods, rounded): how many
particles, and how the two residuals compare as a chi-square difference
``(f_fit - f_truth_branch) / f_fit * (n_pixels - 6)``. Positive: the fit missed a branch the data
prefer (a search failure); negative: the data prefer the fit's branch, and no search can find
the truth (the error is the noise's, at this noise reading).
"""

import argparse
import datetime
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402


def compare(args):
    seed, noise_var = args
    import ipicl
    from ipicl.fit import FitSettings, _fringe_period, _minimise, _Problem
    from table1 import make_case

    system, obs, truth, (col, row, d_px), err = make_case(seed, noise_var)
    box = ipicl.Box(col + err[0], row + err[1], d_px + err[2])
    fit = ipicl.fit_particle(obs, system, box, box_uncertainty_px=1.0)
    est, true = np.array([fit.x, fit.y, fit.z, fit.d]), np.array(truth)
    prob = _Problem(obs, system, box, 1.0, FitSettings())
    period = _fringe_period(system, true[3])
    lo, hi = prob.lower.copy(), prob.upper.copy()
    lo[3], hi[3] = max(lo[3], true[3] - period / 3), min(hi[3], true[3] + period / 3)
    p_true, f_true = _minimise(prob.p_residual, np.clip(true, lo, hi), lo, hi, "bobyqa", 120, 1e-4)
    f_fit = prob.p_residual(est)
    dchi2 = (f_fit - f_true) / f_fit * (prob.obs.size - 6)
    return (est - true)[3], period, dchi2, abs(p_true[3] - true[3])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=20260, help="first seed, as bench/table1.py")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "branches.md"))
    args = parser.parse_args()
    seeds = [args.seed + i for i in range(args.n)]
    with ProcessPoolExecutor(args.workers) as ex:
        res = np.array(list(ex.map(compare, [(s, args.noise_var) for s in seeds])))
    d_err, period, dchi2, d_true_branch = res.T
    offset = np.round(d_err / period).astype(int)
    lines = [
        "# Fringe branch of the fit against the truth's (table 1 protocol, bubble preset)",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('branches.py', sys.argv[1:])}`",
        f"- host: {_host.cpu_name()}, {os.cpu_count()} cores; forward model: numpy float64",
        f"- {args.n} particles of `bench/table1.py` (seeds {seeds[0]}-{seeds[-1]}), noise variance "
        f"{args.noise_var:g}, +-1 px boxes, `fit_particle` defaults",
        "",
        "dchi2 = chi-square of the fit minus that of the best point of the truth's branch: > 0 where "
        "the data prefer the truth's branch (the search missed it), < 0 where they prefer the fit's.",
        "",
        f"Median |d error| of the fits {np.median(np.abs(d_err)) * 1e6:.3f} um; median fringe period "
        f"{np.median(period) * 1e6:.3f} um; median |d error| of the truth's-branch fits "
        f"{np.median(d_true_branch) * 1e6:.4f} um.",
        "",
        "| branch offset of the fit | particles | fit's branch preferred (dchi2 < -1) | truth's preferred "
        "(dchi2 > 1) | truth's by dchi2 > 4 | median dchi2 | max dchi2 |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    groups = [(f"{k:+d}", offset == k) for k in range(-5, 6)]
    groups.append(("beyond +-5", np.abs(offset) > 5))
    for name, sel in groups:
        if not sel.any():
            continue
        c = dchi2[sel]
        lines.append(f"| {name} | {sel.sum()} | {(c < -1).sum()} | {(c > 1).sum()} | {(c > 4).sum()} | "
                     f"{np.median(c):.2f} | {c.max():.2f} |")
    lines.append(f"| all | {len(dchi2)} | {(dchi2 < -1).sum()} | {(dchi2 > 1).sum()} | {(dchi2 > 4).sum()} | "
                 f"{np.median(dchi2):.2f} | {dchi2.max():.2f} |")
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
