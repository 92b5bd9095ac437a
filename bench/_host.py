"""What the benchmark tables say about the machine they ran on."""

import platform
from pathlib import Path


def cpu_name():
    """The CPU model from /proc/cpuinfo, else what platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def command(script, argv):
    """The shell command that re-runs ``script`` with ``argv``, quoted as a shell would need it."""
    import shlex

    return shlex.join(["python", f"bench/{script}", *argv])


def write_markdown(path, lines):
    """Write ``lines`` as the Markdown file ``path`` (its folder made if needed) and echo them."""
    from pathlib import Path as _Path

    text = "\n".join(lines) + "\n"
    _Path(path).parent.mkdir(parents=True, exist_ok=True)
    _Path(path).write_text(text)
    print(text)


def row(*cells):
    """One Markdown table row."""
    return "| " + " | ".join(cells) + " |"


def checkout_label(code):
    """The checkout's commit (short hash, ``+`` for uncommitted changes), else its folder's name."""
    import subprocess

    try:
        rev = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return Path(code).resolve().name
    return rev + ("+" if dirty else "")


def run_in_checkout(code, script, args):
    """Run ``python script args...`` in a fresh process that imports ``ipicl`` from the checkout
    ``code``; the last line it prints is JSON with a ``source`` key (the folder of the ``ipicl``
    it imported), checked against ``code``. Returns that JSON as a dict."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(Path(code).resolve()))
    out = subprocess.run([sys.executable, str(script), *map(str, args)], env=env, capture_output=True, text=True,
                         check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(res["source"]).resolve() != (Path(code).resolve() / "ipicl"):
        raise RuntimeError(f"the child imported ipicl from {res['source']}, not from {code}")
    return res
