"""Shared fixtures: tests run once per available OpenCL device (``IPICL_TEST_DEVICES`` narrows it)."""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ipicl import _cl  # noqa: E402


def _no_usable_device():
    """Why no OpenCL device here can run the kernels, or None where one can (or OpenCL is off)."""
    if not _cl.opencl_enabled():
        return None
    problems = [(d.name.strip(), _cl.build_problem(d)) for d in _cl.devices()]
    if problems and all(p is not None for _, p in problems):
        return "; ".join(f"{name}: {p}" for name, p in problems)
    return None


# where every device listed fails its trial (PoCL's LLVM on a CPU it does not know, or a driver
# that crashes on the kernels), the tests of the default backend take the numpy path, as a user
# would with IPICL_OPENCL=0; the per-device tests are skipped with the trial's answer, and
# pytest's header says so
_UNUSABLE = _no_usable_device()
if _UNUSABLE:
    os.environ["IPICL_OPENCL"] = "0"


def pytest_report_header(config):
    if _UNUSABLE:
        return f"OpenCL: no device runs the kernels ({_UNUSABLE}); tests run with IPICL_OPENCL=0"
    return None


def _device_params():
    if _UNUSABLE:
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"no OpenCL device runs the kernels: {_UNUSABLE}"))]
    if not _cl.opencl_enabled():
        return [pytest.param(None, marks=pytest.mark.skip(reason="OpenCL turned off (IPICL_OPENCL=0)"))]
    found = _cl.devices()
    if not found:
        return [pytest.param(None, marks=pytest.mark.skip(reason="no OpenCL device found"))]
    wanted = os.environ.get("IPICL_TEST_DEVICES")
    indices = [int(v) for v in wanted.split(",")] if wanted else range(len(found))
    params = []
    for i in indices:
        problem = _cl.build_problem(found[i])
        marks = [pytest.mark.skip(reason=f"{found[i].name.strip()} cannot run the kernels: {problem}")] \
            if problem else []
        params.append(pytest.param(i, id=f"dev{i}-{found[i].name.strip()[:24]}", marks=marks))
    return params


@pytest.fixture(params=_device_params(), scope="session")
def queue(request):
    """A command queue on each OpenCL device in turn."""
    import pyopencl as cl

    dev = _cl.devices()[request.param]
    return cl.CommandQueue(cl.Context([dev]))


@pytest.fixture(params=["single", "double"])
def precision(request, queue):
    """Both precisions; double skips where the device lacks cl_khr_fp64."""
    if request.param == "double" and not _cl.has_fp64(queue.device):
        pytest.skip(f"{queue.device.name} lacks cl_khr_fp64")
    return request.param


@pytest.fixture(scope="session")
def shared_dir():
    """The project's shared/ folder beside the checkout (skips when absent)."""
    path = Path(__file__).resolve().parents[2] / "shared"
    if not path.is_dir():
        pytest.skip(f"shared data folder not found at {path}")
    return path
