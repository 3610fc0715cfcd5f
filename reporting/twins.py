"""Twin runs: one task, strategy and seed made both with time limits bootstrapped and as the study ran. Where they
part, and what the study's handling changes: how much later the twin learns, its 100-episode mean at T/2 and its
Metric II."""

from __future__ import annotations

import csv
import itertools
from pathlib import Path

from reporting.finished import NOT_RECORDED, FinishedRun, ordered, ordered_tasks, variant_title
from reporting.statistics import tally
from reporting.tables import reached_at, reward_threshold, span, write_markdown
from runs import NO_BOOTSTRAP_SUFFIX
from schedules import SCHEDULES


def parting_episode(run: FinishedRun, twin: FinishedRun) -> int | None:
    """The index of the first episode whose return or length differs between the twins (None: none does)."""
    count = min(len(run.returns), len(twin.returns))
    differs = (run.returns[:count] != twin.returns[:count]) | (run.lengths[:count] != twin.lengths[:count])
    return int(differs.argmax()) if differs.any() else None


def same_cpu(run: FinishedRun, twin: FinishedRun) -> str:
    """'yes' where both twins trained on one CPU model, else 'no' ('not recorded': a run that does not say)."""
    cpus = [{session.get("cpu") for session in sessions} if sessions else set() for sessions in (run.sessions,
                                                                                                twin.sessions)]
    if not all(cpus) or None in cpus[0] | cpus[1]:
        return NOT_RECORDED
    return "yes" if cpus[0] == cpus[1] and len(cpus[0]) == 1 else "no"


def twins_table(runs: list[FinishedRun], out: Path) -> list[str]:
    """Per task and strategy with twins, the range over their seeds: where they part (the fraction of T at which the
    first differing episode ends), how many times later the study's twin first reaches the task's threshold, and how
    its 100-episode mean at T/2 and its Metric II differ; and how many pairs trained on one CPU model. Per pair in
    the CSV."""
    by_key = {(run.env_id, run.schedule, run.seed, run.variant): run for run in runs}
    pairs = [(run, by_key[key]) for run in runs if run.variant == "" and (
        key := (run.env_id, run.schedule, run.seed, NO_BOOTSTRAP_SUFFIX)) in by_key]
    tasks = ordered_tasks({run.env_id for run, _ in pairs})
    schedules = ordered({run.schedule for run, _ in pairs}, SCHEDULES)
    pairs.sort(key=lambda pair: (tasks.index(pair[0].env_id), schedules.index(pair[0].schedule), pair[0].seed))
    header = ["task", "strategy", "seeds", "part at", "threshold reached later", "at T/2", "Metric II", "one CPU"]
    rows, csv_rows = [], [["task", "strategy", "seed", "parting episode", "part at", "threshold reached later",
                           "at T/2", "Metric II", "one CPU"]]
    for (env_id, schedule), cell in itertools.groupby(pairs, key=lambda pair: (pair[0].env_id, pair[0].schedule)):
        group, threshold, seeds = list(cell), reward_threshold(env_id), []
        for run, twin in group:
            episode = parting_episode(run, twin)
            reached = [None if threshold is None else reached_at(r, threshold) for r in (run, twin)]
            seeds.append((None if episode is None else run.steps[episode] / run.total_timesteps,
                          reached[1] / reached[0] if None not in reached else None,
                          None if None in (run.at_half, twin.at_half) else twin.at_half - run.at_half,
                          twin.metric_two - run.metric_two, same_cpu(run, twin)))
            csv_rows.append([env_id, schedule, str(run.seed), "" if episode is None else str(episode),
                             *("" if value is None else f"{value:.4f}" for value in seeds[-1][:4]), seeds[-1][4]])
        columns = [[value for value in column if value is not None] for column in zip(*seeds, strict=True)]
        rows.append([env_id, schedule, str(len(group)), span(columns[0], "{:.2f}"),
                     span(columns[1], "{:.1f}×"), span(columns[2], "{:.1f}"), span(columns[3], "{:.1f}"),
                     tally(columns[4])])
    if not rows:
        return []
    with open(out / "twins.csv", "w", newline="") as file:
        csv.writer(file).writerows(csv_rows)
    return [write_markdown(out / "twins.md", header, rows, "Twin runs, the study's time limits against bootstrapped "
                           "ones: where they part, and what changes", f"the range over seeds of each pair's "
                           f"{variant_title(NO_BOOTSTRAP_SUFFIX)} twin against its {variant_title('')} one: the "
                           "fraction of T by which they part, how many times later the twin reaches the task's "
                           "threshold, and the difference of its 100-episode mean at T/2 and of its Metric II")]
