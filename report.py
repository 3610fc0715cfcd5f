"""The study's tables and figures (SPEC §6) from a directory of finished runs.

    python report.py runs/paper                   # writes runs/paper/report/
    python report.py runs/paper --out results/

Reads every run directory under RUNS_DIR (config.json, episodes.csv, checkpoint.pt) and writes:

    metric_I.md / .csv        Metric I: mean return over all training episodes, task × strategy, mean ± std over seeds
    metric_II.md / .csv       Metric II: mean return of the last 100 training episodes, the same way
    best_counts.md / .csv     per strategy: in how many tasks it had the best mean, per metric
    bootstrap_ci.md / .csv    95% bootstrap CI of Metric II(strategy) − Metric II(constant), per task
    curves_classic.png, curves_box2d.png, curves_pybullet.png
                              learning curves: mean over seeds, a light std band and a dark standard-error band
    schedules.png             the five strategies, ε against t/T
    clipped_objective.png     the clipped objective against r for Â > 0 and Â < 0 at a few t
    report.md                 all tables, and the runs that are missing or incomplete

Returns are the raw environment returns that the runs logged. Std is the sample std over seeds (ddof 1).
A run counts only when its checkpoint says it finished; the report names every run that is missing (another run
has its task, strategy and seed values, but it is not there) or incomplete, instead of quietly averaging fewer seeds.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from ppo_clip import clipped_surrogate, run_status  # noqa: E402
from schedules import SCHEDULES, make_clip_schedule  # noqa: E402

TASK_GROUPS = {
    "classic": ("CartPole-v1", "Pendulum-v1", "Acrobot-v1"),
    "box2d": ("LunarLanderContinuous-v3", "BipedalWalker-v3", "CarRacing-v3"),
    "pybullet": ("HopperBulletEnv-v0", "Walker2DBulletEnv-v0", "HalfCheetahBulletEnv-v0"),
}
LAST_EPISODES = 100  # Metric II
BASELINE = "constant"


@dataclass
class Run:
    env_id: str
    schedule: str
    seed: int
    total_timesteps: int
    steps: np.ndarray  # global step at which each training episode ended
    returns: np.ndarray  # its raw return
    path: Path

    @property
    def metric_one(self) -> float:
        return float(self.returns.mean())

    @property
    def metric_two(self) -> float:
        return float(self.returns[-LAST_EPISODES:].mean())


# ----------------------------------------------------------------------------------------------------------------
# Reading runs
# ----------------------------------------------------------------------------------------------------------------


def load_runs(runs_dir: Path) -> tuple[list[Run], list[str]]:
    """The finished runs under `runs_dir`, and a line for each run that is incomplete or missing."""
    runs, keys, problems = [], set(), []
    for config_path in sorted(runs_dir.rglob("config.json")):
        run_dir = config_path.parent
        config = json.loads(config_path.read_text())
        key = (config["env_id"], config["clip_schedule"], int(config["seed"]))
        keys.add(key)
        status = run_status(run_dir)
        if status != "finished":
            problems.append(f"incomplete ({status}): {run_dir}")
            continue
        steps, returns = read_episodes(run_dir / "episodes.csv")
        if len(returns) == 0:
            problems.append(f"finished without a single ended episode (budget below one episode?): {run_dir}")
            continue
        runs.append(Run(*key, int(config["total_timesteps"]), steps, returns, run_dir))
    envs, schedules, seeds = ({key[i] for key in keys} for i in range(3))
    for key in sorted(set(itertools.product(envs, schedules, seeds)) - keys):
        problems.append(f"missing: {key[0]} {key[1]} seed {key[2]}")
    return runs, problems


def read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.exists():
        return np.zeros(0, int), np.zeros(0)
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    return np.array([int(row["global_step"]) for row in rows]), np.array([float(row["return"]) for row in rows])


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
    markdown = "\n".join([f"### {title}", "", "| " + " | ".join(header) + " |",
                          "|" + "---|" * len(header), *("| " + " | ".join(row) + " |" for row in rows)])
    (out / f"{name}.md").write_text(markdown + "\n")
    return markdown


def tables(runs: list[Run], envs: list[str], schedules: list[str], out: Path) -> list[str]:
    all_cells = {"I": per_cell(runs, "metric_one"), "II": per_cell(runs, "metric_two")}
    most_seeds = max(len(values) for values in all_cells["I"].values())
    sections = []
    for label, cells in all_cells.items():
        rows = []
        for env_id in envs:
            row = [env_id]
            for schedule in schedules:
                values = cells.get((env_id, schedule))
                if values is None:
                    row.append("—")
                    continue
                mean, std = mean_std(values)
                cell = f"{mean:.1f} ± {std:.1f}" if len(values) > 1 else f"{mean:.1f}"
                row.append(cell + (f" (n={len(values)})" if len(values) < most_seeds else ""))
            rows.append(row)
        what = "all training episodes" if label == "I" else f"the last {LAST_EPISODES} training episodes"
        sections.append(write_table(out, f"metric_{label}", ["task", *schedules], rows,
                                    f"Metric {label}: mean return of {what} (mean ± std over seeds)"))

    counts = {label: best_counts(cells, envs, schedules) for label, cells in all_cells.items()}
    rows = [[schedule, str(counts["I"][schedule]), str(counts["II"][schedule])] for schedule in schedules]
    sections.append(write_table(out, "best_counts", ["strategy", "Metric I", "Metric II"], rows,
                                "Tasks in which each strategy had the best mean"))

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
    sections.append(write_table(out, "bootstrap_ci", ["task", "strategy", "difference", "CI low", "CI high", "reading"],
                                rows, f"Metric II minus {BASELINE}'s: 95% bootstrap confidence interval over seeds"))
    return sections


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


def learning_curves(runs: list[Run], group: str, schedules: list[str], out: Path, smooth: int) -> Path:
    envs = TASK_GROUPS[group]
    figure, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    colors = dict(zip(SCHEDULES, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for ax, env_id in zip(axes, envs, strict=True):
        env_runs = [run for run in runs if run.env_id == env_id]
        ax.set_title(env_id)
        ax.set_xlabel("environment steps")
        if not env_runs:
            ax.text(0.5, 0.5, "no finished runs", ha="center", va="center", transform=ax.transAxes)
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
            ax.plot(grid, mean, color=color, label=f"{schedule} ({len(curves)} seeds)")
            ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.12, linewidth=0)
            ax.fill_between(grid, mean - sem, mean + sem, color=color, alpha=0.35, linewidth=0)
        ax.legend(fontsize=8)
    axes[0].set_ylabel(f"episode return (mean of last {smooth})")
    figure.suptitle("Learning curves: mean over seeds, light band ± std, dark band ± standard error")
    figure.tight_layout()
    path = out / f"curves_{group}.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def schedule_figure(out: Path, clip_init: float = 0.2) -> Path:
    """ε against t/T for each strategy with its defaults; movavg as the band its bounds allow, since its path
    depends on the policy changes of a run."""
    fractions = np.linspace(0, 1, 401)
    figure, ax = plt.subplots(figsize=(6.5, 4))
    for name in ("constant", "linear", "exponential", "zshape"):
        schedule = make_clip_schedule(name, clip_init)
        ax.plot(fractions, [schedule.value(int(f * 1_000_000), 1_000_000) for f in fractions], label=name)
    movavg = make_clip_schedule("movavg", clip_init)
    ax.fill_between(fractions, movavg.lower, movavg.upper, color="grey", alpha=0.2,
                    label=f"movavg: mean of recent |r − 1|, kept in [{movavg.lower}, {movavg.upper}]")
    ax.set_xlabel("training progress t / T")
    ax.set_ylabel("clipping range ε")
    ax.set_title(f"Clipping-range strategies (ε0 = {clip_init})")
    ax.legend(fontsize=8)
    figure.tight_layout()
    path = out / "schedules.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def objective_figure(out: Path, clip_init: float = 0.2, fractions=(0.0, 0.5, 0.9)) -> Path:
    """min(r·Â, clip(r, 1 − ε_t, 1 + ε_t)·Â) against r, for Â = +1 and Â = −1, with the linear strategy's ε_t."""
    import torch

    ratio = torch.linspace(0.0, 2.0, 401)
    schedule = make_clip_schedule("linear", clip_init)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="report.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs_dir", type=Path, help="directory holding the run directories (searched recursively)")
    parser.add_argument("--out", type=Path, help="where to write the report (default: RUNS_DIR/report)")
    parser.add_argument("--smooth", type=int, default=10, help="learning curves: episodes averaged per point (10)")
    args = parser.parse_args(argv)
    if not args.runs_dir.is_dir():
        print(f"report.py: error: RUNS_DIR {args.runs_dir} is not a directory", file=sys.stderr)
        return 2
    if args.smooth < 1:
        print(f"report.py: error: --smooth must be >= 1, got {args.smooth}", file=sys.stderr)
        return 2
    out = args.out or args.runs_dir / "report"
    out.mkdir(parents=True, exist_ok=True)

    runs, problems = load_runs(args.runs_dir)
    for problem in problems:
        print(problem)
    if not runs:
        print(f"report.py: error: no finished run under {args.runs_dir}", file=sys.stderr)
        return 1
    all_envs = [env for group in TASK_GROUPS.values() for env in group]
    envs = ordered({run.env_id for run in runs}, all_envs)
    schedules = ordered({run.schedule for run in runs}, SCHEDULES)
    sections = tables(runs, envs, schedules, out)
    for group in TASK_GROUPS:
        learning_curves(runs, group, schedules, out, args.smooth)
    schedule_figure(out)
    objective_figure(out)
    problem_section = "\n".join(["### Missing or incomplete runs", "", *(f"- {p}" for p in problems or ["none"])])
    (out / "report.md").write_text("\n\n".join([f"# Report on {args.runs_dir}", f"{len(runs)} finished runs.",
                                                *sections, problem_section]) + "\n")
    print(f"report of {len(runs)} finished runs written to {out}"
          + (f"; {len(problems)} missing or incomplete (listed above and in report.md)" if problems else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
