"""The tables: each function writes its tables for one variant of the runs (NAME.md and NAME.csv) and returns their
Markdown."""

from __future__ import annotations

import csv
import itertools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from scipy import stats

from reporting.figures import improvement_figure
from reporting.finished import (
    BASELINE,
    GAITS,
    LAST_EPISODES,
    METRICS,
    MIN_SEEDS,
    THRESHOLDS,
    VARIANT_TITLES,
    FinishedRun,
    Reference,
    ReportError,
    grid_seeds,
    ordered_tasks,
    variant_parts,
)
from reporting.statistics import (
    agreement,
    holm,
    how_made,
    improvement_estimates,
    improvement_probability,
    mean_std,
    per_cell,
    probability_of_improvement,
    seeds_for_power,
    t_test_power,
    tally,
    welch_interval,
)
from runs import ENVPOOL_SUFFIX, NO_BOOTSTRAP_SUFFIX
from schedules import FLOOR, SCHEDULES
from tasks import EXTENSIONS, TASK_GROUPS, MissingPackage, gymnasium_id, register, study_tasks


@dataclass
class Variant:
    """One time-limit variant's runs, and what every table function reads of them."""

    runs: list[FinishedRun]
    envs: list[str]  # its tasks, in the study's order
    schedules: list[str]  # its strategies, in the registry's order
    out: Path
    suffix: str  # of its file names
    title: str
    references: list[Reference]
    cells: dict = field(init=False)  # metric label → (task, strategy) → the metric of each seed
    cell_seeds: dict = field(init=False)  # (task, strategy) → its seeds, in order
    seeds: frozenset[int] = field(init=False)  # the grid's (finished.grid_seeds)
    forest: dict = field(init=False, default_factory=dict)  # P(improves) per set of tasks (improvement_tables)

    def __post_init__(self):
        self.cells = {label: per_cell(self.runs, metric) for label, metric in METRICS.items()}
        self.cell_seeds = per_cell(self.runs, "seed")
        self.seeds = grid_seeds(seeds.tolist() for seeds in self.cell_seeds.values())

    def grid_values(self, label: str, env_id: str, schedule: str) -> np.ndarray | None:
        """The cell's metric on the grid's seeds alone, in seed order; None unless it has every one of them."""
        seeds = self.cell_seeds.get((env_id, schedule))
        if seeds is None or not self.seeds <= set(seeds.tolist()):
            return None
        return self.cells[label][(env_id, schedule)][np.isin(seeds, sorted(self.seeds))]

    @property
    def article(self) -> Reference | None:
        """The article's tables among the references (None where they were not given)."""
        return next((reference for reference in self.references if reference.name == "article"), None)

    def runs_of(self, env_id: str, schedule: str) -> list[FinishedRun]:
        """The task's runs of the strategy, by seed."""
        return sorted((run for run in self.runs if (run.env_id, run.schedule) == (env_id, schedule)),
                      key=lambda run: run.seed)

    def seed_note(self, count: int) -> str:
        """'n=COUNT' where the count is not the grid's, or too few for a mark; else ''."""
        return f"n={count}" if count != len(self.seeds) or count < MIN_SEEDS else ""

    def ours(self, values: np.ndarray, seed_note: bool = True) -> str:
        """Mean ± std over seeds, with its seed note (unless `seed_note` is False: the caller gives it)."""
        mean, std = mean_std(values)
        cell = f"{mean:.1f} ± {std:.1f}" if len(values) > 1 else f"{mean:.1f}"
        note = self.seed_note(len(values)) if seed_note else ""
        return f"{cell} ({note})" if note else cell

    def write(self, name: str, header: list[str], rows: list[list[str]], title: str, note: str = "",
              csv_rows=None) -> str:
        """NAME.csv (`csv_rows`, else `rows`) and NAME.md, with the variant's suffix; returns the Markdown. The
        variant is said in the note under the title."""
        path = self.out / f"{name}{self.suffix}"
        with open(path.with_suffix(".csv"), "w", newline="") as file:
            csv.writer(file).writerows(csv_rows or [header, *rows])
        return write_markdown(path.with_suffix(".md"), header, rows, title, f"{note}; {self.title}" if note else
                              self.title)


TITLE_LENGTH = 120  # the most a table's title may take; what more it has to say goes in the note under it


