"""Local worker processes (ipicl._parallel)."""

import os
import subprocess
import sys
import textwrap
import time

import pytest

SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from ipicl._parallel import process_pool

    if __name__ == "__main__":
        with process_pool(2) as pool:
            pids = {pool.submit(os.getpid).result() for _ in range(4)}
            with open(sys.argv[1], "w") as f:
                f.write(" ".join(map(str, sorted(pids))))
            os.kill(os.getpid(), signal.SIGKILL)
""")


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    script, pids, log = tmp_path / "killed.py", tmp_path / "pids", tmp_path / "log"
    script.write_text(SCRIPT)
    # output to a file, not a pipe: orphaned workers would hold a pipe open, and run() wait on it
    with open(log, "w") as out:
        proc = subprocess.run([sys.executable, str(script), str(pids)], stdout=out, stderr=out, timeout=120,
                              env={**os.environ, "IPICL_OPENCL": "0"})
    assert proc.returncode == -9, log.read_text()
    workers = [int(p) for p in pids.read_text().split()]
    assert workers and os.getpid() not in workers
    deadline = time.monotonic() + 10
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(map(_alive, workers))
