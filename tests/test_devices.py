"""Device handling: a listed OpenCL device whose compiler builds nothing is named, never used."""

import pytest

from ipicl import _cl
from ipicl.cli import main

_LOG = "error: unknown target CPU 'generic'"


@pytest.fixture
def nothing_builds(monkeypatch):
    """OpenCL on, the default selection, and every device's trial build failing as PoCL's did
    on an AMD EPYC host whose CPU its LLVM did not know."""
    if not _cl.devices():
        pytest.skip("no OpenCL device found")
    monkeypatch.setenv("IPICL_OPENCL", "1")
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(_cl, "build_problem", lambda device: _LOG)
    _cl._default_queue.cache_clear()
    yield
    _cl._default_queue.cache_clear()


def test_the_default_queue_refuses_a_device_that_cannot_build(nothing_builds):
    with pytest.raises(_cl.OpenCLUnavailable, match=r"cannot build programs \(error: unknown target CPU"
                                                    r" 'generic'\).*IPICL_OPENCL=0"):
        _cl.get_queue()
    with pytest.raises(_cl.OpenCLUnavailable, match="cannot build programs"):
        _cl.get_queue(device=0)


def test_info_shows_which_devices_cannot_build(nothing_builds, capsys):
    assert main(["info"]) == 1
    out = capsys.readouterr().out
    assert f"CANNOT build programs: {_LOG}" in out and "used: none" in out


def test_a_queue_made_elsewhere_on_a_device_that_builds_nothing_is_named():
    import pyopencl as cl

    broken = [d for d in _cl.devices() if _cl.build_problem(d) is not None]
    if not broken:
        pytest.skip("every OpenCL device here builds programs")
    queue = cl.CommandQueue(cl.Context([broken[0]]))
    with pytest.raises(_cl.OpenCLUnavailable, match=f"{broken[0].name.strip()!r} cannot build programs"):
        _cl.build(queue, "tables", {"REAL": "float"})


def test_the_trial_build_passes_where_the_kernels_build(queue):
    assert _cl.build_problem(queue.device) is None
    assert _cl.build(queue, "tables", {"REAL": "float"}) is not None