def write_markdown(path: Path, header: list[str], rows: list[list[str]], title: str, note: str = "") -> str:
    """A table's Markdown, a short title (at most TITLE_LENGTH characters) with a line of text under it."""
    if len(title) > TITLE_LENGTH:
        raise ValueError(f"a table's title takes at most {TITLE_LENGTH} characters: {title!r}")
    markdown = "\n".join([f"### {title}", "", *([note[0].upper() + note[1:] + ".", ""] if note else []),
                          "| " + " | ".join(header) + " |", "|" + "---|" * len(header),
                          *("| " + " | ".join(row) + " |" for row in rows)])
    path.write_text(markdown + "\n")
    return markdown


def metric_tables(variant: Variant) -> list[str]:
    sections = []
    for label, cells in variant.cells.items():
        what = "all training episodes" if label == "I" else f"the last {LAST_EPISODES} training episodes"
        rows = [[env_id, *(variant.ours(cells[(env_id, s)]) if (env_id, s) in cells else "—"
                           for s in variant.schedules)] for env_id in variant.envs]
        sections.append(variant.write(f"metric_{label}", ["task", *variant.schedules], rows,
                                      f"Metric {label}: mean return of {what}", "mean ± std over seeds"))
    return sections


def beside(variant: Variant, label: str, reference: Reference, env_id: str, schedule: str,
           ref_std: bool = True, seed_note: bool = True) -> tuple[str, list]:
    """One cell of ours (with its seed note unless `seed_note` is False) beside a reference's (its mean ± std, or its
    mean alone), with its mark ("—" where either has none), and its CSV row."""
    values, ref = variant.cells[label].get((env_id, schedule)), reference.cells.get((label, env_id, schedule))
    if values is None or ref is None:
        return "—" if values is None else f"{variant.ours(values, seed_note)} · —", []
    mark, (mean, std) = agreement(values, ref), mean_std(values)
    ref_text = f"{ref[0]:.1f} ± {ref[1]:.1f}" if ref_std else f"{ref[0]:.1f}"
    return (f"{variant.ours(values, seed_note)} · {ref_text} {mark}".rstrip(),
            [env_id, schedule, f"{mean:.3f}", f"{std:.3f}", str(len(values)), f"{ref[0]:.3f}", f"{ref[1]:.3f}",
             str(ref[2]), ref[3], mark])


def reference_tables(variant: Variant) -> list[str]:
    sections = []
    for label, reference in itertools.product(variant.cells, variant.references):
        cells = [[beside(variant, label, reference, env_id, s) for s in variant.schedules] for env_id in variant.envs]
        rows = [[env_id, *(text for text, _ in row)] for env_id, row in zip(variant.envs, cells, strict=True)]
        csv_rows = [csv_row for row in cells for _, csv_row in row if csv_row]
        marks = [csv_row[-1] for csv_row in csv_rows]
        counted = ", ".join(f"{marks.count(m)} {m}" for m in ("≈", "↑", "↓", "(≈)", "(↑)", "(↓)") if marks.count(m))
        unmarked = f", {marks.count('')} without a mark (too few seeds)" if "" in marks else ""
        header = ["task", "strategy", "mean", "std", "seeds", "ref_mean", "ref_std", "ref_seeds", "ref_std_over",
                  "agreement"]
        sections.append(variant.write(f"metric_{label}_vs_{reference.name}", ["task", *variant.schedules], rows,
                                      f"Metric {label}, ours · {reference.name.replace('_', ' ')} (mean ± std)",
                                      f"{counted}{unmarked}", [header, *csv_rows]))
    return sections


HEADLINE_VARIANTS = ("", NO_BOOTSTRAP_SUFFIX)  # the study's two readings; other ways of making runs have their tables


def headline_table(variants: list[Variant], out: Path) -> str:
    """Metric II beside the first reference's mean, on its tasks: those of the default variant, then as the study
    ran. The reference's std, which the mark weighs, is left to the full tables, and a row whose cells share one seed
    count below the most gives it once, beside the task, to keep the headline short."""
    reference, schedules = variants[0].references[0], variants[0].schedules
    rows = []
    for variant in (v for v in variants if v.suffix in HEADLINE_VARIANTS):
        for env_id in (e for e in variant.envs if any(key[1] == e for key in reference.cells)):
            counts = {len(variant.cells["II"][(env_id, s)]) for s in schedules if (env_id, s) in variant.cells["II"]}
            shared = variant.seed_note(counts.pop()) if len(counts) == 1 else ""
            cells = [beside(variant, "II", reference, env_id, s, ref_std=False, seed_note=not shared)[0]
                     for s in schedules]
            labels = [VARIANT_TITLES[part][1] for part in variant_parts(variant.suffix)] + ([shared] if shared else [])
            rows.append([env_id + (f" ({', '.join(labels)})" if labels else ""), *cells])
    return write_markdown(out / "headline.md", ["task", *schedules], rows, f"Metric II, ours (mean ± std) · "
                          f"{reference.name.replace('_', ' ')} (mean)", "marked as in the full tables: time limits "
                          "bootstrapped, and as the study ran where it was run")


