"""The study's tables and figures from a directory of finished runs, beside the article's and the authors' numbers.

    python report.py results                                  # writes results/report/
    python report.py runs/paper --out DIR --reference references/article_tables.tsv
    python report.py results --reference references/article_tables.tsv --reference references/authors_runs.tsv \
        --readme results/README.md                            # results/report/ and the tables of results/README.md

Reads every run directory under RUNS_DIR (config.json, episodes.csv, updates.csv, summary.json or checkpoint.pt)
and writes, for each variant of the runs (the way they were made: bootstrapped on gymnasium's envs, the default;
--no-truncation-bootstrap, the study's handling, whose files end in __no-truncation-bootstrap; --env-backend envpool,
__envpool), tables as NAME.md and NAME.csv, and figures:

    metric_I, metric_II       Metric I (mean return of all training episodes) and II (of the last 100): task ×
                              strategy, mean ± std over seeds
    metric_I_vs_REF, ...      with --reference: ours beside the reference's cell ("—" if it has none), and a mark
    best_counts               per strategy and metric: in how many tasks it had the best mean (of those where every
                              strategy ran; a tie counts for each tied strategy)
    threshold                 per task × strategy: how many runs the mean of 100 consecutive training episodes takes
                              to the task's threshold (THRESHOLDS, else gymnasium's reward_threshold), and when
    welch_ci                  95% Welch t interval of Metric II(strategy) − Metric II(constant), per task
    improvement[_GROUP]       (and .png) P(strategy improves on constant), rliable, 95% stratified bootstrap CIs,
                              over the tasks where every strategy has the most seeds (≥ 3), and each group's share
    compute                   training time per task, its speed, the CPUs and whether the loss was compiled
    gaits                     per run of a task in GAITS (Hopper-v5), every variant: its deterministic evaluation,
                              Metric II, and its gait (hops above 1,500, else stands)
    curves_GROUP.png          learning curves per task group: mean over seeds, light band ± std, dark band ± s.e.
    schedules.png             ε against t/T, a panel per ε0; a strategy whose ε follows the run: the ε its runs used
    clipped_objective.png     the clipped objective against r for Â > 0 and Â < 0 at a few t
    report.md                 all tables, and the runs that are missing or incomplete

The tasks, strategies and task groups come from envs.study_tasks(), schedules.SCHEDULES and envs.TASK_GROUPS:
a strategy or task registered there appears in every table and figure. Returns are the raw environment returns
that the runs logged. Std is the sample std over seeds (ddof 1). A run counts only when it finished; the report
names every run that is missing (another run has its task, strategy and seed values, but it is not there) or
incomplete, instead of quietly averaging fewer seeds.

Agreement with a reference, the mark after each pair of numbers: ≈ they agree; ↑ / ↓ ours is higher / lower
beyond what the spread explains.
    - n ≥ 3 seeds of ours, the reference's std over seeds (the article's Table III): Welch's t-test from the two
      means, stds and seed counts (scipy's ttest_ind_from_stats); ≈ when p ≥ 0.05.
    - n ≥ 3 seeds, the reference's std over episodes (Table II, the authors' runs), which says nothing of how a
      seed's mean varies: ≈ when its mean of m seeds lies in our seeds' 95% prediction interval for such a mean,
      mean ± t(0.975, n − 1) · s · sqrt(1/n + 1/m), s our seeds' std.
    - One seed, the reference's std over seeds: the weak check, in parentheses, (≈) when within 2 of its stds.
    - Two seeds (t(0.975, 1) = 12.7 tells nothing), or one seed against a std over episodes: no mark.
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
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import gymnasium as gym  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
from scipy import stats  # noqa: E402

from envs import TASK_GROUPS, MissingPackage, gymnasium_id, register, study_tasks  # noqa: E402
from runs import ENVPOOL_SUFFIX, NO_BOOTSTRAP_SUFFIX, run_status, variant_suffix  # noqa: E402
from schedules import SCHEDULES, ClipSchedule, make_clip_schedule  # noqa: E402

LAST_EPISODES = 100  # Metric II
BASELINE = "constant"
METRICS = {"I": "metric_one", "II": "metric_two"}
MIN_SEEDS = 3  # on our side, for a mark, a confidence interval or a probability of improvement
# Variants of the runs (runs.variant_suffix, which their directories and these files end in): what each way of making
# them says in a title, and in the headline's rows. The runs made the default way: "".
VARIANT_TITLES = {NO_BOOTSTRAP_SUFFIX: ("time limits as terminations, as the study's Stable-Baselines3 ran",
                                        "as the study ran"),
                  ENVPOOL_SUFFIX: ("EnvPool's envs", "EnvPool"),
                  "__cleanrl": ("CleanRL's settings (--settings cleanrl)", "CleanRL's settings")}
DEFAULT_TITLE = "time limits bootstrapped (the default)"


def variant_parts(variant: str) -> list[str]:
    return [suffix for suffix in VARIANT_TITLES if suffix in variant]


def variant_title(variant: str) -> str:
    return "; ".join(VARIANT_TITLES[suffix][0] for suffix in variant_parts(variant)) or DEFAULT_TITLE
IMPROVEMENT_RESAMPLES = 5000
NOT_RECORDED = "not recorded"  # runs made before summary.json listed their sessions
# The return a task counts as learnt at, where gymnasium registers none (else its spec's reward_threshold). Pendulum:
# a policy that swings the pole up and holds it ends its episodes above -200; one that has not, far below.
THRESHOLDS = {"Pendulum-v1": -200.0}
# Tasks whose runs settle into one gait or another: (the deterministic evaluation above which a run has the first,
# its name, the other's name). Hopper-v5 learns to hop, or only to stand (about 1,000: the healthy reward alone).
GAITS = {"Hopper-v5": (1500.0, "hops", "stands")}


class ReportError(Exception):
    """A bad input, reported as one line naming the flag or file."""


@dataclass
class FinishedRun:
    env_id: str
    schedule: str
    seed: int
    total_timesteps: int
    steps: np.ndarray  # global step at which each training episode ended
    returns: np.ndarray  # its raw return
    path: Path
    variant: str = ""  # runs.variant_suffix of its config: "" for a run made the default way
    train_seconds: float = float("nan")
    clip_steps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # global step of each update
    clip_ranges: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the ε it used
    clip_init: float = 0.2  # ε0
    sessions: list[dict] | None = None  # summary.json's record of how each session trained (None: not recorded)
    evaluation: float | None = None  # eval.json's mean return of the deterministic policy (None: not evaluated)

    @property
    def metric_one(self) -> float:
        return float(self.returns.mean())

    @property
    def metric_two(self) -> float:
        return float(self.returns[-LAST_EPISODES:].mean())


# ---- Reading runs and references -------------------------------------------------------------------------------------


def load_runs(runs_dir: Path) -> tuple[list[FinishedRun], list[str]]:
    """The finished runs under `runs_dir`, and a line for each run that is incomplete or missing."""
    runs, keys, problems = [], {}, []
    for config_path in sorted(runs_dir.rglob("config.json")):
        run_dir = config_path.parent
        config = json.loads(config_path.read_text())
        key = (config["env_id"], config["clip_schedule"], int(config["seed"]), variant_suffix(config))
        if key in keys:  # two runs for one cell's seed: the tables would average runs made differently
            raise ReportError(f"{keys[key]} and {run_dir} are the same run ({key[0]} {key[1]} seed {key[2]}"
                              f"{key[3]}); keep runs made another way in a directory of their own")
        keys[key] = run_dir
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
        summary_path, eval_path = run_dir / "summary.json", run_dir / "eval.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        evaluation = json.loads(eval_path.read_text())["mean_return"] if eval_path.exists() else None
        runs.append(FinishedRun(*key[:3], int(config["total_timesteps"]), steps.astype(int), returns, run_dir,
                                key[3], summary.get("train_seconds", float("nan")), clip_steps, clip_ranges,
                                config.get("clip_init", FinishedRun.clip_init), summary.get("sessions"), evaluation))
    for variant in sorted({key[3] for key in keys}):
        variant_keys = {key for key in keys if key[3] == variant}
        envs, schedules, seeds = ({key[i] for key in variant_keys} for i in range(3))
        for key in sorted(set(itertools.product(envs, schedules, seeds, [variant])) - variant_keys):
            problems.append(f"missing: {key[0]} {key[1]} seed {key[2]}{variant}")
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


def ordered(values, order) -> list:
    """`values` in the order of `order`, then any others sorted."""
    values = set(values)
    return [v for v in order if v in values] + sorted(values - set(order))


def ordered_tasks(env_ids) -> list[str]:
    """Tasks in the order of envs.TASK_GROUPS (the study's, then those that extend it), then any others sorted."""
    return ordered(env_ids, study_tasks(extensions=True))


# ---- Statistics ------------------------------------------------------------------------------------------------------


def per_cell(runs: list[FinishedRun], metric: str) -> dict[tuple[str, str], np.ndarray]:
    """(task, strategy) → the metric of each seed, in seed order."""
    cells = {}
    for run in sorted(runs, key=lambda run: run.seed):
        cells.setdefault((run.env_id, run.schedule), []).append(getattr(run, metric))
    return {key: np.array(values) for key, values in cells.items()}


def mean_std(values: np.ndarray) -> tuple[float, float]:
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else float("nan")


def agreement(values: np.ndarray, reference: tuple[float, float, int, str]) -> str:
    """≈, ↑, ↓, one seed's (≈), (↑), (↓), or "": whether our seeds agree with a reference cell (rules: above)."""
    ref_mean, ref_std, ref_seeds, std_over = reference
    mean = float(values.mean())
    if len(values) >= MIN_SEEDS:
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
        return "≈" if agrees else "↑" if mean > ref_mean else "↓"
    if len(values) == 1 and std_over == "seeds":
        return "(≈)" if abs(mean - ref_mean) <= 2 * ref_std else "(↑)" if mean > ref_mean else "(↓)"
    return ""


def welch_interval(values: np.ndarray, baseline: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Welch's t interval of mean(values) − mean(baseline) (scipy), the marks' test; no spread: the difference."""
    if np.ptp(values) == np.ptp(baseline) == 0:
        return (float(values.mean() - baseline.mean()),) * 2
    interval = stats.ttest_ind(values, baseline, equal_var=False).confidence_interval(confidence)
    return float(interval.low), float(interval.high)


def improvement_probability(scores: np.ndarray, baseline_scores: np.ndarray) -> float:
    """rliable's metrics.probability_of_improvement, vectorised (its scipy call per task and resample took 95% of the
    report's time): per task, the share of pairs of runs (ties: half) where X's is higher. Scores: (runs, tasks)."""
    pairs = scores[:, None, :] - baseline_scores[None, :, :]
    return float(np.mean((pairs > 0).mean(axis=(0, 1)) + 0.5 * (pairs == 0).mean(axis=(0, 1))))


def probability_of_improvement(cells: dict, tasks: list[str], schedules: list[str]) -> dict:
    """{strategy: (P(X > baseline), 95% CI)} over `tasks` (the same seed count everywhere), with rliable's stratified
    bootstrap (runs resampled within each task)."""
    def scores(schedule):
        return np.stack([cells[(env_id, schedule)] for env_id in tasks], axis=1)  # (seeds, tasks)

    return improvement_estimates({schedule: [scores(schedule), scores(BASELINE)] for schedule in schedules
                                  if schedule != BASELINE})


def improvement_estimates(pairs: dict[str, list[np.ndarray]]) -> dict:
    """{name: (P(X > Y), 95% CI)} for each pair [X's scores, Y's scores], each (runs, tasks), rliable's stratified
    bootstrap."""
    from rliable import library  # slow to import (pandas, seaborn, arch): only when needed

    # rliable 1.2 resamples paired scores with numpy's global RNG whatever random_state says: it is seeded here, so
    # that the tables are the same on every run, and given back as it was.
    global_state = np.random.get_state()
    np.random.seed(0)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState will give way to Generator
            warnings.simplefilter("ignore", FutureWarning)
            points, intervals = library.get_interval_estimates(pairs, improvement_probability,
                                                               reps=IMPROVEMENT_RESAMPLES,
                                                               random_state=np.random.RandomState(0))
    finally:
        np.random.set_state(global_state)
    return {name: (float(np.squeeze(points[name])), float(intervals[name][0].item()),
                   float(intervals[name][1].item())) for name in pairs}


def tally(values: list[str]) -> str:
    """'a' if every value is a; else 'a (3); b (2)', most frequent first."""
    counts = Counter(values).most_common()
    return counts[0][0] if len(counts) == 1 else "; ".join(f"{value} ({count})" for value, count in counts)


def how_made(run: FinishedRun) -> tuple[str, str]:
    """The CPUs a run trained on, and whether its loss was compiled (yes, no, mixed), from summary.json's sessions."""
    sessions = run.sessions or [{}]
    flags = {session.get("compile") for session in sessions}
    return (" + ".join(sorted({session.get("cpu", NOT_RECORDED) for session in sessions})),
            NOT_RECORDED if None in flags else "mixed" if len(flags) > 1 else "yes" if flags.pop() else "no")


# ---- Tables: each function writes its tables for one time-limit variant of the runs and returns their Markdown -------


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

    def __post_init__(self):
        self.cells = {label: per_cell(self.runs, metric) for label, metric in METRICS.items()}
        self.most_seeds = max(len(values) for values in self.cells["I"].values())

    def seed_note(self, count: int) -> str:
        """'n=COUNT' where the count is below the most, or too few for a mark; else ''."""
        return f"n={count}" if count < max(self.most_seeds, MIN_SEEDS) else ""

    def ours(self, values: np.ndarray, seed_note: bool = True) -> str:
        """Mean ± std over seeds, with its seed note (unless `seed_note` is False: the caller gives it)."""
        mean, std = mean_std(values)
        cell = f"{mean:.1f} ± {std:.1f}" if len(values) > 1 else f"{mean:.1f}"
        note = self.seed_note(len(values)) if seed_note else ""
        return f"{cell} ({note})" if note else cell

    def write(self, name: str, header: list[str], rows: list[list[str]], title: str, csv_rows=None) -> str:
        """NAME.csv (`csv_rows`, else `rows`) and NAME.md, with the variant's suffix; returns the Markdown."""
        path = self.out / f"{name}{self.suffix}"
        with open(path.with_suffix(".csv"), "w", newline="") as file:
            csv.writer(file).writerows(csv_rows or [header, *rows])
        return write_markdown(path.with_suffix(".md"), header, rows, f"{title}; {self.title}")


def write_markdown(path: Path, header: list[str], rows: list[list[str]], title: str) -> str:
    markdown = "\n".join([f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header),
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
                                      f"Metric {label}: mean return of {what} (mean ± std over seeds)"))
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
                                      f"Metric {label}, ours · {reference.name.replace('_', ' ')} (mean ± std); "
                                      f"{counted}{unmarked}", [header, *csv_rows]))
    return sections


