"""Device handling: a listed OpenCL device that cannot run the kernels (its compiler builds nothing,
or the trial render crashes or is wrong) is named, never used."""

import sys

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
    with pytest.raises(_cl.OpenCLUnavailable, match=r"cannot run ipicl's kernels \(error: unknown target CPU"
                                                    r" 'generic'\).*IPICL_OPENCL=0"):
        _cl.get_queue()
    with pytest.raises(_cl.OpenCLUnavailable, match="cannot run ipicl's kernels"):
        _cl.get_queue(device=0)


def test_info_shows_which_devices_cannot_build(nothing_builds, capsys):
    assert main(["info"]) == 1
    out = capsys.readouterr().out
    assert f"CANNOT run the kernels: {_LOG}" in out and "used: none" in out


def test_a_queue_made_elsewhere_on_a_device_that_cannot_run_the_kernels_is_named():
    import pyopencl as cl

    broken = [d for d in _cl.devices() if _cl.build_problem(d) is not None]
    if not broken:
        pytest.skip("every OpenCL device here runs the kernels")
    queue = cl.CommandQueue(cl.Context([broken[0]]))
    with pytest.raises(_cl.OpenCLUnavailable, match=f"{broken[0].name.strip()!r} cannot run ipicl's kernels"):
        _cl.build(queue, "tables", {"REAL": "float"})


def test_the_trial_build_passes_where_the_kernels_build(queue):
    assert _cl.build_problem(queue.device) is None
    assert _cl.build(queue, "tables", {"REAL": "float"}) is not None


# ---- the trial render in a child process (``_cl._trial_problem``), with stand-in children


@pytest.fixture
def a_device(monkeypatch, tmp_path):
    """A device, its probe build passing, a fresh memo in ``tmp_path`` and no answers in this process."""
    if not _cl.devices():
        pytest.skip("no OpenCL device found")
    monkeypatch.setenv("IPICL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_cl, "_problems", {})
    monkeypatch.setattr(_cl, "_probe_problem", lambda device: None)
    return _cl.devices()[0]


def _child(monkeypatch, tmp_path, code):
    """Make the trial run ``code`` (Python) instead of ``ipicl._trial``; returns the file counting runs."""
    runs = tmp_path / "runs"
    prelude = f"open({str(runs)!r}, 'a').write('x'); import os, signal, sys, time; "
    monkeypatch.setattr(_cl, "_trial_command", lambda index: [sys.executable, "-c", prelude + code])
    return runs


def test_a_trial_render_that_crashes_names_the_signal_and_the_step(a_device, monkeypatch, tmp_path):
    _child(monkeypatch, tmp_path, "print('trying the single-precision render', flush=True); "
                                  "os.kill(os.getpid(), signal.SIGSEGV)")
    problem = _cl.build_problem(a_device)
    assert "crashed (SIGSEGV)" in problem and "trying the single-precision render" in problem


def test_a_trial_render_runs_twice_and_its_problem_is_reported(a_device, monkeypatch, tmp_path):
    runs = _child(monkeypatch, tmp_path, "print('ok')")
    assert _cl.build_problem(a_device) is None
    assert runs.read_text() == "xx"  # the second run reads the driver's program cache
    monkeypatch.setattr(_cl, "_problems", {})
    monkeypatch.setenv("IPICL_CACHE_DIR", str(tmp_path / "other"))
    _child(monkeypatch, tmp_path, "print('problem: the single-precision trial render differs')")
    assert _cl.build_problem(a_device) == "the single-precision trial render differs (first trial)"


def test_a_trial_render_that_hangs_or_fails_is_a_problem(a_device, monkeypatch, tmp_path):
    monkeypatch.setattr(_cl, "_TRIAL_TIMEOUT_S", 1)
    _child(monkeypatch, tmp_path, "time.sleep(30)")
    assert "did not finish in 1 s" in _cl._trial_problem(a_device)
    _child(monkeypatch, tmp_path, "sys.exit('no module named pyopencl')")
    problem = _cl._trial_problem(a_device)
    assert "exit status 1" in problem and "no module named pyopencl" in problem


def test_the_trial_answer_is_memoised_on_disk_by_driver_and_sources(a_device, monkeypatch, tmp_path):
    runs = _child(monkeypatch, tmp_path, "print('ok')")
    assert _cl.build_problem(a_device) is None
    assert (tmp_path / "cache" / "trials.json").is_file()
    # a new process (no answers in memory) reads the memo and runs no child
    monkeypatch.setattr(_cl, "_problems", {})
    _child(monkeypatch, tmp_path, "os.kill(os.getpid(), signal.SIGSEGV)")
    assert _cl.build_problem(a_device) is None and runs.read_text() == "xx"
    # other kernel sources or another driver: a new key, a new trial
    monkeypatch.setattr(_cl, "_problems", {})
    monkeypatch.setattr(_cl, "_trial_key", lambda device: "another driver")
    assert "SIGSEGV" in _cl.build_problem(a_device)


def test_the_trial_key_follows_the_kernel_sources(a_device, monkeypatch):
    key = _cl._trial_key(a_device)
    source = _cl.kernel_source
    monkeypatch.setattr(_cl, "kernel_source", lambda name: source(name) + ("/* changed */" if name == "render" else ""))
    assert _cl._trial_key(a_device) != key


def test_a_kernel_missing_from_a_built_program_is_named():
    import pyopencl as cl

    usable = [d for d in _cl.devices() if _cl._probe_problem(d) is None]
    if not usable:
        pytest.skip("no OpenCL device here builds a one-line kernel")
    program = cl.Program(cl.Context([usable[0]]), _cl._PROBE).build()
    with pytest.raises(_cl.OpenCLUnavailable, match=r"kernel 'accumulate' is missing .*lists 'probe'.*cache"):
        _cl._kernel(program, "accumulate")


def test_the_trial_render_passes_on_a_device_that_runs_the_kernels(queue):
    from ipicl import _trial

    assert _trial.trial(queue) is None