def best_count_table(variant: Variant) -> list[str]:
    """Per strategy, the number of tasks where its mean was the highest, over the tasks where every strategy has runs
    (a task where only some ran would credit those); a tie counts for each tied strategy. The study's tasks are
    counted together (best_counts, at most the study's nine), and each group that extends the study on its own
    (best_counts_mujoco): their tasks are not the study's."""
    complete = [env_id for env_id in variant.envs if all((env_id, s) in variant.cells["I"] for s in variant.schedules)]
    groups = {"": ("the study's tasks", [env_id for env_id in complete if env_id in study_tasks()])}
    for group in EXTENSIONS:
        groups[f"_{group}"] = (f"the {group} tasks, beyond the study",
                               [env_id for env_id in complete if env_id in TASK_GROUPS[group]])
    written = []
    for name, (which, counted) in groups.items():
        if not counted:  # a variant of the robots alone (--settings cleanrl) has no study task to count
            continue
        counts = {label: dict.fromkeys(variant.schedules, 0) for label in variant.cells}
        for (label, cells), env_id in itertools.product(variant.cells.items(), counted):
            means = {s: cells[(env_id, s)].mean() for s in variant.schedules}
            for schedule, mean in means.items():
                counts[label][schedule] += bool(np.isclose(mean, max(means.values())))
        rows = [[schedule, *(str(counts[label][schedule]) for label in variant.cells)]
                for schedule in variant.schedules]
        written.append(variant.write(f"best_counts{name}", ["strategy", "Metric I", "Metric II"], rows,
                                     "Tasks in which each strategy had the best mean", f"of {which}, the "
                                     f"{len(counted)} where every strategy ran; a tie counts for each tied strategy"))
    return written


def ranked(means: dict[str, float]) -> str:
    """The strategies by their means, highest first: "a > b = c" where b's and c's means are equal."""
    order = sorted(means, key=lambda schedule: -means[schedule])  # a stable sort: equal means keep the grid's order
    return order[0] + "".join((" = " if np.isclose(means[before], means[after]) else " > ") + after
                              for before, after in itertools.pairwise(order))


def order_table(variant: Variant) -> list[str]:
    """Per task where every strategy ran: the strategies ranked by their Metric II mean, beside the article's ranking
    by its Table III where it has all of them, so that a reading's "the order holds" is the table's."""
    article = variant.article
    cells, rows = variant.cells["II"], []
    for env_id in (e for e in variant.envs if all((e, s) in cells for s in variant.schedules)):
        ours = ranked({s: cells[(env_id, s)].mean() for s in variant.schedules})
        reference = {s: article.cells.get(("II", env_id, s)) for s in variant.schedules} if article else {}
        theirs = ranked({s: cell[0] for s, cell in reference.items()}) if reference and all(reference.values()) else "—"
        rows.append([env_id, span([len(cells[(env_id, s)]) for s in variant.schedules]), ours, theirs,
                     "—" if theirs == "—" else "yes" if ours == theirs else "no"])
    return [variant.write("order", ["task", "seeds", "ours", "the article's", "same order"], rows,
                          "The strategies ranked by their Metric II mean", "highest first, = where two means are "
                          "equal; the tasks where every strategy ran")] if rows else []


def registered_spec(env_id: str) -> gym.envs.registration.EnvSpec | None:
    """gymnasium's spec of the task (None: not registered here, or its package is missing)."""
    try:
        register(env_id)
        return gym.spec(gymnasium_id(env_id))
    except (gym.error.Error, MissingPackage):
        return None


def reward_threshold(env_id: str) -> float | None:
    if env_id in THRESHOLDS:
        return THRESHOLDS[env_id]
    spec = registered_spec(env_id)
    return spec and spec.reward_threshold