def headline_table(variants: list[Variant], out: Path) -> str:
    """Metric II beside the first reference's mean, on its tasks: those of the default variant, then as the study
    ran. The reference's std, which the mark weighs, is left to the full tables, and a row whose cells share one seed
    count below the most gives it once, beside the task, to keep the headline short."""
    reference, schedules = variants[0].references[0], variants[0].schedules
    rows = []
    for variant in variants:
        for env_id in (e for e in variant.envs if any(key[1] == e for key in reference.cells)):
            counts = {len(variant.cells["II"][(env_id, s)]) for s in schedules if (env_id, s) in variant.cells["II"]}
            shared = variant.seed_note(counts.pop()) if len(counts) == 1 else ""
            cells = [beside(variant, "II", reference, env_id, s, ref_std=False, seed_note=not shared)[0]
                     for s in schedules]
            labels = [VARIANT_TITLES[part][1] for part in variant_parts(variant.suffix)] + ([shared] if shared else [])
            rows.append([env_id + (f" ({', '.join(labels)})" if labels else ""), *cells])
    return write_markdown(out / "headline.md", ["task", *schedules], rows, f"Metric II, ours (mean ± std) · "
                          f"{reference.name.replace('_', ' ')} (mean), marked as in the full tables: time limits "
                          "bootstrapped, and as the study ran where it was run")


