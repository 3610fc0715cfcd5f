"""Where a measurement was made: the commit, whether the tree was clean, the processor and the kernels torch dispatches
on it, and the package versions.

Every script that saves a measurement (--json) stores this beside it, and tables.py prints one line per distinct
machine and commit under the page's tables, so a reader sees whether they were measured together.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import tempfile
from pathlib import Path


def context() -> dict:
    """The measurement's commit ("dirty" when tracked files other than runs.OUTPUTS differ from it), processor, the
    kernels torch dispatches on it (AVX2, AVX512: machines of one model name can differ, and their kernels' speed
    with them) and versions."""
    import runs

    revision = runs.source_revision()
    return {"commit": runs.git("rev-parse", "--short", "HEAD") or "unknown", "dirty": bool(revision["dirty"]),
            **runs.processor(), "versions": runs.package_versions()}


def write(path: Path, measurement: dict) -> None:
    """`measurement` as JSON at `path`, with where it was made (context())."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**measurement, "machine": context()}, indent=2))


@contextlib.contextmanager
def worktree(commit: str):
    """A temporary git worktree of `commit` (its path), removed afterwards: the code of an earlier commit to measure
    beside this one's."""
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as directory:
        tree = Path(directory) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), commit], cwd=root, check=True,
                       capture_output=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=root, capture_output=True)
