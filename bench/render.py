"""Render benchmark: time per frame for OpenCL single, OpenCL double and the numpy reference.

Usage: python bench/render.py [--repeat N] [--out bench/results/render.md]

Frames of 1280 x 1024 with 20, 100 and 500 tracers and 100 emitter pairs (PI diameters
15-120 px), and a 2048 x 2048 frame, all rendered side by side in one run. The achieved rate
counts the complex multiply-adds the model needs (pixels inside each emitter's footprint times
the aperture terms) and is compared with numpy's complex64 matrix product measured in the same
run, the practical ceiling of this machine. Every per-frame cost is inside the timing: emitter
geometry, 1-D factor tables, tile binning, transfers.
"""

import argparse
import datetime
import platform
import sys
import time
from pathlib import Path

import numpy as np

import ipicl
from ipicl import _cl, presets
from ipicl.render import footprints

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import _host  # noqa: E402


def scene(system, shape, n_emitters, rng, pairs=False):
    """Tracers (or pairs 100 um apart along x) with PI diameters uniform in 15-120 px."""
    z_lo = system.z_from_d_pi(15 * system.pixel_pitch)
    z_hi = system.z_from_d_pi(120 * system.pixel_pitch)
    n = n_emitters // 2 if pairs else n_emitters
    z = rng.uniform(z_lo, z_hi, n)
    col = rng.uniform(0, shape[1] - 1, n)
    row = rng.uniform(0, shape[0] - 1, n)
    x, y = system.from_pixels(col, row, z, shape)
    amp = np.exp(2j * np.pi * rng.random(n))
    if pairs:
        x = np.concatenate([x - 50e-6, x + 50e-6])
        y, z, amp = (np.concatenate([v, v]) for v in (y, z, amp))
    return ipicl.Tracers(x, y, z, amp)


def useful_macs(system, tracers, shape, terms=10):
    """Complex multiply-adds the model needs: footprint pixels inside the frame times terms."""
    col, row, rc, rr = footprints(system, tracers.emitters(system), shape)
    rows = np.arange(shape[0])
    total = 0
    for c, r, a, b in zip(col, row, rc, rr):
        dy = (rows - r) / b
        hw = a * np.sqrt(np.clip(1 - dy * dy, 0, None))
        lo = np.clip(np.ceil(c - hw), 0, shape[1])
        hi = np.clip(np.floor(c + hw) + 1, 0, shape[1])
        total += np.sum(np.where(np.abs(dy) < 1, np.maximum(hi - lo, 0), 0))
    return total * terms


def gemm_rate(n=1024, repeat=3):
    a = (np.random.default_rng(0).standard_normal((n, n)) + 1j).astype(np.complex64)
    a @ a
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    return n ** 3 / best


def time_call(fn, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.min(times))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "render.md"))
    args = parser.parse_args(argv)

    system = presets.bubble_tank()
    queue = _cl.get_queue()
    fp64 = _cl.has_fp64(queue.device)
    rng = np.random.default_rng(12345)
    cases = [
        ("1280x1024, 20 tracers", (1024, 1280), 20, False),
        ("1280x1024, 100 tracers", (1024, 1280), 100, False),
        ("1280x1024, 100 emitter pairs", (1024, 1280), 200, True),
        ("1280x1024, 500 tracers", (1024, 1280), 500, False),
        ("2048x2048, 500 tracers", (2048, 2048), 500, False),
    ]
    gemm = gemm_rate()
    rows = []
    for label, shape, n, pairs in cases:
        tr = scene(system, shape, n, rng, pairs)
        macs = useful_macs(system, tr, shape)
        single = time_call(lambda: ipicl.render(system, tr, shape, precision="single", queue=queue), args.repeat)
        double = (time_call(lambda: ipicl.render(system, tr, shape, precision="double", queue=queue), args.repeat)
                  if fp64 else (float("nan"),) * 2)
        ref = time_call(lambda: ipicl.render(system, tr, shape, backend="numpy"), max(3, args.repeat // 5))
        rows.append((label, macs, single, double, ref))

    dev = queue.device
    lines = [
        "# Render benchmark",
        "",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- command: `{_host.command('render.py', argv if argv is not None else sys.argv[1:])}`",
        f"- OpenCL device: {dev.name.strip()} ({dev.platform.name.strip()} {dev.platform.version.strip()}), "
        f"{dev.max_compute_units} compute units",
        f"- host: {platform.processor() or platform.machine()}, Python {platform.python_version()}, numpy {np.__version__}",
        f"- numpy complex64 matmul (1024^3) in the same run: {gemm / 1e9:.1f} G complex multiply-adds/s",
        "",
        "Median (min) wall time per frame, all per-frame work included. MACs: complex multiply-adds the",
        "model needs (footprint pixels x 10 aperture terms); rate = MACs / median single-precision time.",
        "",
        "| frame | M MACs | OpenCL single (ms) | OpenCL double (ms) | numpy float64 (ms) | single vs numpy | single G MAC/s | % of GEMM |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for label, macs, single, double, ref in rows:
        rate = macs / single[0]
        lines.append(
            f"| {label} | {macs / 1e6:.1f} | {single[0] * 1e3:.1f} ({single[1] * 1e3:.1f}) | "
            f"{double[0] * 1e3:.1f} ({double[1] * 1e3:.1f}) | {ref[0] * 1e3:.1f} ({ref[1] * 1e3:.1f}) | "
            f"{ref[0] / single[0]:.1f}x | {rate / 1e9:.2f} | {100 * rate / gemm:.0f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
