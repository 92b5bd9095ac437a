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