def best_count_table(variant: Variant) -> list[str]:
    """Per strategy, the number of tasks where its mean was the highest, over the tasks where every strategy has runs
    (a task where only some ran would credit those); a tie counts for each tied strategy."""
    counts = {label: dict.fromkeys(variant.schedules, 0) for label in variant.cells}
    tasks = [env_id for env_id in variant.envs if all((env_id, s) in variant.cells["I"] for s in variant.schedules)]
    for (label, cells), env_id in itertools.product(variant.cells.items(), tasks):
        means = {s: cells[(env_id, s)].mean() for s in variant.schedules}
        for schedule, mean in means.items():
            counts[label][schedule] += bool(np.isclose(mean, max(means.values())))
    rows = [[schedule, *(str(counts[label][schedule]) for label in variant.cells)] for schedule in variant.schedules]
    return [variant.write("best_counts", ["strategy", "Metric I", "Metric II"], rows,
                          f"Tasks in which each strategy had the best mean, of the {len(tasks)} where every strategy "
                          "ran (a tie counts for each tied strategy)")]


def reward_threshold(env_id: str) -> float | None:
    if env_id in THRESHOLDS:
        return THRESHOLDS[env_id]
    try:
        register(env_id)
        return gym.spec(gymnasium_id(env_id)).reward_threshold
    except (gym.error.Error, MissingPackage):
        return None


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
            runs = sorted((run for run in variant.runs if (run.env_id, run.schedule) == (env_id, schedule)),
                          key=lambda run: run.seed)
            fractions = []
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
                          "threshold, and at what fraction of their steps (the range over those runs)",
                          [header, *csv_rows])] if rows else []


