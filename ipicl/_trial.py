"""A trial run of ipicl's kernels on one OpenCL device, in a process of its own.

``python -m ipicl._trial INDEX`` (or ``main([INDEX])``) renders a small two-particle frame on device ``INDEX`` of
``_cl.devices()`` in every precision the device offers and compares each image with the float64
numpy reference. It prints one line per step it starts (``trying ...``), flushed, so that a
driver crash names the step it killed, and last a line ``ok`` or ``problem: ...``.

Why a process of its own: a driver can build a one-line probe and still crash (SIGSEGV) on the
real kernels, or return garbage. PoCL 3.0 (LLVM 14) on an AMD EPYC host with AVX-512 (2026-12-21)
compiles for ``znver3`` but links its AVX-512 builtin library: a one-line kernel builds and runs,
render.cl's build crashes in single precision and its run crashes in double, and a float16
program read back from PoCL's kernel cache has no kernels. Only a child process can crash and
leave the caller standing to say so. ``_cl.build_problem`` runs this module twice (the second
run reads the driver's program cache) and memoises the answer.
"""

import sys

import numpy as np

#: largest relative L2 difference from the float64 reference a trial image may show. Looser than
#: the tests' accuracy tolerances (tests/helpers.py) on purpose: the trial tells kernels that run
#: from kernels that crash or return garbage; their accuracy is the tests' business.
TRIAL_RTOL = 1e-3


def _scene():
    from .presets import single_lens
    from .scene import Particles

    # two overlapping PIs of different size and depth: both glare points, fringes, a crossing
    return single_lens(), Particles(x=[0.0, 2e-4], y=[0.0, -1e-4], z=[5e-3, 6e-3], d=[100e-6, 60e-6]), (96, 96)


def trial(queue):
    """None where every precision renders within ``TRIAL_RTOL`` of the numpy reference, else why not.

    Parameters
    ----------
    queue : pyopencl.CommandQueue

    Returns
    -------
    str or None
    """
    from . import _cl
    from .render import render

    system, scene, shape = _scene()
    reference = render(system, scene, shape, backend="numpy")
    for precision in ("single", "double") if _cl.has_fp64(queue.device) else ("single",):
        print(f"trying the {precision}-precision render", flush=True)
        img = render(system, scene, shape, precision=precision, queue=queue, backend="opencl")
        if not np.all(np.isfinite(img)):
            return f"the {precision}-precision trial render returned non-finite pixels"
        err = float(np.linalg.norm(img - reference) / np.linalg.norm(reference))
        if not err <= TRIAL_RTOL:
            return (f"the {precision}-precision trial render differs from the float64 numpy "
                    f"reference by {err:.2g} (relative L2; at most {TRIAL_RTOL:g} expected)")
    return None


def main(argv=None):
    import pyopencl as cl

    from . import _cl

    argv = sys.argv[1:] if argv is None else argv
    index = int(argv[0])
    device = _cl.devices()[index]
    # this process is the trial: the kernels' own check of the device is the probe build alone
    _cl._problems[device] = _cl._probe_problem(device)
    queue = cl.CommandQueue(cl.Context([device]))
    try:
        problem = trial(queue)
    except _cl.OpenCLUnavailable as exc:
        problem = str(exc)
    except Exception as exc:  # the trial reports whatever went wrong as the device's problem
        problem = f"the trial render raised {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    print("ok" if problem is None else f"problem: {problem}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
