"""Where a measurement was made: the commit, whether the tree was clean, the processor and the package versions.

Every script that saves a measurement (--json) stores this beside it, and tables.py prints one line per distinct
machine and commit under the page's tables, so a reader sees whether they were measured together.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# What the scripts write (not code): a tree that differs from its commit only there is clean.
OUTPUTS = (":(exclude)benchmarks/measurements", ":(exclude)benchmarks/carracing_frames.png")


def git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def context() -> dict:
    """The measurement's commit ("dirty" when tracked files other than OUTPUTS differ from it), processor and
    versions."""
    import runs

    return {"commit": git("rev-parse", "--short", "HEAD") or "unknown",
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", *OUTPUTS)),
            "cpu": runs.cpu_model(), "cpu_count": os.cpu_count(), "versions": runs.package_versions()}
