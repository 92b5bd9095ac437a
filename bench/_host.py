"""What the benchmark tables say about the machine they ran on."""

import platform
from pathlib import Path


def cpu_name():
    """The CPU model from /proc/cpuinfo, else what platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def command(script, argv):
    """The shell command that re-runs ``script`` with ``argv``, quoted as a shell would need it."""
    import shlex

    return shlex.join(["python", f"bench/{script}", *argv])


def write_markdown(path, lines):
    """Write ``lines`` as the Markdown file ``path`` (its folder made if needed) and echo them."""
    from pathlib import Path as _Path

    text = "\n".join(lines) + "\n"
    _Path(path).parent.mkdir(parents=True, exist_ok=True)
    _Path(path).write_text(text)
    print(text)


def row(*cells):
    """One Markdown table row."""
    return "| " + " | ".join(cells) + " |"


def checkout_label(code):
    """The checkout's commit (short hash, ``+`` for uncommitted changes), else its folder's name."""
    import subprocess

    try:
        rev = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return Path(code).resolve().name
    return rev + ("+" if dirty else "")


def run_in_checkout(code, script, args):
    """Run ``python script args...`` in a fresh process that imports ``ipicl`` from the checkout
    ``code``; the last line it prints is JSON with a ``source`` key (the folder of the ``ipicl``
    it imported), checked against ``code``. Returns that JSON as a dict."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(Path(code).resolve()))
    out = subprocess.run([sys.executable, str(script), *map(str, args)], env=env, capture_output=True, text=True,
                         check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(res["source"]).resolve() != (Path(code).resolve() / "ipicl"):
        raise RuntimeError(f"the child imported ipicl from {res['source']}, not from {code}")
    return res


def speed_reference(blocks=9, repeats=500):
    """Milliseconds one thread takes for a fixed numpy workload shaped like the fits' inner loop
    (complex Gaussian tables, a small complex matrix product, a taper, an accumulation, a real
    FFT of a snippet): the fastest of ``blocks`` blocks of ``repeats``, per repeat.

    The same fits on this host took 1.3 times longer on one day than on another (table-2 frame
    700 at +-5 px by ``bench/latency.py`` with checkout 43b186c: 40.1 s on 2026-12-18, 29.9 s on
    2026-12-20, the estimates identical to the last digit), and this
    number itself moved between 0.08 and 0.14 ms within minutes on 2026-12-20: seconds measured
    in different runs are comparable only next to it, taken at the start and the end of each
    run, and side-by-side ratios (``bench/latency.py --code A B``) remain the measure of a
    change. It uses numpy alone, not ``ipicl``, so a change to the code under test cannot move it.
    """
    import time

    import numpy as np
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    q = (1.0 + rng.random(10)) + 1j * rng.random(10)
    c = rng.random(10) + 1j * rng.random(10)
    u = np.linspace(-1.0, 1.0, 72)
    rows = rng.random((64, 10)) + 1j * rng.random((64, 10))
    taper = np.clip(1.5 - np.hypot(*np.meshgrid(np.linspace(-1, 1, 72), np.linspace(-1, 1, 64))), 0.0, 1.0)
    snippet = rng.random((128, 128))
    acc = np.zeros((64, 72), complex)
    best = np.inf
    with threadpool_limits(limits=1):
        for _ in range(blocks):
            t0 = time.perf_counter()
            for _ in range(repeats):
                t = np.multiply(q[:, None], -(u * u))
                np.exp(t, out=t)
                t *= c[:, None]
                f = rows @ t
                f *= taper
                acc += f
                np.fft.rfft2(snippet)
            best = min(best, (time.perf_counter() - t0) / repeats)
    return best * 1e3


def speed_line(start_ms, end_ms):
    """The header line reporting :func:`speed_reference` at a run's start and end."""
    return (f"- host speed: reference workload {start_ms:.3f} ms at the start, {end_ms:.3f} ms at the end "
            "(one thread, lower is faster; `bench/_host.py:speed_reference`, to compare seconds across runs)")
