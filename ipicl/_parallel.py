"""Local worker processes: one BLAS thread each, spawned (an OpenCL context does not survive a fork)."""

from concurrent.futures import ProcessPoolExecutor
import contextlib
import multiprocessing
import os

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children():
    """Children started inside see one BLAS/OpenMP thread: N processes, not N x cores threads."""
    saved = {n: os.environ.get(n) for n in _THREAD_VARS}
    os.environ.update({n: "1" for n in _THREAD_VARS})
    try:
        yield
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


@contextlib.contextmanager
def process_pool(workers, initializer=None, initargs=()):
    """A ``ProcessPoolExecutor`` of ``workers`` spawned, single-threaded processes, shut down on exit.

    The pool starts its processes as work is submitted, so the one-thread environment holds for
    the whole ``with`` block, not only while the pool is made.
    """
    with single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=initializer, initargs=initargs)
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
