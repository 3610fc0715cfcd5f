"""The summary page's tables: how much the answer leans on one task or one seed (P(improves on constant) with each
left out), the runs of the study's grid still missing, and the compute of every committed run."""

from __future__ import annotations

import numpy as np

from reporting.finished import BASELINE, MIN_SEEDS, FinishedRun, ordered_tasks, variant_title
from reporting.statistics import probability_of_improvement
from reporting.tables import Variant, improvement_cells, write_markdown
from schedules import SCHEDULES
from tasks import study_tasks

GRID_SEEDS = (1, 2, 3, 4, 5)  # run_all.sh's default seeds: the study's 5


def estimate_cell(point: float, low: float, high: float) -> str:
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


def leave_out_tables(variant: Variant) -> list[str]:
    """P(improves on constant) over the study's tasks, as improvement.md has it, then with each task left out
    (leave_one_task_out) and with each seed left out of every task (leave_one_seed_out): an answer
    that one task or one seed carries moves when that one is gone."""
    if (found := improvement_cells(variant)) is None:
        return []
    cells, tasks = found
    strategies = [schedule for schedule in variant.schedules if schedule != BASELINE]
    header = ["left out", *strategies]

    def row(label: str, cells_used: dict, tasks_used: list[str]) -> list[str]:
        estimates = probability_of_improvement(cells_used, tasks_used, variant.schedules)
        return [label, *(estimate_cell(*estimates[schedule]) for schedule in strategies)]

    everything = row("none", cells, tasks)
    sections = []
    if len(tasks) > 1:
        rows = [everything, *(row(task, cells, [t for t in tasks if t != task]) for task in tasks)]
        sections.append(variant.write("leave_one_task_out", header, rows, "P(improves on constant) with one "
                                      "task left out", f"rliable's, as improvement.md, over the {len(tasks)} tasks "
                                      "but the one named; 95% stratified bootstrap CIs in brackets"))
    seeds = sorted(variant.seeds)
    if len(seeds) > MIN_SEEDS:  # with one left out, still enough seeds for an interval
        rows = [everything]
        for index, seed in enumerate(seeds):
            kept = {key: np.delete(values, index) for key, values in cells.items() if values is not None}
            rows.append(row(f"seed {seed}", kept, tasks))
        sections.append(variant.write("leave_one_seed_out", header, rows, "P(improves on constant) with one "
                                      "seed left out of every task", f"rliable's, as improvement.md, over the "
                                      f"{len(tasks)} tasks with {len(seeds) - 1} seeds each; 95% stratified "
                                      "bootstrap CIs in brackets"))
    return sections


def seed_list(seeds: list[int]) -> str:
    """1, 2, 3 as "1–3"; 1, 3, 5 as "1, 3, 5"."""
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


def missing_runs_table(runs: list[FinishedRun], out) -> list[str]:
    """Per study task: how many of the study's grid (every strategy, seeds 1–5, time limits bootstrapped) have
    finished, and which are missing; a task with none (CarRacing-v3, until its runs land) is listed like the rest."""
    done = {(run.env_id, run.schedule, run.seed) for run in runs if run.variant == ""}
    rows = []
    for env_id in study_tasks():
        missing = {schedule: [seed for seed in GRID_SEEDS if (env_id, schedule, seed) not in done]
                   for schedule in SCHEDULES}
        count = sum(map(len, missing.values()))
        if not count:
            continue
        grid = len(SCHEDULES) * len(GRID_SEEDS)
        if count == grid:
            what = f"every strategy, seeds {seed_list(list(GRID_SEEDS))}"
        else:
            what = "; ".join(f"{schedule} {seed_list(seeds)}" for schedule, seeds in missing.items() if seeds)
        rows.append([env_id, f"{grid - count} of {grid}", what])
    if not rows:
        rows = [["none", "", "every run of the study's grid has finished"]]
    return [write_markdown(out / "missing_runs.md", ["task", "finished", "missing"], rows, "The study's grid: the "
                           "runs still missing", f"every strategy at seeds {seed_list(list(GRID_SEEDS))} on each of "
                           "the study's tasks, time limits bootstrapped (the default); report.md lists, besides, "
                           "each gap in the other variants' grids")]


def compute_total_table(runs: list[FinishedRun], out) -> list[str]:
    """The core-hours of every finished run, per variant and in all: each run's share of its processes' training
    time (summary.json's train_seconds, a population's shared among its members), evaluation left out."""
    rows = []
    for suffix in sorted({run.variant for run in runs}):
        variant_runs = [run for run in runs if run.variant == suffix]
        seconds = sum(run.core_seconds for run in variant_runs)
        tasks = ordered_tasks({run.env_id for run in variant_runs})
        rows.append([variant_title(suffix), str(len(variant_runs)), str(len(tasks)), f"{seconds / 3600:.1f}"])
    rows.append(["all", str(len(runs)), str(len({run.env_id for run in runs})),
                 f"{sum(run.core_seconds for run in runs) / 3600:.1f}"])
    return [write_markdown(out / "compute_total.md", ["variant", "runs", "tasks", "core-hours"], rows,
                           "The compute of every finished run", "core-hours of training, summed from each run's "
                           "summary.json (a population's time shared among its members), evaluation left out; "
                           "compute.md has them per task")]
