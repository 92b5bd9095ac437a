"""OpenCL device handling: one place that chooses the device, builds and memoises programs.

Choice of device, in order: an explicit ``queue`` argument; ``PYOPENCL_CTX`` (PyOpenCL's own
selector, e.g. ``PYOPENCL_CTX=0:1``); otherwise the first GPU, else the first device found.
``IPICL_OPENCL=0`` turns OpenCL off: every call then takes the float64 numpy reference path.
"""

import functools
import os
from importlib import resources
from pathlib import Path

__all__ = [
    "opencl_enabled",
    "get_queue",
    "has_fp64",
    "build",
    "kernel",
    "kernel_source",
    "devices",
    "build_problem",
    "describe_devices",
    "OpenCLUnavailable",
]


class OpenCLUnavailable(RuntimeError):
    """No usable OpenCL platform, or OpenCL turned off with IPICL_OPENCL=0."""


def opencl_enabled():
    """False when the environment variable ``IPICL_OPENCL`` is ``0`` (or ``off``/``false``/``no``)."""
    return os.environ.get("IPICL_OPENCL", "1").strip().lower() not in ("0", "off", "false", "no")


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a dependency
        raise OpenCLUnavailable(f"pyopencl cannot be imported: {exc}") from exc
    return cl


def devices():
    """All OpenCL devices found, as a list of ``pyopencl.Device`` (empty when none)."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return []
    found = []
    for p in platforms:
        try:
            found.extend(p.get_devices())
        except cl.Error:
            continue
    return found


_PROBE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"


@functools.lru_cache(maxsize=None)
def build_problem(device):
    """Why ``device`` cannot build an OpenCL C program, or None where it can.

    A driver can list a device whose compiler then fails on every program: PoCL's LLVM on a
    CPU it does not know (an AMD EPYC host on 2026-12-20: ``error: unknown target CPU
    'generic'``, pocl/pocl issue 1049: LLVM names an unknown host CPU "generic", which it then
    rejects as a target, and no setting of PoCL's overrides it). One trial build of a one-line
    kernel per device (memoised) says so before any real work.

    Parameters
    ----------
    device : pyopencl.Device
        One of :func:`devices`.

    Returns
    -------
    str or None
        The build log's last error line where the trial build fails, else None.

    Examples
    --------
    >>> from ipicl import _cl
    >>> all(_cl.build_problem(d) is None or isinstance(_cl.build_problem(d), str) for d in _cl.devices())
    True
    """
    cl = _cl()
    try:
        cl.Program(cl.Context([device]), _PROBE).build()
    except cl.Error as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.lower().startswith("error")]
        return (errors or lines or [type(exc).__name__])[-1]
    return None


def _unusable(device):
    return OpenCLUnavailable(
        f"OpenCL device {device.name.strip()!r} cannot build programs ({build_problem(device)}): choose "
        "another (--device, PYOPENCL_CTX) or set IPICL_OPENCL=0 for the numpy reference path")


@functools.lru_cache(maxsize=None)
def _default_queue(selector, device_index=None):
    cl = _cl()
    if device_index is not None:
        found = devices()
        if not 0 <= device_index < len(found):
            raise OpenCLUnavailable(f"device index {device_index} out of range: {len(found)} device(s) found")
        ctx = cl.Context([found[device_index]])
    elif selector:
        ctx = cl.create_some_context(interactive=False)
    else:
        found = devices()
        if not found:
            raise OpenCLUnavailable(
                "no OpenCL device found: install a driver (ICD) or `pip install pocl-binary-distribution`, "
                "or set IPICL_OPENCL=0 for the numpy reference path")
        usable = [d for d in found if build_problem(d) is None]
        if not usable:
            raise _unusable(found[0])
        gpus = [d for d in usable if d.type & cl.device_type.GPU]
        ctx = cl.Context([(gpus or usable)[0]])
    if build_problem(ctx.devices[0]) is not None:
        raise _unusable(ctx.devices[0])
    return cl.CommandQueue(ctx)


def get_queue(queue=None, device=None):
    """The command queue to run on.

    Parameters
    ----------
    queue : pyopencl.CommandQueue, optional
        Returned unchanged when given.
    device : int, optional
        Index into :func:`devices` (what ``ipicl info`` lists and ``--device`` takes).

    Returns
    -------
    pyopencl.CommandQueue

    Raises
    ------
    OpenCLUnavailable
        OpenCL is turned off, no device exists, or the chosen one cannot build programs
        (:func:`build_problem`).
    """
    if queue is not None:
        return queue
    if not opencl_enabled():
        raise OpenCLUnavailable("OpenCL is turned off (IPICL_OPENCL=0)")
    return _default_queue(os.environ.get("PYOPENCL_CTX", ""), device)


def has_fp64(device):
    """True when ``device`` supports double precision (``cl_khr_fp64``)."""
    return "cl_khr_fp64" in device.extensions.split() or device.double_fp_config != 0


def kernel_source(name):
    """Text of ``kernels/<name>.cl``: installed package data first, the source tree second."""
    try:
        res = resources.files("ipicl") / "kernels" / f"{name}.cl"
        if res.is_file():
            return res.read_text()
    except (ModuleNotFoundError, FileNotFoundError):
        pass
    path = Path(__file__).resolve().parent.parent / "kernels" / f"{name}.cl"
    if not path.is_file():
        raise FileNotFoundError(f"OpenCL kernel source {name}.cl not found in the package or in {path.parent}")
    return path.read_text()


@functools.lru_cache(maxsize=None)
def _build(ctx, name, options):
    cl = _cl()
    return cl.Program(ctx, kernel_source(name)).build(options=list(options))


def build(queue, name, defines, fast_math=False):
    """Build (once per context, name and options) and return the program ``kernels/<name>.cl``.

    Parameters
    ----------
    queue : pyopencl.CommandQueue
    name : str
        Kernel file stem.
    defines : dict
        Build-time constants passed as ``-DKEY=VALUE``; ``REAL=double`` requires ``cl_khr_fp64``.
    fast_math : bool
        Add ``-cl-fast-relaxed-math`` (opt-in; tested both ways).

    Returns
    -------
    pyopencl.Program
    """
    if defines.get("REAL") == "double" and not has_fp64(queue.device):
        raise OpenCLUnavailable(
            f"double precision requested but device {queue.device.name!r} lacks cl_khr_fp64; "
            "use precision='single' or another device")
    options = tuple(f"-D{k}={v}" for k, v in sorted(defines.items()))
    if fast_math:
        options += ("-cl-fast-relaxed-math",)
    try:
        return _build(queue.context, name, options)
    except _cl().Error:
        # a queue made elsewhere on a device that builds nothing: say so, not the kernel's log
        if build_problem(queue.device) is not None:
            raise _unusable(queue.device) from None
        raise


@functools.lru_cache(maxsize=None)
def _kernel(program, kernel_name):
    cl = _cl()
    return cl.Kernel(program, kernel_name)


def kernel(queue, name, kernel_name, defines, fast_math=False):
    """A memoised ``pyopencl.Kernel`` ``kernel_name`` of ``kernels/<name>.cl`` (see :func:`build`)."""
    return _kernel(build(queue, name, defines, fast_math), kernel_name)


def describe_devices():
    """Rows (index, platform, device, type, compute units, fp64, build problem or None) for ``ipicl info``."""
    cl = _cl()
    rows = []
    for i, d in enumerate(devices()):
        rows.append((i, d.platform.name, d.name.strip(), cl.device_type.to_string(d.type),
                     d.max_compute_units, has_fp64(d), build_problem(d)))
    return rows