def reached_at(run: FinishedRun, threshold: float) -> int | None:
    """The global step of the first episode that brings the mean of the last 100 episodes to `threshold`."""
    if len(run.returns) < LAST_EPISODES:
        return None
    # Sums, not means: a window of integer returns whose mean is exactly the threshold stays exactly at it.
    sums = np.convolve(run.returns, np.ones(LAST_EPISODES), mode="valid")
    reached = np.flatnonzero(sums >= threshold * LAST_EPISODES)
    return int(run.steps[reached[0] + LAST_EPISODES - 1]) if len(reached) else None


def threshold_table(variant: Variant) -> list[str]:
    """Per task with a threshold and strategy: 'k/n at lo–hi', k of its n runs reaching it, at these fractions of T."""
    rows, csv_rows = [], []
    for env_id in variant.envs:
        if (threshold := reward_threshold(env_id)) is None:
            continue
        row = [env_id, f"{threshold:g}"]
        for schedule in variant.schedules:
            runs, fractions = variant.runs_of(env_id, schedule), []
            for run in runs:
                step, reached = reached_at(run, threshold), ("", "")
                if step is not None:
                    fractions.append(step / run.total_timesteps)
                    reached = (str(step), f"{fractions[-1]:.3f}")
                csv_rows.append([env_id, str(float(threshold)), schedule, str(run.seed), *reached])
            cell = f"{len(fractions)}/{len(runs)}" if runs else "—"
            if fractions:
                low, high = f"{min(fractions):.2f}", f"{max(fractions):.2f}"
                cell += f" at {low}" + (f"–{high}" if high != low else "")
            row.append(cell)
        rows.append(row)
    header = ["task", "threshold", "strategy", "seed", "reached_at_step", "fraction_of_T"]
    return [variant.write("threshold", ["task", "threshold", *variant.schedules], rows,
                          f"Runs whose mean of {LAST_EPISODES} consecutive training episodes reaches the task's "
                          "threshold", "how many, and at what fraction of their steps (the range over those runs)",
                          [header, *csv_rows])] if rows else []


def welch_against_baseline(values: np.ndarray, baseline: np.ndarray) -> tuple[float, float, str] | None:
    """The 95% Welch interval of mean(values) − mean(baseline) and its reading ("better" or "worse" where it leaves
    out 0), or None unless each side has MIN_SEEDS seeds: the one rule of every interval against constant."""
    if min(len(values), len(baseline)) < MIN_SEEDS:
        return None
    low, high = welch_interval(values, baseline)
    return low, high, "better" if low > 0 else "worse" if high < 0 else "no clear difference"


def welch_table(variant: Variant) -> list[str]:
    rows = []
    cells = variant.cells["II"]
    for env_id, schedule in itertools.product(variant.envs, variant.schedules):
        values, baseline = cells.get((env_id, schedule)), cells.get((env_id, BASELINE))
        if schedule == BASELINE or values is None or baseline is None:
            continue
        difference = f"{values.mean() - baseline.mean():.1f}"
        if (interval := welch_against_baseline(values, baseline)) is None:
            rows.append([env_id, schedule, difference, "—", "—", f"needs {MIN_SEEDS} seeds or more on each side"])
            continue
        low, high, verdict = interval
        rows.append([env_id, schedule, difference, f"{low:.1f}", f"{high:.1f}", verdict])
    return [variant.write("welch_ci", ["task", "strategy", "difference", "CI low", "CI high", "reading"], rows,
                          f"Metric II minus {BASELINE}'s: 95% Welch t confidence interval over seeds")]


IMPROVEMENT_HEADER = ["strategy", "P(improves on constant)", "CI low", "CI high"]


def improvement_rows(estimates: dict) -> list[list[str]]:
    """A probability-of-improvement table's rows: each strategy's point estimate and 95% CI."""
    return [[schedule, f"{point:.2f}", f"{low:.2f}", f"{high:.2f}"] for schedule, (point, low, high)
            in estimates.items()]


def improvement_cells(variant: Variant) -> tuple[dict, list[str]] | None:
    """Metric II per (task, strategy) on the grid's seeds, and the study's tasks where every strategy has them all."""
    cells = {(env_id, s): variant.grid_values("II", env_id, s) for env_id in variant.envs for s in variant.schedules}
    tasks = [env_id for env_id in variant.envs if len(variant.seeds) >= MIN_SEEDS and env_id in study_tasks()
             and all(cells[(env_id, s)] is not None for s in variant.schedules)]
    if not tasks or BASELINE not in variant.schedules or len(variant.schedules) < 2:
        return None
    return cells, tasks


