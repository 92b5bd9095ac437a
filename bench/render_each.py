"""Batched candidate renders: ``ipicl.render_each`` against one ``ipicl.render`` call per candidate.

Usage: python bench/render_each.py [--repeat 7] [--out bench/results/render_each.md]

What the fit's grids and scans ask for: B candidate bubbles (d 50-250 um, near one position, so
their PIs share one window of a frame of the bubble preset), each rendered alone on that window,
by the float64 numpy path. Both ways are timed side by side in one run (median of ``--repeat``
runs, each with fresh glare-point memos), and their images compared (largest relative L2
difference over the candidates).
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

import ipicl  # noqa: E402
from ipicl import presets  # noqa: E402
from ipicl.scattering.geometric import _trace_rays_memo  # noqa: E402
from ipicl.scattering.glare import _emitter_table_memo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402

CASES = [(b, w, mode) for w in (60, 120) for b in (10, 60, 160) for mode in ("intensity", "field")]


def candidates(system, b, z, rng):
    x0, y0 = system.from_pixels(640.0, 512.0, z)
    return ipicl.Particles(x0 + rng.normal(0, 3e-6, b), y0 + rng.normal(0, 3e-6, b),
                           z + rng.normal(0, 20e-6, b), rng.uniform(50e-6, 250e-6, b))


def timed(fn, repeat):
    times = []
    for _ in range(repeat):
        _emitter_table_memo.cache_clear()
        _trace_rays_memo.cache_clear()
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "render_each.md"))
    args = parser.parse_args()
    system = presets.bubble_tank()
    rng = np.random.default_rng(1)
    lines = [
        "# Batched candidate renders (`ipicl.render_each`) against one `render` call each",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('render_each.py', sys.argv[1:])}`",
        f"- host: {_host.cpu_name()}, Python {platform.python_version()}, numpy {np.__version__}; one thread",
        "- B candidate bubbles, d 50-250 um, centres within a few um of one point at z chosen so that the "
        "PI fills the window; float64 numpy path; median of "
        f"{args.repeat} runs, glare-point memos cleared before each",
        "",
        "| candidates | window (px) | mode | one render each (ms) | render_each (ms) | speed-up | "
        "max rel. L2 difference |",
        "| ---: | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for b, w, mode in CASES:
        # the PI diameter matches the window: d_PI(z) = 0.8 w pixels
        z = float(system.z_from_d_pi(0.8 * w * system.pixel_pitch))
        scene = candidates(system, b, z, rng)
        window = (512 - w // 2, 640 - w // 2, w, w)
        t_loop, loop = timed(lambda: np.array([ipicl.render(system, scene[i], mode=mode, window=window,
                                                            backend="numpy") for i in range(b)]), args.repeat)
        t_each, each = timed(lambda: ipicl.render_each(system, scene, mode=mode, window=window), args.repeat)
        diff = max(float(np.linalg.norm(e - o) / np.linalg.norm(o)) for e, o in zip(each, loop))
        lines.append(f"| {b} | {w} x {w} | {mode} | {t_loop * 1e3:.1f} | {t_each * 1e3:.1f} | "
                     f"{t_loop / t_each:.2f} | {diff:.1e} |")
    _host.write_markdown(args.out, lines)


if __name__ == "__main__":
    main()
