"""Local worker processes: one BLAS thread each, spawned (an OpenCL context does not survive a fork).

The fits run their BLAS on one thread in the calling process too (:func:`one_blas_thread`), so
a frame comes out the same bit for bit whether it was fitted here or in a worker.
"""

from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
import contextlib
import functools
import multiprocessing
import os
import pickle
import tempfile
import threading
import time

from threadpoolctl import threadpool_limits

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
    the whole ``with`` block, not only while the pool is made. ``initargs`` reach the workers
    through a temporary file, not the spawn pipe: a child that dies while it starts (a script
    without a main guard) leaves a parent writing more than a pipe holds waiting forever, where
    a small payload lets the pool see the death and fail with a message saying why.
    """
    _refuse_while_spawning()
    payload = None
    if initializer is not None:
        fd, payload = tempfile.mkstemp(prefix="ipicl-worker-", suffix=".pickle")
        with os.fdopen(fd, "wb") as f:
            pickle.dump((initializer, initargs), f, protocol=pickle.HIGHEST_PROTOCOL)
    try:
        with single_threaded_children():
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_start_worker, initargs=(os.getpid(), payload))
            try:
                yield pool
            except BrokenProcessPool as exc:
                raise BrokenProcessPool(
                    f"a worker process died ({exc}). A worker killed for memory is one cause; another is "
                    "a script that asks for workers > 1 without `if __name__ == \"__main__\":` around "
                    "its code, which every spawned worker runs again as it starts") from exc
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        if payload:
            os.unlink(payload)


#: Seconds between a worker's checks that the process that started it is still there.
PARENT_POLL_S = 0.5


def _start_worker(parent, path):
    """Watch the parent (pid ``parent``), then run the pool's initializer pickled at ``path`` (None: none)."""
    threading.Thread(target=_exit_when_orphaned, args=(parent,), daemon=True, name="ipicl-parent-watch").start()
    if path is not None:
        with open(path, "rb") as f:
            initializer, initargs = pickle.load(f)
        initializer(*initargs)


def _exit_when_orphaned(parent):
    # A parent killed outright (SIGKILL, the OOM killer, a batch system's hard limit) runs no
    # clean-up: its workers, blocked on the task queue, would sit there for ever, each holding a
    # frame's images. Once the parent is gone the worker is re-parented, so its parent pid changes.
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(70)


def _refuse_while_spawning():
    """A RuntimeError, at once, where this process is a spawned worker still importing its parent's
    main module: a pool made there would spawn workers of its own, each doing the same."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise RuntimeError("workers > 1 were asked for while a spawned worker process was importing the "
                           "main module: put the script's code under `if __name__ == \"__main__\":`")


def one_blas_thread(func):
    """Run ``func`` with this process's BLAS limited to one thread (threadpoolctl).

    A multi-threaded BLAS splits its sums differently from a single-threaded one, and optimiser
    paths follow the round-off: on the 2-core AMD EPYC host, a frame fitted in this process after
    the scattering tables had been filled by a two-thread render came out with z 5e-6 relative
    away from the same frame fitted in a worker. So the fits and the cached tables run on one
    BLAS thread wherever they run, as the workers do. Their products are small (snippets of
    about 10^4 pixels), where threads waiting on a busy core cost more than they give (a 1.3 ms
    render took 32 ms); the parallelism is the frame and cluster processes'.
    """
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return func(*args, **kwargs)
    return wrapper
