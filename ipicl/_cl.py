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

#: seconds one trial run (``python -m ipicl._trial``) may take: a first build of the kernels
#: included, on a slow CPU driver
_TRIAL_TIMEOUT_S = 300

#: answers of :func:`build_problem`, by device, for this process
_problems = {}


def build_problem(device):
    """Why ipicl's kernels cannot run on ``device``, or None where they can.

    A driver can list a device whose compiler then fails on every program: PoCL's LLVM on a
    CPU it does not know (an AMD EPYC host on 2026-12-20: ``error: unknown target CPU
    'generic'``, pocl/pocl issue 1049). It can also build a one-line kernel and crash on the
    real ones (an AMD EPYC host with AVX-512 on 2026-12-21: PoCL 3.0 compiles for ``znver3``
    but links its AVX-512 builtin library, and render.cl's build dies of SIGSEGV). So a trial
    build of a one-line kernel comes first, then a trial render in a child process (module
    ``ipicl._trial``), twice, the second reading the driver's program cache, each image
    compared with the numpy reference. The answer is memoised for this process and, keyed by
    the driver, the device and ipicl's kernel sources, in ``trials.json`` under
    ``$IPICL_CACHE_DIR`` (default ``$XDG_CACHE_HOME/ipicl``, else ``~/.cache/ipicl``), so a
    machine pays the trial (seconds; minutes where the driver crashes slowly) once per driver
    and version of the kernels.

    Parameters
    ----------
    device : pyopencl.Device
        One of :func:`devices`.

    Returns
    -------
    str or None
        The build log's last error line where the trial build fails; the trial render's
        problem (a crash names its signal and the step it killed); else None.

    Examples
    --------
    >>> from ipicl import _cl
    >>> all(_cl.build_problem(d) is None or isinstance(_cl.build_problem(d), str) for d in _cl.devices())
    True
    """
    if device not in _problems:
        problem = _probe_problem(device)
        if problem is None:
            key = _trial_key(device)
            memo = _read_trials()
            if key in memo:
                problem = memo[key]
            else:
                problem = _trial_problem(device)
                _write_trial(key, problem)
        _problems[device] = problem
    return _problems[device]


def _probe_problem(device):
    cl = _cl()
    try:
        cl.Program(cl.Context([device]), _PROBE).build()
    except cl.Error as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.lower().startswith("error")]
        return (errors or lines or [type(exc).__name__])[-1]
    return None


def _trial_key(device):
    """Driver, device and kernel sources: what a trial's answer depends on."""
    import hashlib

    h = hashlib.sha256()
    parts = [device.platform.name, device.platform.version, device.name, device.version,
             device.driver_version, device.extensions]
    here = Path(__file__).resolve().parent
    # the kernels and the host code that chooses their build options and launches them
    parts += [kernel_source(n) for n in ("render", "tables")]
    parts += [(here / f).read_text() for f in ("render.py", "_trial.py", "_cl.py")]
    for part in parts:
        h.update(part.encode("utf-8", "replace"))
        h.update(b"\0")
    return h.hexdigest()


def _cache_dir():
    base = os.environ.get("IPICL_CACHE_DIR")
    if base:
        return Path(base)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ipicl"


def _read_trials():
    import json

    try:
        memo = json.loads((_cache_dir() / "trials.json").read_text())
    except (OSError, ValueError):
        return {}
    return memo if isinstance(memo, dict) else {}


def _write_trial(key, problem):
    """Add one answer to the on-disk memo; a cache that cannot be written only costs a trial."""
    import json
    import tempfile

    # read again: another process may have added its own device's answer since
    memo = _read_trials()
    memo[key] = problem
    try:
        folder = _cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=folder, delete=False, suffix=".tmp") as f:
            json.dump(memo, f, indent=1)
        os.replace(f.name, folder / "trials.json")
    except OSError:
        pass


def _trial_command(index):
    import sys

    # the child imports this copy of the package, installed or from a source tree; a folder
    # already on the path keeps its place (site-packages does not move ahead of the stdlib)
    home = str(Path(__file__).resolve().parent.parent)
    code = (f"import sys; home = {home!r}; sys.path.insert(0, home) if home not in sys.path else None; "
            f"from ipicl._trial import main; sys.exit(main([{str(index)!r}]))")
    return [sys.executable, "-c", code]


def _trial_problem(device):
    """Run the trial render twice in child processes: the first problem found, else None."""
    import signal
    import subprocess

    index = devices().index(device)
    env = dict(os.environ, IPICL_OPENCL="1")
    env.pop("PYOPENCL_CTX", None)
    for attempt in ("first", "second (programs from the driver's cache)"):
        try:
            run = subprocess.run(_trial_command(index), env=env, capture_output=True, text=True,
                                 timeout=_TRIAL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return f"the {attempt} trial render did not finish in {_TRIAL_TIMEOUT_S} s"
        lines = [ln.strip() for ln in run.stdout.splitlines() if ln.strip()]
        last = lines[-1] if lines else "starting"
        if last.startswith("problem: "):
            return last[len("problem: "):] + f" ({attempt} trial)"
        if run.returncode < 0:
            try:
                name = signal.Signals(-run.returncode).name
            except ValueError:
                name = f"signal {-run.returncode}"
            return f"the driver crashed ({name}) in the {attempt} trial render, {last}"
        if run.returncode != 0 or last != "ok":
            err = [ln.strip() for ln in run.stderr.splitlines() if ln.strip()]
            return (f"the {attempt} trial render failed (exit status {run.returncode}): "
                    f"{err[-1] if err else last}")
    return None


def _unusable(device):
    memo = _cache_dir() / "trials.json"
    again = f"; the answer is kept in {memo}: remove it to try again" if memo.is_file() else ""
    return OpenCLUnavailable(
        f"OpenCL device {device.name.strip()!r} cannot run ipicl's kernels ({build_problem(device)}): choose "
        f"another (--device, PYOPENCL_CTX) or set IPICL_OPENCL=0 for the numpy reference path{again}")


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
    # a queue made elsewhere on a device whose trial failed: say so, before the driver crashes
    if build_problem(queue.device) is not None:
        raise _unusable(queue.device)
    return _build(queue.context, name, options)


@functools.lru_cache(maxsize=None)
def _kernel(program, kernel_name):
    cl = _cl()
    try:
        return cl.Kernel(program, kernel_name)
    except cl.LogicError as exc:
        if exc.code != cl.status_code.INVALID_KERNEL_NAME:
            raise
        # PoCL 3.0 read float16 programs back from its kernel cache without their kernels
        raise OpenCLUnavailable(
            f"kernel {kernel_name!r} is missing from the program the driver built on "
            f"{program.devices[0].name.strip()!r} (it lists {program.kernel_names!r}): its program cache may "
            "be stale or broken (PoCL: remove ~/.cache/pocl/kcache or set POCL_KERNEL_CACHE=0); "
            "IPICL_OPENCL=0 selects the numpy reference path") from None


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
