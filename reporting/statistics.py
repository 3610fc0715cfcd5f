"""The statistics behind the tables: per-cell values, agreement with a reference, Welch intervals and rliable's
probability of improvement."""

from __future__ import annotations

import math
import re
import warnings
from collections import Counter

import numpy as np
from scipy import stats

from reporting.finished import BASELINE, IMPROVEMENT_RESAMPLES, MIN_SEEDS, NOT_RECORDED, FinishedRun


def per_cell(runs: list[FinishedRun], metric: str) -> dict[tuple[str, str], np.ndarray]:
    """(task, strategy) → the metric of each seed, in seed order."""
    cells = {}
    for run in sorted(runs, key=lambda run: run.seed):
        cells.setdefault((run.env_id, run.schedule), []).append(getattr(run, metric))
    return {key: np.array(values) for key, values in cells.items()}


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a table's p-values for its number of tests (NaN: no test, left out): the
    k-th smallest of m becomes max over j <= k of min(1, (m - j + 1)·p_(j)), so that "p < 0.05 after Holm" keeps the
    chance of any false alarm in the table at 5%."""
    tested = sorted((p, i) for i, p in enumerate(p_values) if not math.isnan(p))
    adjusted, running = [float("nan")] * len(p_values), 0.0
    for rank, (p, i) in enumerate(tested):
        running = max(running, min(1.0, (len(tested) - rank) * p))
        adjusted[i] = running
    return adjusted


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


def how_made(run: FinishedRun) -> tuple[str, str, str]:
    """The CPUs a run trained on (without the vendors' (R) and "Processor"), whether its loss was compiled (yes, no,
    mixed) and the runs of its processes (1, or a population's size), from summary.json's sessions."""
    sessions = run.sessions or [{}]
    flags = {session.get("compile") for session in sessions}
    cpus = {re.sub(r"\((R|TM)\)| Processor| CPU", "", session.get("cpu", NOT_RECORDED)) for session in sessions}
    sizes = {str(session.get("population", 1)) for session in run.sessions} if run.sessions else {NOT_RECORDED}
    return (" + ".join(sorted(cpus)),
            NOT_RECORDED if None in flags else "mixed" if len(flags) > 1 else "yes" if flags.pop() else "no",
            " + ".join(sorted(sizes)))


def t_test_power(gap: float, pooled_std: float, seeds: int, alpha: float = 0.05) -> float:
    """The probability that a two-sided two-sample t-test at level `alpha` (equal variances, `seeds` runs a side)
    finds a true difference of `gap` between means whose runs spread with `pooled_std`: the noncentral t's mass beyond
    the critical values, not the normal approximation (poor at a few seeds)."""
    df, noncentrality = 2 * seeds - 2, abs(gap) / pooled_std * math.sqrt(seeds / 2)
    critical = stats.t.ppf(1 - alpha / 2, df)
    power = float(stats.nct.sf(critical, df, noncentrality) + stats.nct.cdf(-critical, df, noncentrality))
    return 1.0 if math.isnan(power) else power  # scipy's nct gives NaN only far beyond the critical value


def seeds_for_power(gap: float, pooled_std: float, power: float = 0.8, most: int = 1000) -> int | None:
    """The fewest seeds a side at which t_test_power reaches `power` (None: not within `most`)."""
    return next((seeds for seeds in range(2, most + 1) if t_test_power(gap, pooled_std, seeds) >= power), None)
