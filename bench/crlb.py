"""Cramer-Rao bound of the table 1 protocol: the smallest median error any unbiased estimator reaches.

Usage: python bench/crlb.py [--n 200] [--noise-var 0.1 0.01] [--out bench/results/crlb.md]

For each particle of ``bench/table1.py`` (same seeds, so the same x, y, z, d draws), the Fisher
information of its noise-free image (normalised to max 1, as ``synth.add_noise`` does) under
white Gaussian noise of the given variance, by central differences of the float64 forward model
in x, y, z, d and, as nuisance parameters, gain and offset. Clipping to [0, 1] (the protocol's
``imnoise``) is a function of the unclipped data, so it can only remove information: the bound
holds for the clipped frames too. The median |error| of an efficient unbiased estimator is
estimated by drawing each particle's error from N(0, CRLB) (2000 draws per particle).

The bound is local: it does not see the fringe-branch ambiguity (neighbouring minima of the
likelihood one fringe-phase period apart in d, ~10 um apart in z), which only adds error.
"""

import argparse
import datetime
import os
import platform
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402
from table1 import PAPER  # noqa: E402

# central-difference steps (m) of x, y, z, d: far below the fringe period (0.36 um in d) and the
# PI's z per pixel (~60 um), far above float64 round-off of the rendered image
STEPS = np.array([2e-9, 2e-9, 20e-9, 1e-9])


def particle(seed):
    """The table 1 particle of ``seed``: truth (x, y, z, d), its window and the system."""
    from ipicl import presets, synth

    system = presets.bubble_tank()
    p = synth.random_particles(np.random.default_rng(seed), 1)
    col, row = system.to_pixels(p.x, p.y, p.z)
    d_px = system.d_pi(p.z[0]) / system.pixel_pitch
    win = 0.5 * d_px * 1.3 + 12
    n = int(2 * win) + 1
    window = (int(row[0] - win), int(col[0] - win), n, n)
    return system, np.array([p.x[0], p.y[0], p.z[0], p.d[0]]), window


def bound(seed):
    """CRLB standard deviations (m) of x, y, z, d per unit noise variance: gain/offset free and known."""
    import ipicl

    system, truth, window = particle(seed)

    def image(q):
        return ipicl.render(system, ipicl.Particles(*q), system.sensor_shape, window=window, backend="numpy")

    base = image(truth)
    scale = 1.0 / base.max()
    cols = []
    for k in range(4):
        dq = np.zeros(4)
        dq[k] = STEPS[k]
        cols.append(((image(truth + dq) - image(truth - dq)) * (scale / (2 * STEPS[k]))).ravel())
    jac = np.column_stack(cols + [(base * scale).ravel(), np.ones(base.size)])
    fisher = jac.T @ jac
    free = np.sqrt(np.diag(np.linalg.inv(fisher))[:4])
    known = np.sqrt(np.diag(np.linalg.inv(fisher[:4, :4])))
    return free, known


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--noise-var", type=float, nargs="+", default=[0.1, 0.01])
    parser.add_argument("--seed", type=int, default=20260, help="first seed, as bench/table1.py")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "crlb.md"))
    args = parser.parse_args()
    seeds = [args.seed + i for i in range(args.n)]
    with ProcessPoolExecutor(args.workers) as ex:
        res = list(ex.map(bound, seeds))
    free = np.array([r[0] for r in res])
    known = np.array([r[1] for r in res])
    rng = np.random.default_rng(0)
    lines = [
        "# Cramer-Rao bound of the table 1 protocol (bubble preset)",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('crlb.py', sys.argv[1:])}`",
        f"- host: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; forward model: numpy float64",
        f"- {args.n} particles of `bench/table1.py` (seeds {seeds[0]}-{seeds[-1]}), white Gaussian noise of the "
        "given variance on the image normalised to max 1",
        "",
        "Median |error| (um) of an efficient unbiased estimator (each particle's error drawn from its",
        "CRLB), and the median CRLB standard deviation. The paper's InvP +-1 px medians for comparison:",
        f"{', '.join(map(str, PAPER['InvP (+-1 px)']))} um (x, y, z, d).",
        "",
        "| noise variance | gain, offset | x | y | z | d | median sd z | median sd d |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for var in args.noise_var:
        for name, sd in (("fitted", free), ("known", known)):
            s = sd * np.sqrt(var) * 1e6
            err = np.abs(rng.normal(size=(s.shape[0], 2000, 1)) * s[:, None, :]).reshape(-1, 4)
            m = np.median(err, axis=0)
            med = np.median(s, axis=0)
            lines.append(f"| {var:g} | {name} | {m[0]:.3f} | {m[1]:.3f} | {m[2]:.2f} | {m[3]:.4f} | "
                         f"{med[2]:.2f} | {med[3]:.4f} |")
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
