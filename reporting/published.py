"""Our runs of constant ε on the MuJoCo robots beside published PPO (references/published_ppo.tsv): published.md."""

from __future__ import annotations

import csv
from pathlib import Path

from reporting.finished import FinishedRun, ReportError, ordered_tasks
from reporting.tables import span, write_markdown

PUBLISHED = Path(__file__).resolve().parent.parent / "references" / "published_ppo.tsv"
COLUMNS = ("source", "label", "env", "source_env", "mean", "std", "runs")


def read_published(path: Path = PUBLISHED) -> list[dict]:
    """The rows of a published-results table: tab-separated COLUMNS, '#' lines are comments."""
    lines = [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    if not lines or tuple(lines[0].split("\t")) != COLUMNS:
        raise ReportError(f"{path}: the first line that is not a comment must be the header {' '.join(COLUMNS)}")
    rows = []
    for number, line in enumerate(lines[1:], 2):
        values = line.split("\t")
        if len(values) != len(COLUMNS):
            raise ReportError(f"{path}, row {number}: {len(values)} fields, expected {len(COLUMNS)}")
        row = dict(zip(COLUMNS, values, strict=True))
        try:
            row.update(mean=float(row["mean"]), std=float(row["std"]), runs=int(row["runs"]))
        except ValueError:
            raise ReportError(f"{path}, row {number}: mean and std must be numbers and runs an integer") from None
        rows.append(row)
    return rows


def published_table(runs: list[FinishedRun], out: Path, path: Path = PUBLISHED) -> list[str]:
    """Per task that published.tsv covers and variant of ours: our constant runs' Metric II and deterministic
    evaluation (the range over seeds), beside each source's mean ± std with the env version and runs it had."""
    published = read_published(path)
    sources = list(dict.fromkeys((row["source"], row["label"]) for row in published))
    cells = {(row["source"], row["env"]): row for row in published}
    header = ["task", "seeds", "ours: Metric II", "ours: evaluation", *(label for _, label in sources)]
    rows = []
    for env_id in ordered_tasks({row["env"] for row in published}):
        for variant in sorted({run.variant for run in runs if run.env_id == env_id and run.schedule == "constant"}):
            ours = [run for run in runs if (run.env_id, run.variant, run.schedule) == (env_id, variant, "constant")]
            evaluations = [run.evaluation for run in ours if run.evaluation is not None]
            rows.append([env_id + variant, str(len(ours)), span([run.metric_two for run in ours], "{:.1f}"),
                         span(evaluations, "{:.1f}"), *(
                             f"{cell['mean']:.1f} ± {cell['std']:.1f} ({cell['source_env']}, {cell['runs']})"
                             if (cell := cells.get((source, env_id))) else "—" for source, _ in sources)])
    if not rows:
        return []
    with open(out / "published.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return [write_markdown(out / "published.md", header, rows, "Constant ε on the MuJoCo robots beside published PPO "
                           "at 1M steps", "ours: the range over seeds; published: mean ± std (the env version it ran, "
                           "its runs), from references/published_ppo.tsv")]