def improvement_tables(variant: Variant) -> list[str]:
    """P(improves on constant) over the study's tasks, and over each of its task groups' share of them (the groups
    that extend the study have theirs in reporting/robots.py, across variants)."""
    if (found := improvement_cells(variant)) is None:
        return []
    cells, tasks = found
    sets = {"": tasks, **{f"_{group}": [env_id for env_id in tasks if env_id in members]
                          for group, members in TASK_GROUPS.items() if group not in EXTENSIONS}}
    sections, forest = [], {}
    for name, subset in sets.items():
        if not subset or (name and subset == tasks):
            continue
        estimates = forest[name.lstrip("_") or f"all {len(subset)} study tasks"] = probability_of_improvement(
            cells, subset, variant.schedules)
        sections.append(variant.write(f"improvement{name}", IMPROVEMENT_HEADER, improvement_rows(estimates),
                                      f"Probability that a run of the strategy has a higher Metric II than a run of "
                                      f"{BASELINE} on the same task", f"rliable's, the mean over {', '.join(subset)}, "
                                      "with 95% stratified bootstrap CIs"))
        improvement_figure(variant.out / f"improvement{name}{variant.suffix}.png", estimates, subset, variant.title)
    # the forest plot's bands (report.py draws it): each group's, then all the tasks'
    variant.forest = {name: forest[name] for name in sorted(forest, key=lambda name: name.startswith("all"))}
    return sections


def welch_p(ours: np.ndarray, theirs: np.ndarray) -> float:
    """Welch's p-value of two samples; for two without spread, 1 where they are equal, else 0."""
    if np.ptp(ours) == np.ptp(theirs) == 0:
        return 1.0 if ours[0] == theirs[0] else 0.0
    with warnings.catch_warnings():  # scipy's notice when the values are all but equal: the p-value stands
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_ind(ours, theirs, equal_var=False).pvalue)


def comparison_table(runs: list[FinishedRun], against: list[FinishedRun], out: Path, names: tuple[str, str]) -> str:
    """Metric II of each cell of `runs` beside the same cell (task, strategy, variant and seeds) of `against`, runs
    made another way (a population against one process per run): each side's mean ± std, Welch's p-value, ≈ where
    p ≥ 0.01 (both without spread: where equal), and the probability that a run of `runs` has the higher Metric II,
    per cell and over each task's cells (rliable, 95% stratified bootstrap CI)."""
    keyed = {(run.env_id, run.schedule, run.seed, run.variant): run for run in against}
    cells = {}
    for run in sorted(runs, key=lambda run: run.seed):
        other = keyed.get((run.env_id, run.schedule, run.seed, run.variant))
        if other is None:
            raise ReportError(f"--against has no run for {run.path}")
        cells.setdefault((run.variant, run.env_id, run.schedule), []).append(
            (run.metric_two, other.metric_two))
    header = ["task", "strategy", "seeds", names[0], names[1], "Welch p", "after Holm", "agrees",
              f"P({names[0]} > {names[1]})"]
    rows, by_task, tasks, p_values = [], {}, ordered_tasks({env_id for _, env_id, _ in cells}), []
    for (variant, env_id, schedule), pairs in sorted(cells.items(), key=lambda item: (
            item[0][0], tasks.index(item[0][1]), list(SCHEDULES).index(item[0][2]))):
        ours, theirs = (np.array(side) for side in zip(*pairs, strict=True))
        p_values.append(welch_p(ours, theirs))
        task = env_id + variant
        by_task.setdefault(task, []).append((ours, theirs))
        rows.append([task, schedule, str(len(ours)), "{:.1f} ± {:.1f}".format(*mean_std(ours)),
                     "{:.1f} ± {:.1f}".format(*mean_std(theirs)), f"{p_values[-1]:.3f}", "",
                     "≈" if p_values[-1] >= 0.01 else "✗",
                     f"{improvement_probability(ours[:, None], theirs[:, None]):.2f}"])
    for row, adjusted in zip(rows, holm(p_values), strict=True):
        row[6] = f"{adjusted:.3f}"
    estimates = improvement_estimates({task: [np.stack([ours for ours, _ in pairs], axis=1),
                                              np.stack([theirs for _, theirs in pairs], axis=1)]
                                       for task, pairs in by_task.items()})
    for task, (point, low, high) in estimates.items():
        rows.append([task, "all", str(sum(len(ours) for ours, _ in by_task[task])), "", "", "", "", "",
                     f"{point:.2f} ({low:.2f}-{high:.2f})"])
    with open(out / "comparison.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return write_markdown(out / "comparison.md", header, rows, f"Metric II, {names[0]} against {names[1]}, the "
                          "same task, strategy and seeds", f"Welch's p, ≈ where p ≥ 0.01, beside it after Holm's "
                          f"adjustment for the table's {len(p_values)} tests, and the probability of the higher Metric "
                          "II (all: over the task's cells, 95% CI)")