def welch_table(variant: Variant) -> list[str]:
    rows = []
    cells = variant.cells["II"]
    for env_id, schedule in itertools.product(variant.envs, variant.schedules):
        values, baseline = cells.get((env_id, schedule)), cells.get((env_id, BASELINE))
        if schedule == BASELINE or values is None or baseline is None:
            continue
        difference = f"{values.mean() - baseline.mean():.1f}"
        if min(len(values), len(baseline)) < MIN_SEEDS:
            rows.append([env_id, schedule, difference, "—", "—", f"needs {MIN_SEEDS} seeds or more on each side"])
            continue
        low, high = welch_interval(values, baseline)
        verdict = "better" if low > 0 else "worse" if high < 0 else "no clear difference"
        rows.append([env_id, schedule, difference, f"{low:.1f}", f"{high:.1f}", verdict])
    return [variant.write("welch_ci", ["task", "strategy", "difference", "CI low", "CI high", "reading"], rows,
                          f"Metric II minus {BASELINE}'s: 95% Welch t confidence interval over seeds")]


def improvement_tables(variant: Variant) -> list[str]:
    """P(improves on constant) over the tasks with the most seeds, and over each task group's share of them."""
    tasks = [env_id for env_id in variant.envs if variant.most_seeds >= MIN_SEEDS
             and all(len(variant.cells["II"].get((env_id, s), ())) == variant.most_seeds for s in variant.schedules)]
    if not tasks or BASELINE not in variant.schedules or len(variant.schedules) < 2:
        return []
    sets = {"": tasks, **{f"_{group}": [env_id for env_id in tasks if env_id in members]
                          for group, members in TASK_GROUPS.items()}}
    sections = []
    for name, subset in sets.items():
        if not subset or (name and subset == tasks):
            continue
        estimates = probability_of_improvement(variant.cells["II"], subset, variant.schedules)
        rows = [[schedule, f"{point:.2f}", f"{low:.2f}", f"{high:.2f}"] for schedule, (point, low, high)
                in estimates.items()]
        sections.append(variant.write(f"improvement{name}", ["strategy", "P(improves on constant)", "CI low",
                                                             "CI high"], rows,
                                      f"Probability that a run of the strategy has a higher Metric II than a run of "
                                      f"{BASELINE} on the same task (rliable), mean over {', '.join(subset)}, with "
                                      f"95% stratified bootstrap CIs"))
        improvement_figure(variant.out / f"improvement{name}{variant.suffix}.png", estimates, subset, variant.title)
    return sections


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
    header = ["task", "strategy", "seeds", names[0], names[1], "Welch p", "agrees", f"P({names[0]} > {names[1]})"]
    rows, by_task, tasks = [], {}, ordered_tasks({env_id for _, env_id, _ in cells})
    for (variant, env_id, schedule), pairs in sorted(cells.items(), key=lambda item: (
            item[0][0], tasks.index(item[0][1]), list(SCHEDULES).index(item[0][2]))):
        ours, theirs = (np.array(side) for side in zip(*pairs, strict=True))
        if np.ptp(ours) == np.ptp(theirs) == 0:
            p_value = 1.0 if ours[0] == theirs[0] else 0.0
        else:
            with warnings.catch_warnings():  # scipy's notice when the values are all but equal: the p-value stands
                warnings.simplefilter("ignore", RuntimeWarning)
                p_value = float(stats.ttest_ind(ours, theirs, equal_var=False).pvalue)
        task = env_id + variant
        by_task.setdefault(task, []).append((ours, theirs))
        rows.append([task, schedule, str(len(ours)), "{:.1f} ± {:.1f}".format(*mean_std(ours)),
                     "{:.1f} ± {:.1f}".format(*mean_std(theirs)), f"{p_value:.3f}", "≈" if p_value >= 0.01 else "✗",
                     f"{improvement_probability(ours[:, None], theirs[:, None]):.2f}"])
    estimates = improvement_estimates({task: [np.stack([ours for ours, _ in pairs], axis=1),
                                              np.stack([theirs for _, theirs in pairs], axis=1)]
                                       for task, pairs in by_task.items()})
    for task, (point, low, high) in estimates.items():
        rows.append([task, "all", str(sum(len(ours) for ours, _ in by_task[task])), "", "", "", "",
                     f"{point:.2f} ({low:.2f}-{high:.2f})"])
    with open(out / "comparison.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return write_markdown(out / "comparison.md", header, rows, f"Metric II, {names[0]} against {names[1]}, the "
                          "same task, strategy and seeds: Welch's p, ≈ where p ≥ 0.01, and the probability of "
                          "the higher Metric II (all: over the task's cells, 95% CI)")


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
    return [write_markdown(out / "gaits.md", header, rows, "Each run's deterministic evaluation, Metric II and gait "
                           f"({levels}), by variant")]


