"""The study's tables and figures from a directory of finished runs, beside the article's and the authors' numbers.

    python report.py results                                  # writes results/report/
    python report.py runs/paper --out DIR --reference references/article_tables.tsv
    python report.py results --reference references/article_tables.tsv --reference references/authors_runs.tsv \
        --readme README.md                                    # results/report/ and the README's Results tables

Reads every run directory under RUNS_DIR (config.json, episodes.csv, updates.csv, and summary.json or checkpoint.pt
to know that it finished) and writes, for each time-limit variant of the runs (the default, which bootstraps a
truncated episode, and --no-truncation-bootstrap, the study's handling; its files end in
__no-truncation-bootstrap):

    metric_I.md / .csv        Metric I: mean return over all training episodes, task × strategy, mean ± std over seeds
    metric_II.md / .csv       Metric II: mean return of the last 100 training episodes, the same way
    metric_I_vs_REF.md / .csv, metric_II_vs_REF.md / .csv
                              with --reference: ours beside the reference's mean ± std, and whether they agree
    best_counts.md / .csv     per strategy: in how many tasks it had the best mean, per metric
    bootstrap_ci.md / .csv    95% bootstrap CI of Metric II(strategy) − Metric II(constant), per task
    improvement.md / .csv / .png
                              probability that each strategy improves on constant (rliable), with 95% stratified
                              bootstrap CIs, over the tasks that have the most seeds
    compute.md / .csv         training time per task, in core-hours
    curves_classic.png, curves_box2d.png, curves_pybullet.png
                              learning curves: mean over seeds, a light std band and a dark standard-error band
    schedules.png             the five strategies, ε against t/T, with the ε that the movavg runs used
    clipped_objective.png     the clipped objective against r for Â > 0 and Â < 0 at a few t
    report.md                 all tables, and the runs that are missing or incomplete

Returns are the raw environment returns that the runs logged. Std is the sample std over seeds (ddof 1).
A run counts only when it finished; the report names every run that is missing (another run has its task,
strategy and seed values, but it is not there) or incomplete, instead of quietly averaging fewer seeds.

Agreement with a reference (the mark after each pair of numbers):
    ≈  they agree;  ↑ / ↓  ours is higher / lower beyond what the spread explains;  ?  nothing to tell it with.
    - Ours over n ≥ 2 seeds, the reference's std over seeds (the article's Table III): Welch's t-test from the two
      means, stds and seed counts (scipy's ttest_ind_from_stats); they agree when p ≥ 0.05.
    - Ours over n ≥ 2 seeds, the reference's std over episodes (the article's Table II, the authors' runs): that std
      says nothing of how a seed's mean varies, so our seeds' spread s stands for both sides. They agree when the
      reference's mean of m seeds lies in ours' 95% prediction interval for such a mean:
      mean ± t(0.975, n − 1) · s · sqrt(1/n + 1/m).
    - Ours over one seed: it agrees when it lies within 2 of the reference's stds of its mean, if that std is over
      seeds; otherwise there is no seed spread on either side, and the mark is ?.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import re
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
from scipy import stats  # noqa: E402

from envs import TASK_GROUPS, study_tasks  # noqa: E402
from runs import NO_BOOTSTRAP_SUFFIX, run_status  # noqa: E402
from schedules import SCHEDULES, make_clip_schedule  # noqa: E402

LAST_EPISODES = 100  # Metric II
BASELINE = "constant"
METRICS = {"I": "metric_one", "II": "metric_two"}
# Variants of the runs, by config["truncation_bootstrap"]: (file-name suffix, title).
VARIANTS = {True: ("", "time limits bootstrapped (the default)"),
            False: (NO_BOOTSTRAP_SUFFIX, "time limits as terminations, as the study's Stable-Baselines3 ran")}
IMPROVEMENT_RESAMPLES = 5000


class ReportError(Exception):
    """A bad input, reported as one line naming the flag or file."""


@dataclass
class Run:
    env_id: str
    schedule: str
    seed: int
    total_timesteps: int
    steps: np.ndarray  # global step at which each training episode ended
    returns: np.ndarray  # its raw return
    path: Path
    truncation_bootstrap: bool = True
    train_seconds: float = float("nan")
    clip_steps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # global step of each update
    clip_ranges: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the ε it used

    @property
    def metric_one(self) -> float:
        return float(self.returns.mean())

    @property
    def metric_two(self) -> float:
        return float(self.returns[-LAST_EPISODES:].mean())


# ----------------------------------------------------------------------------------------------------------------
# Reading runs and references
# ----------------------------------------------------------------------------------------------------------------


def load_runs(runs_dir: Path) -> tuple[list[Run], list[str]]:
    """The finished runs under `runs_dir`, and a line for each run that is incomplete or missing."""
    runs, keys, problems = [], set(), []
    for config_path in sorted(runs_dir.rglob("config.json")):
        run_dir = config_path.parent
        config = json.loads(config_path.read_text())
        key = (config["env_id"], config["clip_schedule"], int(config["seed"]), config.get("truncation_bootstrap", True))
        keys.add(key)
        status = run_status(run_dir)
        if status != "finished":
            problems.append(f"incomplete ({status}): {run_dir.relative_to(runs_dir)}")
            continue
        steps, returns = read_columns(run_dir / "episodes.csv", "global_step", "return")
        if len(returns) == 0:
            problems.append(f"finished without a single ended episode (budget below one episode?): "
                            f"{run_dir.relative_to(runs_dir)}")
            continue
        clip_steps, clip_ranges = read_columns(run_dir / "updates.csv", "global_step", "clip_range")
        summary = run_dir / "summary.json"
        seconds = json.loads(summary.read_text())["train_seconds"] if summary.exists() else float("nan")
        runs.append(Run(*key[:3], int(config["total_timesteps"]), steps.astype(int), returns, run_dir, key[3],
                        seconds, clip_steps, clip_ranges))
    for variant in {key[3] for key in keys}:
        variant_keys = {key for key in keys if key[3] == variant}
        envs, schedules, seeds = ({key[i] for key in variant_keys} for i in range(3))
        for key in sorted(set(itertools.product(envs, schedules, seeds, [variant])) - variant_keys):
            problems.append(f"missing: {key[0]} {key[1]} seed {key[2]}{VARIANTS[variant][0]}")
    return runs, problems


def read_columns(path: Path, *columns: str) -> list[np.ndarray]:
    if not path.exists():
        return [np.zeros(0) for _ in columns]
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    return [np.array([float(row[column]) for row in rows]) for column in columns]


REFERENCE_COLUMNS = ("reference", "metric", "env", "article_env", "strategy", "mean", "std", "seeds", "std_over")


@dataclass
class Reference:
    name: str  # as in file names: article, authors_runs
    cells: dict  # (metric, env, strategy) → (mean, std, seeds, std_over)


def read_reference(path: Path) -> Reference:
    """A reference table (references/*.tsv): tab-separated REFERENCE_COLUMNS, '#' lines are comments."""
    if not path.is_file():
        raise ReportError(f"--reference {path}: no such file")
    lines = [(number, line) for number, line in enumerate(path.read_text().splitlines(), 1)
             if line.strip() and not line.startswith("#")]
    if not lines or tuple(lines[0][1].split("\t")) != REFERENCE_COLUMNS:
        raise ReportError(f"--reference {path}: the first line that is not a comment must be the tab-separated "
                          f"header {' '.join(REFERENCE_COLUMNS)}")
    names, cells = set(), {}
    for number, line in lines[1:]:
        values = line.split("\t")
        if len(values) != len(REFERENCE_COLUMNS):
            raise ReportError(f"--reference {path}, line {number}: {len(values)} fields, expected "
                              f"{len(REFERENCE_COLUMNS)}")
        row = dict(zip(REFERENCE_COLUMNS, values, strict=True))
        try:
            mean, std, seeds = float(row["mean"]), float(row["std"]), int(row["seeds"])
        except ValueError:
            raise ReportError(f"--reference {path}, line {number}: mean and std must be numbers and seeds an "
                              "integer") from None
        if row["metric"] not in METRICS or row["std_over"] not in ("seeds", "episodes") or seeds < 1 or std < 0:
            raise ReportError(f"--reference {path}, line {number}: metric must be I or II, std_over seeds or "
                              "episodes, seeds >= 1 and std >= 0")
        names.add(row["reference"])
        cells[(row["metric"], row["env"], row["strategy"])] = (mean, std, seeds, row["std_over"])
    if len(names) != 1:
        raise ReportError(f"--reference {path}: the reference column must name one reference, found "
                          f"{', '.join(sorted(names)) or 'no rows'}")
    return Reference(names.pop(), cells)


def check_reference(reference: Reference, path: Path, envs: list[str], schedules: list[str]) -> None:
    """Every task and strategy of the runs must be in the reference, for both metrics."""
    for metric, env_id, schedule in itertools.product(METRICS, envs, schedules):
        if (metric, env_id, schedule) not in reference.cells:
            known_envs = sorted({key[1] for key in reference.cells})
            known = sorted({key[2] for key in reference.cells})
            what = (f"task {env_id} (it has {', '.join(known_envs)})" if env_id not in known_envs else
                    f"strategy {schedule} (it has {', '.join(known)})" if schedule not in known else
                    f"Metric {metric} of {env_id} {schedule}")
            raise ReportError(f"--reference {path}: has no {what}; the runs have it")


def ordered(values, order) -> list:
    """`values` in the order of `order`, then any others sorted."""
    values = set(values)
    return [v for v in order if v in values] + sorted(values - set(order))


# ----------------------------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------------------------


def per_cell(runs: list[Run], metric: str) -> dict[tuple[str, str], np.ndarray]:
    """(task, strategy) → the metric of each seed, in seed order."""
    cells = {}
    for run in sorted(runs, key=lambda run: run.seed):
        cells.setdefault((run.env_id, run.schedule), []).append(getattr(run, metric))
    return {key: np.array(values) for key, values in cells.items()}


def mean_std(values: np.ndarray) -> tuple[float, float]:
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else float("nan")


def best_counts(cells: dict, envs: list[str], schedules: list[str]) -> dict[str, int]:
    """Per strategy, the number of tasks where its mean was the highest (ties count for each tied strategy)."""
    counts = dict.fromkeys(schedules, 0)
    for env_id in envs:
        means = {s: cells[(env_id, s)].mean() for s in schedules if (env_id, s) in cells}
        if means:
            best = max(means.values())
            for schedule, mean in means.items():
                counts[schedule] += bool(np.isclose(mean, best))
    return counts


def bootstrap_difference(values: np.ndarray, baseline: np.ndarray, resamples: int = 10_000) -> tuple[float, float]:
    """95% percentile-bootstrap CI of mean(values) − mean(baseline), resampling seeds within each group (scipy)."""
    result = stats.bootstrap((values, baseline), lambda x, y, axis: x.mean(axis) - y.mean(axis), vectorized=True,
                             paired=False, n_resamples=resamples, confidence_level=0.95, method="percentile",
                             rng=np.random.default_rng(0))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def write_table(out: Path, name: str, header: list[str], rows: list[list[str]], title: str) -> str:
    """`name`.csv and `name`.md; returns the Markdown."""
    with open(out / f"{name}.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return markdown_table(out / f"{name}.md", header, rows, title)


def markdown_table(path: Path, header: list[str], rows: list[list[str]], title: str) -> str:
    markdown = "\n".join([f"### {title}", "", "| " + " | ".join(header) + " |",
                          "|" + "---|" * len(header), *("| " + " | ".join(row) + " |" for row in rows)])
    path.write_text(markdown + "\n")
    return markdown


def agreement(values: np.ndarray, reference: tuple[float, float, int, str]) -> str:
    """≈, ↑, ↓ or ?: whether our seeds' metric agrees with a reference cell (the rules are in the docstring above)."""
    ref_mean, ref_std, ref_seeds, std_over = reference
    mean = float(values.mean())
    if len(values) >= 2:
        std = float(values.std(ddof=1))
        if std_over == "seeds" and ref_seeds >= 2:
            if std == 0 and ref_std == 0:
                agrees = mean == ref_mean
            else:
                agrees = stats.ttest_ind_from_stats(mean, std, len(values), ref_mean, ref_std, ref_seeds,
                                                    equal_var=False).pvalue >= 0.05
        else:
            half_width = stats.t.ppf(0.975, len(values) - 1) * std * math.sqrt(1 / len(values) + 1 / ref_seeds)
            agrees = abs(mean - ref_mean) <= half_width
    elif std_over == "seeds":
        agrees = abs(mean - ref_mean) <= 2 * ref_std
    else:
        return "?"
    return "≈" if agrees else "↑" if mean > ref_mean else "↓"


def ours(values: np.ndarray, most_seeds: int) -> str:
    mean, std = mean_std(values)
    cell = f"{mean:.1f} ± {std:.1f}" if len(values) > 1 else f"{mean:.1f}"
    return cell + (f" (n={len(values)})" if len(values) < most_seeds else "")


def tables(runs: list[Run], envs: list[str], schedules: list[str], out: Path, suffix: str, title: str,
           references: list[Reference]) -> list[str]:
    all_cells = {label: per_cell(runs, metric) for label, metric in METRICS.items()}
    most_seeds = max(len(values) for values in all_cells["I"].values())
    sections = []
    for label, cells in all_cells.items():
        what = "all training episodes" if label == "I" else f"the last {LAST_EPISODES} training episodes"
        rows = [[env_id, *(ours(cells[(env_id, s)], most_seeds) if (env_id, s) in cells else "—" for s in schedules)]
                for env_id in envs]
        sections.append(write_table(out, f"metric_{label}{suffix}", ["task", *schedules], rows,
                                    f"Metric {label}: mean return of {what} (mean ± std over seeds); {title}"))
        for reference in references:
            rows, csv_rows, marks = [], [], []
            for env_id in envs:
                row = [env_id]
                for schedule in schedules:
                    values = cells.get((env_id, schedule))
                    ref = reference.cells[(label, env_id, schedule)]
                    if values is None:
                        row.append("—")
                        continue
                    mark = agreement(values, ref)
                    marks.append(mark)
                    row.append(f"{ours(values, most_seeds)} · {ref[0]:.1f} ± {ref[1]:.1f} {mark}")
                    mean, std = mean_std(values)
                    csv_rows.append([env_id, schedule, f"{mean:.3f}", f"{std:.3f}", str(len(values)), f"{ref[0]:.3f}",
                                     f"{ref[1]:.3f}", str(ref[2]), ref[3], mark])
                rows.append(row)
            name = f"metric_{label}_vs_{reference.name}{suffix}"
            with open(out / f"{name}.csv", "w", newline="") as file:
                csv.writer(file).writerows([["task", "strategy", "mean", "std", "seeds", "ref_mean", "ref_std",
                                             "ref_seeds", "ref_std_over", "agreement"], *csv_rows])
            tally = ", ".join(f"{marks.count(m)} {m}" for m in ("≈", "↑", "↓", "?") if marks.count(m))
            sections.append(markdown_table(out / f"{name}.md", ["task", *schedules], rows,
                                           f"Metric {label}, ours · {reference.name.replace('_', ' ')} "
                                           f"(mean ± std); {title}; {tally}"))

    counts = {label: best_counts(cells, envs, schedules) for label, cells in all_cells.items()}
    rows = [[schedule, str(counts["I"][schedule]), str(counts["II"][schedule])] for schedule in schedules]
    sections.append(write_table(out, f"best_counts{suffix}", ["strategy", "Metric I", "Metric II"], rows,
                                f"Tasks in which each strategy had the best mean; {title}"))

    rows = []
    for env_id, schedule in itertools.product(envs, schedules):
        values, baseline = all_cells["II"].get((env_id, schedule)), all_cells["II"].get((env_id, BASELINE))
        if schedule == BASELINE or values is None or baseline is None:
            continue
        difference = values.mean() - baseline.mean()
        if len(values) < 2 or len(baseline) < 2:
            rows.append([env_id, schedule, f"{difference:.1f}", "—", "—", "needs 2 seeds or more"])
            continue
        low, high = bootstrap_difference(values, baseline)
        verdict = "better" if low > 0 else "worse" if high < 0 else "no clear difference"
        rows.append([env_id, schedule, f"{difference:.1f}", f"{low:.1f}", f"{high:.1f}", verdict])
    sections.append(write_table(out, f"bootstrap_ci{suffix}",
                                ["task", "strategy", "difference", "CI low", "CI high", "reading"], rows,
                                f"Metric II minus {BASELINE}'s: 95% bootstrap confidence interval over seeds; {title}"))

    improvement = probability_of_improvement(all_cells["II"], envs, schedules)
    if improvement is not None:
        tasks, estimates = improvement
        rows = [[schedule, f"{point:.2f}", f"{low:.2f}", f"{high:.2f}"] for schedule, (point, low, high)
                in estimates.items()]
        sections.append(write_table(out, f"improvement{suffix}", ["strategy", "P(improves on constant)", "CI low",
                                                                 "CI high"], rows,
                                    f"Probability that a run of the strategy has a higher Metric II than a run of "
                                    f"{BASELINE} on the same task (rliable), mean over {', '.join(tasks)}, with "
                                    f"95% stratified bootstrap CIs; {title}"))
        improvement_figure(out / f"improvement{suffix}.png", estimates, tasks, title)

    seconds = {}
    for run in runs:
        seconds.setdefault(run.env_id, []).append(run.train_seconds)
    timed = {env_id: not np.isnan(values).any() for env_id, values in seconds.items()}  # summary.json: all of them
    rows = [[env_id, str(len(seconds[env_id])), f"{np.sum(seconds[env_id]) / 3600:.2f}" if timed[env_id] else "—",
             f"{np.mean(seconds[env_id]) / 60:.1f}" if timed[env_id] else "—"] for env_id in envs]
    sections.append(write_table(out, f"compute{suffix}", ["task", "runs", "core-hours", "minutes per run"], rows,
                                f"Training time (one core per run, summed over resumes; evaluation not included); "
                                f"{title}"))
    return sections


def probability_of_improvement(cells: dict, envs: list[str], schedules: list[str]):
    """rliable's P(X > Y) of each strategy over the baseline: per task the Mann-Whitney probability that a run of X
    beats a run of Y, averaged over the tasks in which every strategy has the most seeds (at least 3); CIs from
    rliable's stratified bootstrap (runs resampled within each task). None without such tasks or a baseline."""
    counts = {key: len(values) for key, values in cells.items()}
    most = max(counts.values())
    tasks = [env_id for env_id in envs if all(counts.get((env_id, s)) == most for s in schedules)]
    if most < 3 or not tasks or BASELINE not in schedules:
        return None
    from rliable import library, metrics  # slow to import (pandas, seaborn, arch): only when needed

    def scores(schedule):
        return np.stack([cells[(env_id, schedule)] for env_id in tasks], axis=1)  # (seeds, tasks)

    pairs = {schedule: [scores(schedule), scores(BASELINE)] for schedule in schedules if schedule != BASELINE}
    # rliable 1.2 resamples paired scores with numpy's global RNG whatever random_state says: it is seeded here, so
    # that the tables are the same on every run, and given back as it was.
    global_state = np.random.get_state()
    np.random.seed(0)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState will give way to Generator
            warnings.simplefilter("ignore", FutureWarning)
            points, intervals = library.get_interval_estimates(pairs, metrics.probability_of_improvement,
                                                               reps=IMPROVEMENT_RESAMPLES,
                                                               random_state=np.random.RandomState(0))
    finally:
        np.random.set_state(global_state)
    return tasks, {schedule: (float(np.squeeze(points[schedule])), float(intervals[schedule][0].item()),
                              float(intervals[schedule][1].item())) for schedule in pairs}


# ----------------------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------------------


def curve(run: Run, grid: np.ndarray, smooth: int) -> np.ndarray:
    """At each grid step: the mean return of the last `smooth` episodes finished by then (NaN before the first)."""
    finished = np.searchsorted(run.steps, grid, side="right")
    cumulative = np.concatenate([[0.0], np.cumsum(run.returns)])
    first = np.maximum(finished - smooth, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        values = (cumulative[finished] - cumulative[first]) / (finished - first)
    return np.where(finished > 0, values, np.nan)


def steps_label(value: float, _position=None) -> str:
    """Env steps as a tick label that reads at a glance: 0, 50k, 200k, 1M, 1.5M."""
    if value >= 1e6:
        return f"{value / 1e6:g}M"
    return f"{value / 1e3:g}k" if value >= 1e3 else f"{value:g}"


def seed_count(count: int) -> str:
    """A figure legend's seed count: "1 seed", "5 seeds"."""
    return f"{count} seed{'s' if count > 1 else ''}"


def learning_curves(runs: list[Run], group: str, schedules: list[str], path: Path, smooth: int, title: str) -> Path:
    envs = TASK_GROUPS[group]
    figure, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4.2), squeeze=False)
    axes = axes[0]
    colors = dict(zip(SCHEDULES, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for ax, env_id in zip(axes, envs, strict=True):
        env_runs = [run for run in runs if run.env_id == env_id]
        ax.set_title(env_id)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.xaxis.set_major_locator(plt.MaxNLocator(5))
        if not env_runs:
            ax.text(0.5, 0.5, "no finished runs", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        grid = np.linspace(0, max(run.total_timesteps for run in env_runs), 200)
        for schedule in schedules:
            curves = np.array([curve(run, grid, smooth) for run in env_runs if run.schedule == schedule])
            if len(curves) == 0:
                continue
            valid = (~np.isnan(curves)).sum(axis=0)
            with warnings.catch_warnings():  # grid points before any seed's first episode: NaN, not a warning
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(curves, axis=0)
                std = np.nanstd(curves, axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(mean)
            sem = std / np.sqrt(np.maximum(valid, 1))
            color = colors.get(schedule)
            ax.plot(grid, mean, color=color, label=f"{schedule} ({seed_count(len(curves))})")
            ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.12, linewidth=0)
            ax.fill_between(grid, mean - sem, mean + sem, color=color, alpha=0.35, linewidth=0)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(f"episode return (mean of last {smooth})")
    figure.suptitle(f"Learning curves, {title}: mean over seeds, light band ± std, dark band ± standard error")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def schedule_figure(path: Path, runs: list[Run], title: str, clip_init: float = 0.2) -> Path:
    """ε against t/T: the four fixed strategies with their defaults, and the ε that the movavg runs used, per task
    (the mean over seeds of their logged ε, with a band ± std), since movavg's path depends on the policy's changes."""
    from ppo_clip import Args  # the strategies' default parameters

    fractions = np.linspace(0, 1, 401)
    figure, ax = plt.subplots(figsize=(7.5, 4.5))
    for name in ("constant", "linear", "exponential", "zshape"):
        schedule = make_clip_schedule(Args(clip_schedule=name, clip_init=clip_init))
        ax.plot(fractions, [schedule.value(int(f * 1_000_000), 1_000_000) for f in fractions], label=name,
                linewidth=2)
    used = used_clip_ranges(runs, fractions)
    for env_id, seeds in used.items():
        mean = seeds.mean(axis=0)
        line, = ax.plot(fractions, mean, linestyle="--", linewidth=1,
                        label=f"movavg, {env_id} ({seed_count(len(seeds))})")
        if len(seeds) > 1:
            std = seeds.std(axis=0, ddof=1)
            ax.fill_between(fractions, mean - std, mean + std, color=line.get_color(), alpha=0.15, linewidth=0)
    if not used:
        movavg = make_clip_schedule(Args(clip_schedule="movavg", clip_init=clip_init))
        ax.fill_between(fractions, movavg.lower, movavg.upper, color="grey", alpha=0.2,
                        label=f"movavg: mean of recent |r − 1|, kept in [{movavg.lower}, {movavg.upper}]")
    ax.set_xlabel("training progress t / T")
    ax.set_ylabel("clipping range ε")
    ax.set_title(f"Clipping-range strategies (ε0 = {clip_init}; movavg: the ε its runs used)\n{title}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def used_clip_ranges(runs: list[Run], fractions: np.ndarray) -> dict[str, np.ndarray]:
    """Per task, the ε that each movavg run used (updates.csv) at the progress values t/T in `fractions`:
    an array (seeds, fractions), interpolated between updates and held before the first."""
    movavg_runs = [run for run in runs if run.schedule == "movavg" and len(run.clip_ranges)]
    used = {}
    for env_id in ordered({run.env_id for run in movavg_runs}, study_tasks()):
        used[env_id] = np.array([np.interp(fractions, run.clip_steps / run.total_timesteps, run.clip_ranges)
                                 for run in sorted(movavg_runs, key=lambda run: run.seed) if run.env_id == env_id])
    return used


def improvement_figure(path: Path, estimates: dict, tasks: list[str], title: str) -> Path:
    figure, ax = plt.subplots(figsize=(6.5, 0.6 + 0.5 * len(estimates)))
    names = list(estimates)
    points = np.array([estimates[name][0] for name in names])
    lows = np.array([estimates[name][1] for name in names])
    highs = np.array([estimates[name][2] for name in names])
    ax.errorbar(points, range(len(names)), xerr=[points - lows, highs - points], fmt="o", capsize=4)
    ax.axvline(0.5, color="grey", linestyle=":")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlim(0, 1)
    ax.set_xlabel(f"P(strategy > {BASELINE}), 95% stratified bootstrap CI")
    ax.set_title(f"Over {', '.join(tasks)}; {title}", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def objective_figure(out: Path, clip_init: float = 0.2, fractions=(0.0, 0.5, 0.9)) -> Path:
    """min(r·Â, clip(r, 1 − ε_t, 1 + ε_t)·Â) against r, for Â = +1 and Â = −1, with the linear strategy's ε_t."""
    import torch

    from ppo_clip import Args, clipped_surrogate

    ratio = torch.linspace(0.0, 2.0, 401)
    schedule = make_clip_schedule(Args(clip_schedule="linear", clip_init=clip_init))
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, advantage in zip(axes, (1.0, -1.0), strict=True):
        for fraction in fractions:
            clip_range = schedule.value(int(fraction * 1_000_000), 1_000_000)
            objective = clipped_surrogate(ratio, torch.full_like(ratio, advantage), clip_range)
            ax.plot(ratio, objective, label=f"t/T = {fraction:g}: ε = {clip_range:.2f}")
        ax.plot(ratio, ratio * advantage, color="grey", linestyle=":", label="unclipped r·Â")
        ax.axvline(1.0, color="black", linewidth=0.5)
        ax.set_xlabel("probability ratio r")
        ax.set_title(f"Â {'>' if advantage > 0 else '<'} 0")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("clipped objective")
    figure.suptitle("PPO-Clip objective with the linear strategy's ε_t")
    figure.tight_layout()
    path = out / "clipped_objective.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


README_TABLE = re.compile(r"<!-- (results/report/[\w.-]+\.md) -->\n### .*?\n\n(?:\|.*\n)*")


def update_readme(readme: Path, out: Path) -> int:
    """Replace each table that follows a `<!-- results/report/NAME.md -->` marker in `readme` with out/NAME.md.
    Returns how many were replaced; a marker whose file is not in `out` is an error."""
    def table(match):
        path = out / Path(match.group(1)).name
        if not path.exists():
            raise ReportError(f"--readme {readme}: {match.group(1)} is not among the tables written to {out}")
        return f"<!-- {match.group(1)} -->\n{path.read_text().strip()}\n"

    text, count = README_TABLE.subn(table, readme.read_text())
    readme.write_text(text)
    return count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="report.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs_dir", type=Path, help="directory holding the run directories (searched recursively)")
    parser.add_argument("--out", type=Path, help="where to write the report (default: RUNS_DIR/report)")
    parser.add_argument("--smooth", type=int, default=10, help="learning curves: episodes averaged per point (10)")
    parser.add_argument("--reference", type=Path, action="append", default=[],
                        help="a reference table (references/*.tsv) to set beside ours in the Metric I and II "
                             "tables, with the agreement of each cell; may be given more than once")
    parser.add_argument("--readme", type=Path, help="a Markdown file whose <!-- results/report/NAME.md --> tables "
                        "are replaced by the ones just written (the README's Results section)")
    args = parser.parse_args(argv)
    try:
        if not args.runs_dir.is_dir():
            raise ReportError(f"RUNS_DIR {args.runs_dir} is not a directory")
        if args.readme is not None and not args.readme.is_file():
            raise ReportError(f"--readme {args.readme}: no such file")
        if args.smooth < 1:
            raise ReportError(f"--smooth must be >= 1, got {args.smooth}")
        references = [read_reference(path) for path in args.reference]
        if len({reference.name for reference in references}) < len(references):
            raise ReportError("--reference: two files name the same reference")
        runs, problems = load_runs(args.runs_dir)
        for reference, path in zip(references, args.reference, strict=True):
            check_reference(reference, path, ordered({run.env_id for run in runs}, study_tasks()),
                            ordered({run.schedule for run in runs}, SCHEDULES))
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    for problem in problems:
        print(problem)
    if not runs:
        print(f"report.py: error: no finished run under {args.runs_dir}", file=sys.stderr)
        return 1
    out = args.out or args.runs_dir / "report"
    out.mkdir(parents=True, exist_ok=True)

    sections = []
    for variant, (suffix, title) in VARIANTS.items():
        variant_runs = [run for run in runs if run.truncation_bootstrap == variant]
        if not variant_runs:
            continue
        envs = ordered({run.env_id for run in variant_runs}, study_tasks())
        schedules = ordered({run.schedule for run in variant_runs}, SCHEDULES)
        sections.append(f"## {title[0].upper()}{title[1:]}")
        sections += tables(variant_runs, envs, schedules, out, suffix, title, references)
        for group, group_envs in TASK_GROUPS.items():
            if any(run.env_id in group_envs for run in variant_runs):
                learning_curves(variant_runs, group, schedules, out / f"curves_{group}{suffix}.png", args.smooth,
                                title)
        schedule_figure(out / f"schedules{suffix}.png", variant_runs, title)
    objective_figure(out)
    problem_section = "\n".join(["### Missing or incomplete runs", "", *(f"- {p}" for p in problems or ["none"])])
    (out / "report.md").write_text("\n\n".join([f"# Report on {args.runs_dir.resolve().name}",
                                                f"{len(runs)} finished runs.", *sections, problem_section]) + "\n")
    print(f"report of {len(runs)} finished runs written to {out}"
          + (f"; {len(problems)} missing or incomplete (listed above and in report.md)" if problems else ""))
    if args.readme is not None:
        try:
            print(f"{update_readme(args.readme, out)} tables of {args.readme} updated")
        except ReportError as error:
            print(f"report.py: error: {error}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