def backend_table(runs: list[FinishedRun], out: Path) -> list[str]:
    """The learning check of --env-backend envpool: Metric II of each seed run on EnvPool's envs beside the same task,
    strategy, settings and seed on gymnasium's, each side's mean ± std, and Welch's p (≈ where p ≥ 0.05) once both
    sides have MIN_SEEDS seeds."""
    keyed = {(run.env_id, run.schedule, run.seed, run.variant): run for run in runs}
    cells = {}
    for run in sorted(runs, key=lambda run: run.seed):
        variant = run.variant.replace(ENVPOOL_SUFFIX, "")
        if variant != run.variant and (twin := keyed.get((run.env_id, run.schedule, run.seed, variant))):
            cells.setdefault((run.env_id, variant, run.schedule), []).append((run.seed, twin.metric_two,
                                                                              run.metric_two))
    if not cells:
        return []
    header = ["task", "strategy", "seeds", "gymnasium, each seed", "EnvPool, each seed", "gymnasium", "EnvPool",
              "Welch p", "after Holm", "agrees"]
    rows, tasks, p_values = [], ordered_tasks({env_id for env_id, _, _ in cells}), []
    for (env_id, variant, schedule), seeds in sorted(cells.items(), key=lambda item: (
            tasks.index(item[0][0]), item[0][1], list(SCHEDULES).index(item[0][2]))):
        numbers, gymnasium, envpool = (np.array(side) for side in zip(*seeds, strict=True))
        tested = len(numbers) >= MIN_SEEDS
        p_value = welch_p(envpool, gymnasium) if tested else float("nan")
        p_values.append(p_value)
        rows.append([env_id + variant, schedule, ", ".join(str(seed) for seed in numbers),
                     ", ".join(f"{value:.1f}" for value in gymnasium), ", ".join(f"{value:.1f}" for value in envpool),
                     *(("{:.1f} ± {:.1f}" if len(side) > 1 else "{:.1f}").format(*mean_std(side))
                       for side in (gymnasium, envpool)),
                     f"{p_value:.2f}" if tested else "—", "", ("≈" if p_value >= 0.05 else "✗") if tested else ""])
    for row, adjusted in zip(rows, holm(p_values), strict=True):
        row[8] = "—" if math.isnan(adjusted) else f"{adjusted:.2f}"
    with open(out / "backends.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return [write_markdown(out / "backends.md", header, rows, "Metric II on EnvPool's envs and on gymnasium's, the "
                           "same task, settings, strategy and seeds", f"Welch's p, ≈ where p ≥ 0.05, with "
                           f"{MIN_SEEDS} seeds or more on each side, beside it after Holm's adjustment for the "
                           f"table's {sum(not math.isnan(p) for p in p_values)} tests; each run's gait in gaits.md")]


def gait_table(runs: list[FinishedRun], out: Path) -> list[str]:
    """Per run of a task in GAITS, every variant (the calibration of a task's settings): its deterministic
    evaluation, Metric II, and whether it moves (evaluation above the task's level) or stays put."""
    rows = []
    for env_id, (level, moves, stays) in GAITS.items():
        for run in sorted((run for run in runs if run.env_id == env_id), key=lambda run: (run.variant, run.schedule,
                                                                                           run.seed)):
            gait = "" if run.evaluation is None else moves if run.evaluation > level else stays
            rows.append([env_id + run.variant, run.schedule, str(run.seed), "—" if run.evaluation is None else
                         f"{run.evaluation:.1f}", f"{run.metric_two:.1f}", gait])
    if not rows:
        return []
    header = ["task", "strategy", "seed", "evaluation", "Metric II", "gait"]
    with open(out / "gaits.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    levels = "; ".join(f"{env_id}: {moves} above an evaluation of {level:g}, else {stays}"
                       for env_id, (level, moves, stays) in GAITS.items())
    return [write_markdown(out / "gaits.md", header, rows, "Each run's deterministic evaluation, Metric II and gait, "
                           "by variant", levels)]