def compute_table(variant: Variant) -> list[str]:
    rows = []
    for env_id in variant.envs:
        runs = [run for run in variant.runs if run.env_id == env_id]
        seconds = np.array([run.train_seconds for run in runs])
        timed = not np.isnan(seconds).any()  # summary.json's time: all of them, or the totals would mislead
        rate = sum(run.total_timesteps for run in runs) / seconds.sum() if timed else float("nan")
        rows.append([env_id, str(len(runs)), f"{seconds.sum() / 3600:.2f}" if timed else "—",
                     f"{seconds.mean() / 60:.1f}" if timed else "—", f"{rate:,.0f}" if timed else "—",
                     *(tally(facts) for facts in zip(*map(how_made, runs), strict=True))])
    return [variant.write("compute", ["task", "runs", "core-hours", "minutes per run", "steps/s", "CPU", "compiled"],
                          rows, "Training time (one core per run, summed over resumes; evaluation not included), "
                          "the CPU it ran on and whether the loss was compiled (--compile), run by run")]


TABLES: tuple[Callable[[Variant], list[str]], ...] = (metric_tables, reference_tables, threshold_table,
                                                      best_count_table, welch_table, improvement_tables, compute_table)


# ---- Figures ---------------------------------------------------------------------------------------------------------


def save_figure(figure, path: Path) -> Path:
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def curve(run: FinishedRun, grid: np.ndarray, smooth: int) -> np.ndarray:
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


