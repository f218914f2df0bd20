"""What a benchmark result records about where it ran: the CPU model and the commit.

Imported by the benchmark scripts that run from ``benchmarks/`` (their folder is first on
``sys.path`` when Python runs them).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_name() -> str:
    """``"<model>, <n> cores"``."""
    return f"{cpu_model()}, {os.cpu_count()} cores"


def git_sha(cwd: Path | None = None) -> str:
    """The short commit checked out at ``cwd`` (default: this folder), or ``unknown``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, cwd=cwd or Path(__file__).parent, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    """Print the machine line and the commit a result would record."""
    import argparse

    argparse.ArgumentParser(description=__doc__).parse_args()
    print(f"{cpu_name()}; commit {git_sha()}")


if __name__ == "__main__":
    main()