def span(values, form: str = "{:g}") -> str:
    """'low–high' of `values` in `form`, or the one value where they round alike; '—' where there are none."""
    if not len(values):
        return "—"
    low, high = form.format(min(values)), form.format(max(values))
    return low if low == high else f"{low} to {high}" if "-" in low + high else f"{low}–{high}"


def movavg_table(variant: Variant) -> list[str]:
    """movavg's ε as its runs used it (updates.csv): when it first sits at its floor ε_lb, for what share of the
    updates, for what share at its ceiling ε_ub (where it is a constant ε0 unless --clip-upper), where it ends, and
    how high it climbs after the floor; per task the range over seeds, per run in the CSV."""
    runs = sorted((run for run in variant.runs if run.schedule == "movavg" and len(run.clip_ranges)),
                  key=lambda run: (variant.envs.index(run.env_id), run.seed))
    header = ["task", "seeds", "floor", "at the floor", "first update at the floor", "share of updates at the floor",
              "share of updates at the ceiling", "ε at the end", "highest ε after the floor"]
    csv_rows, per_task = [["task", "seed", "floor", "updates", "first update at the floor",
                           "share of updates at the floor", "share of updates at the ceiling", "ε at the end",
                           "highest ε after the floor"]], {}
    for run in runs:
        floor = run.clip_lower if run.clip_lower is not None else FLOOR.of(run.clip_init)
        ceiling = run.clip_upper if run.clip_upper is not None else run.clip_init
        at_floor, at_ceiling = (np.isclose(run.clip_ranges, bound, rtol=0, atol=1e-9)  # clamped: exactly the bound
                                for bound in (floor, ceiling))
        first = int(np.argmax(at_floor)) + 1 if at_floor.any() else None
        highest = float(run.clip_ranges[first - 1:].max()) if first else float("nan")
        per_task.setdefault(run.env_id, []).append((floor, first, at_floor.mean(), at_ceiling.mean(),
                                                    run.clip_ranges[-1], highest))
        csv_rows.append([run.env_id, str(run.seed), f"{floor:g}", str(len(run.clip_ranges)), str(first or ""),
                         f"{at_floor.mean():.3f}", f"{at_ceiling.mean():.3f}", f"{run.clip_ranges[-1]:.3f}",
                         f"{highest:.3f}" if first else ""])
    rows = []
    for env_id, seeds in per_task.items():
        floored = [seed for seed in seeds if seed[1] is not None]
        rows.append([env_id, str(len(seeds)), span([seed[0] for seed in seeds]), f"{len(floored)}/{len(seeds)}",
                     span([seed[1] for seed in floored]), span([100 * seed[2] for seed in seeds], "{:.0f}%"),
                     span([100 * seed[3] for seed in seeds], "{:.0f}%"), span([seed[4] for seed in seeds], "{:.2f}"),
                     span([seed[5] for seed in floored], "{:.2f}")])
    return [variant.write("movavg", header, rows, "movavg's ε as its runs used it", "the range over seeds; its "
                          "ceiling is ε_ub, ε0 unless --clip-upper", csv_rows)] if rows else []


def time_limit(run: FinishedRun) -> int | None:
    """The run's episode time limit: its own setting, else the one its env is registered with."""
    if run.time_limit:
        return run.time_limit
    spec = registered_spec(run.env_id)
    return spec and spec.max_episode_steps