def strategy_colors() -> dict[str, str]:
    """One color per registered strategy, the same in every figure."""
    return dict(zip(SCHEDULES, itertools.cycle(plt.rcParams["axes.prop_cycle"].by_key()["color"])))


def learning_curves(runs: list[FinishedRun], group: str, schedules: list[str], path: Path, smooth: int,
                    title: str) -> Path:
    envs = TASK_GROUPS[group]
    figure, (axes,) = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4.2), squeeze=False)
    colors = strategy_colors()
    for ax, env_id in zip(axes, envs, strict=True):
        env_runs = [run for run in runs if run.env_id == env_id]
        ax.set(title=env_id, xlabel="environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.xaxis.set_major_locator(plt.MaxNLocator(5))
        if not env_runs:
            ax.text(0.5, 0.5, "no finished runs", ha="center", va="center", transform=ax.transAxes)
            ax.set(xticks=[], yticks=[])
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
            sem, color = std / np.sqrt(np.maximum(valid, 1)), colors.get(schedule)
            ax.plot(grid, mean, color=color, label=f"{schedule} ({seed_count(len(curves))})")
            ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.12, linewidth=0)
            ax.fill_between(grid, mean - sem, mean + sem, color=color, alpha=0.35, linewidth=0)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(f"episode return (mean of last {smooth})")
    figure.suptitle(f"Learning curves, {title}: mean over seeds, light band ± std, dark band ± standard error")
    return save_figure(figure, path)


