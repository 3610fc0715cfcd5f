"""The figures: learning curves, the schedules, the probability of improvement and the clipped objective."""

from __future__ import annotations

import itertools
import textwrap
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from reporting.finished import BASELINE, FinishedRun, ordered_tasks  # noqa: E402
from schedules import SCHEDULES, ClipSchedule, make_clip_schedule  # noqa: E402
from tasks import TASK_GROUPS  # noqa: E402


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
    # a panel per ε0, one under the other, each with its legend beside it: the figure reads at a page's width
    figure, axes = plt.subplots(len(clip_inits), 1, figsize=(9, 0.6 + 3.2 * len(clip_inits)), squeeze=False)
    colors = strategy_colors()
    for ax, clip_init in zip(axes[:, 0], clip_inits, strict=True):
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
        ax.set_title(textwrap.fill(f"ε0 = {clip_init:g}: {tasks}", 90), fontsize=8)
        ax.set(xlabel="training progress t / T", ylabel="clipping range ε", xlim=(0, 1))
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1), frameon=False)
    figure.suptitle(textwrap.fill(f"Clipping-range strategies (dashed: the ε that the runs of a strategy that "
                                  f"follows the run used); {title}", 100), fontsize=9)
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
    heading = textwrap.fill(f"Over {', '.join(tasks)}; {title}", 85)  # wrapped: within the figure's width
    figure, ax = plt.subplots(figsize=(6.5, 1.0 + 0.5 * len(estimates) + 0.15 * heading.count("\n")))
    names = list(estimates)
    points = np.array([estimates[name][0] for name in names])
    lows = np.array([estimates[name][1] for name in names])
    highs = np.array([estimates[name][2] for name in names])
    ax.errorbar(points, range(len(names)), xerr=[points - lows, highs - points], fmt="o", capsize=4)
    ax.axvline(0.5, color="grey", linestyle=":")
    ax.set_yticks(range(len(names)), names)
    ax.set(xlim=(0, 1), xlabel=f"P(strategy > {BASELINE}), 95% stratified bootstrap CI, even odds dotted")
    ax.invert_yaxis()  # the strategies top to bottom in their registry's order, as the tables list them
    ax.set_title(heading, fontsize=8)
    return save_figure(figure, path)


def forest_figure(path: Path, by_set: dict[str, dict], title: str) -> Path:
    """The answer at a glance: P(strategy > constant) with its 95% interval, one row per strategy, for each set of
    tasks (a task group, and all of them), even odds marked; an interval wholly left of it is a strategy that loses
    to constant there, wholly right one that wins."""
    count = sum(len(estimates) for estimates in by_set.values())
    figure, ax = plt.subplots(figsize=(6.5, 1.2 + 0.28 * count + 0.35 * len(by_set)))
    drawn = [schedule for estimates in by_set.values() for schedule in estimates]
    order = [*SCHEDULES, *(schedule for schedule in dict.fromkeys(drawn) if schedule not in SCHEDULES)]
    colors = {schedule: f"C{order.index(schedule)}" for schedule in drawn}  # each strategy's colour of the curves
    y, ticks, labels = 0.0, [], []
    for band, (name, estimates) in enumerate(by_set.items()):
        top = y
        ax.text(0.01, y - 0.55, name, fontsize=8, fontweight="bold", va="center")
        y += 0.4
        for schedule, (point, low, high) in estimates.items():
            ax.errorbar(point, y, xerr=[[point - low], [high - point]], fmt="o", capsize=3, color=colors[schedule])
            ticks.append(y)
            labels.append(schedule)
            y += 1
        if band % 2 == 0:
            ax.axhspan(top - 1, y - 0.5, color="0.94", zorder=0)
        y += 0.5
    ax.axvline(0.5, color="black", linestyle=":", linewidth=1)
    ax.set_yticks(ticks, labels, fontsize=8)
    ax.set_xticks([0, 0.25, 0.5, 0.75, 1], ["0", "0.25", "0.5\neven odds", "0.75", "1"], fontsize=8)
    ax.set(xlim=(0, 1), ylim=(y - 0.5, -1))
    ax.set_xlabel(f"P(a run of the strategy beats one of {BASELINE}), 95% CI", fontsize=8)
    ax.set_title(title, fontsize=9, wrap=True)
    figure.tight_layout()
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
