"""Where a measurement was made: the commit, whether the tree was clean, the processor and the package versions.

Every script that saves a measurement (--json) stores this beside it, and tables.py prints one line per distinct
machine and commit under the page's tables, so a reader sees whether they were measured together.
"""

from __future__ import annotations

import os


def context() -> dict:
    """The measurement's commit ("dirty" when tracked files other than runs.OUTPUTS differ from it), processor and
    versions."""
    import runs

    revision = runs.source_revision()
    return {"commit": runs.git("rev-parse", "--short", "HEAD") or "unknown", "dirty": bool(revision["dirty"]),
            "cpu": runs.cpu_model(), "cpu_count": os.cpu_count(), "versions": runs.package_versions()}