def follows_the_run(schedule: str) -> bool:
    """Whether a strategy's ε depends on what the run does (it overrides `observe`, as movavg does), so that only
    its runs' logs can show it."""
    return schedule in SCHEDULES and SCHEDULES[schedule].observe is not ClipSchedule.observe


def schedule_figure(path: Path, runs: list[FinishedRun], title: str) -> Path:
    """ε against t/T, one panel per ε0 of the runs: every registered strategy with its default parameters, and for a
    strategy whose ε follows the run, the ε that its runs used, per task (mean over seeds, a band ± std)."""
    from ppo_clip import Args  # the strategies' default parameters

    fractions = np.linspace(0, 1, 401)
    clip_inits = sorted({run.clip_init for run in runs})
    figure, axes = plt.subplots(1, len(clip_inits), figsize=(7.5 * len(clip_inits), 4.5), squeeze=False)
    colors = strategy_colors()
    for ax, clip_init in zip(axes[0], clip_inits, strict=True):
        for name in SCHEDULES:
            if follows_the_run(name):
                continue
            schedule = make_clip_schedule(Args(clip_schedule=name, clip_init=clip_init))
            ax.plot(fractions, [schedule.value(int(f * 1_000_000), 1_000_000) for f in fractions], label=name,
                    linewidth=2, color=colors[name])
        for (name, env_id), seeds in used_clip_ranges([run for run in runs if run.clip_init == clip_init],
                                                      fractions).items():
            mean = seeds.mean(axis=0)
            line, = ax.plot(fractions, mean, linestyle="--", linewidth=1,
                            label=f"{name}, {env_id} ({seed_count(len(seeds))})")
            if len(seeds) > 1:
                std = seeds.std(axis=0, ddof=1)
                ax.fill_between(fractions, mean - std, mean + std, color=line.get_color(), alpha=0.15, linewidth=0)
        tasks = ", ".join(ordered_tasks({run.env_id for run in runs if run.clip_init == clip_init}))
        ax.set_title(f"ε0 = {clip_init:g}: {tasks}", fontsize=8)
        ax.set(xlabel="training progress t / T", ylabel="clipping range ε")
        ax.legend(fontsize=7, loc="upper right")
    figure.suptitle(f"Clipping-range strategies (dashed: the ε that the runs of a strategy that follows the run "
                    f"used); {title}", fontsize=9)
    return save_figure(figure, path)


