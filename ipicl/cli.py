"""The ``ipicl`` command line: one entry point, subcommands.

Run ``ipicl --help`` or ``ipicl SUBCOMMAND --help``.
"""

import argparse
import sys
import time
from importlib import resources
from pathlib import Path


from . import _cl, presets
from .io import read_table, save_png

__all__ = ["main"]


def _data_path(name):
    res = resources.files("ipicl") / "data" / name
    return Path(str(res))


def _device_line(queue):
    if queue is None:
        return "numpy float64 reference (IPICL_OPENCL=0)"
    d = queue.device
    return f"{d.name.strip()} on {d.platform.name.strip()} (fp64: {'yes' if _cl.has_fp64(d) else 'no'})"


def _queue_or_none(device):
    if not _cl.opencl_enabled():
        return None
    return _cl.get_queue(None, device)


def cmd_info(args):
    """Print the OpenCL platforms and devices, which one is used and how to choose another."""
    print(f"ipicl {__import__('ipicl').__version__}")
    if not _cl.opencl_enabled():
        print("OpenCL: turned off (IPICL_OPENCL=0); every call uses the numpy float64 reference path")
        return 0
    rows = _cl.describe_devices()
    if not rows:
        print("OpenCL: no device found. Install a driver, or: python -m pip install pocl-binary-distribution")
        return 1
    print("OpenCL devices:")
    for i, platform, name, kind, units, fp64 in rows:
        print(f"  [{i}] {name}  ({kind}, {units} compute units, fp64: {'yes' if fp64 else 'no'})  platform: {platform}")
    try:
        q = _cl.get_queue(None, args.device)
        print(f"used: {_device_line(q)}")
    except _cl.OpenCLUnavailable as exc:
        print(f"used: none ({exc})")
        return 1
    print("choose another: --device INDEX on any subcommand, or PYOPENCL_CTX='PLATFORM:DEVICE' "
          "(e.g. PYOPENCL_CTX=0:0); IPICL_OPENCL=0 selects the numpy reference path")
    return 0


def cmd_demo(args):
    """Render the bundled dense tracer frame (1280 x 1024) to a PNG."""
    import ipicl

    table = read_table(_data_path("demo_tracers.csv"), ["x", "y", "z", "amplitude_re", "amplitude_im"])
    scene = ipicl.Tracers(table["x"], table["y"], table["z"], table["amplitude_re"] + 1j * table["amplitude_im"])
    system = presets.bubble_tank()
    shape = (1024, 1280)
    queue = _queue_or_none(args.device)
    backend = "numpy" if queue is None else "opencl"
    ipicl.render(system, scene, shape, precision=args.precision, queue=queue, backend=backend)
    t0 = time.perf_counter()
    img = ipicl.render(system, scene, shape, precision=args.precision, queue=queue, backend=backend)
    seconds = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_png(out, img)
    print(f"device: {_device_line(queue)}")
    precision = args.precision if queue is not None else "float64"
    print(f"rendered {len(scene)} tracers, {shape[1]} x {shape[0]} px, {precision} precision "
          f"in {seconds * 1e3:.1f} ms (second call; the first builds the kernels)")
    print(f"wrote {out.resolve()}")
    return 0


def build_parser():
    parser = argparse.ArgumentParser(
        prog="ipicl",
        description="Interferometric particle imaging by an inverse problem: render, fit and inspect IPI/DPTV frames.",
        epilog="Devices: --device INDEX (see `ipicl info`), PYOPENCL_CTX, or IPICL_OPENCL=0 for numpy.")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")

    p = sub.add_parser("info", help="list OpenCL devices and the one in use",
                       description=cmd_info.__doc__)
    p.add_argument("--device", type=int, default=None, help="device index from this list")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="render the bundled dense example frame to a PNG",
                       description=cmd_demo.__doc__)
    p.add_argument("--out", default="ipicl-demo.png", help="output PNG path (default: %(default)s)")
    p.add_argument("--precision", choices=("single", "double"), default="single",
                   help="OpenCL accumulation precision (default: %(default)s)")
    p.add_argument("--device", type=int, default=None, help="OpenCL device index (see `ipicl info`)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv=None):
    """Entry point of the ``ipicl`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except (ValueError, _cl.OpenCLUnavailable, OSError) as exc:
        print(f"ipicl {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