def seed_ranges_table(variant: Variant) -> list[str]:
    """Per task and strategy, the range over its seeds of Metric II, of the mean of the last 100 episodes by T/2 and
    of the gain from there to the end, and of the share of episodes cut at the time limit (all, and the last 100)."""
    header = ["task", "strategy", "seeds", "Metric II", "at T/2", "gain from T/2", "episodes at the time limit",
              "last 100 at the time limit"]
    rows, csv_rows = [], [["task", "strategy", "seed", "Metric II", "at T/2", "gain from T/2",
                           "episodes at the time limit", "last 100 at the time limit"]]
    for env_id, schedule in itertools.product(variant.envs, variant.schedules):
        runs = variant.runs_of(env_id, schedule)
        if not runs:
            continue
        seeds = []
        for run in runs:
            limit = time_limit(run)
            at_limit = run.lengths == limit if limit else None
            seeds.append((run.metric_two, run.at_half, None if run.at_half is None else run.metric_two - run.at_half,
                          None if at_limit is None else at_limit.mean(),
                          None if at_limit is None else at_limit[-LAST_EPISODES:].mean()))
            csv_rows.append([env_id, schedule, str(run.seed), *("" if value is None else f"{value:.4f}"
                                                                for value in seeds[-1])])
        columns = [[value for value in column if value is not None] for column in zip(*seeds, strict=True)]
        rows.append([env_id, schedule, str(len(runs)), *(span(column, "{:.1f}") for column in columns[:3]),
                     *(span([100 * value for value in column], "{:.0f}%") for column in columns[3:])])
    return [variant.write("seed_ranges", header, rows, "The range over seeds of Metric II, of the 100-episode mean at "
                          "T/2 and of the gain from there", "and the share of episodes that end at the time limit, "
                          "over the run and over its last 100 (per run in the CSV)", csv_rows)] if rows else []


def power_table(variant: Variant) -> list[str]:
    """Per task and strategy: could our seeds see the article's gap to constant (Metric II, its Table III)? The gap,
    our two cells' pooled std, the power of a 5%-level t-test at our seeds and the seeds a side that 80% needs."""
    article = variant.article
    if article is None:
        return []
    cells, rows = variant.cells["II"], []
    for env_id, schedule in itertools.product(variant.envs, variant.schedules):
        ours, baseline = cells.get((env_id, schedule)), cells.get((env_id, BASELINE))
        theirs, theirs_baseline = (article.cells.get(("II", env_id, s)) for s in (schedule, BASELINE))
        if schedule == BASELINE or any(cell is None for cell in (ours, baseline, theirs, theirs_baseline)) or min(
                len(ours), len(baseline)) < MIN_SEEDS:
            continue
        gap = theirs[0] - theirs_baseline[0]
        pooled = math.sqrt(((len(ours) - 1) * ours.var(ddof=1) + (len(baseline) - 1) * baseline.var(ddof=1))
                           / (len(ours) + len(baseline) - 2))
        seeds = min(len(ours), len(baseline))
        if pooled == 0:  # no spread on either side (CartPole's 500.0): a t-test says nothing
            rows.append([env_id, schedule, f"{gap:.1f}", "0.0", str(seeds), "—", "—"])
            continue
        needed = seeds_for_power(gap, pooled)
        rows.append([env_id, schedule, f"{gap:.1f}", f"{pooled:.1f}", str(seeds),
                     f"{t_test_power(gap, pooled, seeds):.2f}", str(needed) if needed else "over 1000"])
    return [variant.write("power", ["task", "strategy", "article's gap to constant", "pooled std", "seeds",
                                    "power at these seeds", "seeds for 80%"], rows,
                          "Could our seeds see the article's Metric II gap to constant?", "a 5%-level two-sample "
                          "t-test's power (noncentral t) at our pooled std")] if rows else []


def compute_table(variant: Variant) -> list[str]:
    rows = []
    for env_id in variant.envs:
        runs = [run for run in variant.runs if run.env_id == env_id]
        seconds = np.array([run.core_seconds for run in runs])
        timed = not np.isnan(seconds).any()  # summary.json's time: all of them, or the totals would mislead
        rate = sum(run.total_timesteps for run in runs) / seconds.sum() if timed else float("nan")
        rows.append([env_id, str(len(runs)), f"{seconds.sum() / 3600:.2f}" if timed else "—",
                     f"{seconds.mean() / 60:.1f}" if timed else "—", f"{rate:,.0f}" if timed else "—",
                     *(tally(facts) for facts in zip(*map(how_made, runs), strict=True))])
    header = ["task", "runs", "core-hours", "minutes per run", "steps/s", "CPU", "compiled", "runs a process"]
    return [variant.write("compute", header, rows, "Training time, the CPU, whether the loss was compiled (--compile) "
                          "and the runs that shared a process", "one core per process, shared among its runs; summed "
                          "over resumes, evaluation left out")]


TABLES: tuple[Callable[[Variant], list[str]], ...] = (metric_tables, reference_tables, threshold_table,
                                                      best_count_table, order_table, welch_table,
                                                      improvement_tables, movavg_table, power_table,
                                                      seed_ranges_table, compute_table)