def used_clip_ranges(runs: list[FinishedRun], fractions: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
    """Per (strategy, task) of a strategy whose ε follows the run, the ε that each run used (updates.csv) at the
    progress values t/T in `fractions`: an array (seeds, fractions), interpolated between updates and held before
    the first."""
    logged = [run for run in runs if follows_the_run(run.schedule) and len(run.clip_ranges)]
    schedules, envs = list(SCHEDULES), ordered_tasks({run.env_id for run in logged})
    used = {}
    for run in sorted(logged, key=lambda run: (schedules.index(run.schedule), envs.index(run.env_id), run.seed)):
        used.setdefault((run.schedule, run.env_id), []).append(
            np.interp(fractions, run.clip_steps / run.total_timesteps, run.clip_ranges))
    return {key: np.array(seeds) for key, seeds in used.items()}


def improvement_figure(path: Path, estimates: dict, tasks: list[str], title: str) -> Path:
    figure, ax = plt.subplots(figsize=(6.5, 0.6 + 0.5 * len(estimates)))
    names = list(estimates)
    points = np.array([estimates[name][0] for name in names])
    lows = np.array([estimates[name][1] for name in names])
    highs = np.array([estimates[name][2] for name in names])
    ax.errorbar(points, range(len(names)), xerr=[points - lows, highs - points], fmt="o", capsize=4)
    ax.axvline(0.5, color="grey", linestyle=":")
    ax.set_yticks(range(len(names)), names)
    ax.set(xlim=(0, 1), xlabel=f"P(strategy > {BASELINE}), 95% stratified bootstrap CI")
    ax.set_title(f"Over {', '.join(tasks)}; {title}", fontsize=8)
    return save_figure(figure, path)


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
        ax.set(xlabel="probability ratio r", title=f"Â {'>' if advantage > 0 else '<'} 0")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("clipped objective")
    figure.suptitle("PPO-Clip objective with the linear strategy's ε_t")
    return save_figure(figure, out / "clipped_objective.png")


README_TABLE = re.compile(r"<!-- (results/report/[\w.-]+\.md) -->\n### .*?\n\n(?:\|.*\n)*\n*")


def update_readme(readme: Path, out: Path) -> int:
    """Replace each table that follows a `<!-- results/report/NAME.md -->` marker in `readme` with out/NAME.md.
    Each table is left followed by a blank line: in GitHub's Markdown, a line of text right after a table is one
    more row of it. Returns how many were replaced; a marker whose file is not in `out` is an error."""
    def table(match):
        path = out / Path(match.group(1)).name
        if not path.exists():
            raise ReportError(f"--readme {readme}: {match.group(1)} is not among the tables written to {out}")
        return f"<!-- {match.group(1)} -->\n{path.read_text().strip()}\n\n"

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
    parser.add_argument("--readme", type=Path, action="append", default=[], help="a Markdown file whose <!-- "
                        "results/report/NAME.md --> tables are replaced by the ones just written; may be repeated")
    parser.add_argument("--against", type=Path, help="instead of the study's tables, OUT/comparison.md: each cell "
                        "of RUNS_DIR beside the runs of the same keys under this directory (made another way)")
    args = parser.parse_args(argv)
    if args.against is not None:
        return compare(args.runs_dir, args.against, args.out or args.runs_dir / "report")
    try:
        if not args.runs_dir.is_dir():
            raise ReportError(f"RUNS_DIR {args.runs_dir} is not a directory")
        if missing := [readme for readme in args.readme if not readme.is_file()]:
            raise ReportError(f"--readme {missing[0]}: no such file")
        if args.smooth < 1:
            raise ReportError(f"--smooth must be >= 1, got {args.smooth}")
        references = [read_reference(path) for path in args.reference]
        if len({reference.name for reference in references}) < len(references):
            raise ReportError("--reference: two files name the same reference")
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    try:
        runs, problems = load_runs(args.runs_dir)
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

    sections, variants = [], []
    for suffix in sorted({run.variant for run in runs}):  # the default way first
        variant_runs, title = [run for run in runs if run.variant == suffix], variant_title(suffix)
        variants.append(variant := Variant(variant_runs, ordered_tasks({run.env_id for run in variant_runs}),
                                           ordered({run.schedule for run in variant_runs}, SCHEDULES), out, suffix,
                                           title, references))
        sections.append(f"## {title[0].upper()}{title[1:]}")
        for table in TABLES:
            sections += table(variant)
        for group, members in TASK_GROUPS.items():
            if any(run.env_id in members for run in variant_runs):
                learning_curves(variant_runs, group, variant.schedules, out / f"curves_{group}{suffix}.png",
                                args.smooth, title)
        schedule_figure(out / f"schedules{suffix}.png", variant_runs, title)
    if references and variants[0].suffix == "":
        sections.insert(0, headline_table(variants, out))
    sections += gait_table(runs, out)
    objective_figure(out)
    problem_section = "\n".join(["### Missing or incomplete runs", "", *(f"- {p}" for p in problems or ["none"])])
    (out / "report.md").write_text("\n\n".join([f"# Report on {args.runs_dir.resolve().name}",
                                                f"{len(runs)} finished runs.", *sections, problem_section]) + "\n")
    print(f"report of {len(runs)} finished runs written to {out}"
          + (f"; {len(problems)} missing or incomplete (listed above and in report.md)" if problems else ""))
    try:
        for readme in args.readme:
            print(f"{update_readme(readme, out)} tables of {readme} updated")
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    return 0


def compare(runs_dir: Path, against_dir: Path, out: Path) -> int:
    """report.py RUNS_DIR --against DIR: comparison_table of the two directories' finished runs."""
    try:
        for path in (runs_dir, against_dir):
            if not path.is_dir():
                raise ReportError(f"{path} is not a directory")
        (runs, problems), (against, _) = load_runs(runs_dir), load_runs(against_dir)
        problems = [problem for problem in problems if not problem.startswith("missing")]  # cells compare alone
        if problems or not runs:
            raise ReportError(f"{runs_dir}: " + (problems[0] if problems else "no finished run"))
        out.mkdir(parents=True, exist_ok=True)
        print(comparison_table(runs, against, out, (runs_dir.name, against_dir.name)))
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
