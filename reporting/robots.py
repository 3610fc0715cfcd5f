"""The ε_t study on the robots, each at the settings it runs at: each MuJoCo robot's strategies beside constant
(mujoco_study), and rliable's probability that a strategy improves on constant over the MuJoCo robots, and over those
and the PyBullet robots together (improvement_mujoco_study, improvement_robots). The MuJoCo robots' runs lie in two
variants (Hopper-v5 at CleanRL's settings, the others at the RL Zoo's), so no one variant's tables hold them all."""

from __future__ import annotations

import csv
from pathlib import Path

from reporting.figures import improvement_figure
from reporting.finished import BASELINE, MIN_SEEDS
from reporting.statistics import probability_of_improvement
from reporting.tables import IMPROVEMENT_HEADER, Variant, improvement_rows, welch_against_baseline, write_markdown
from schedules import SCHEDULES
from tasks import TASK_GROUPS

# The variant of each robot's ε_t study: its settings' suffix, as its calibration chose them (results/README.md).
MUJOCO_STUDY = {"Hopper-v5": "__cleanrl", "Walker2d-v5": "", "HalfCheetah-v5": ""}
ROBOT_STUDIES = {"mujoco_study": MUJOCO_STUDY,
                 "robots": {**MUJOCO_STUDY, **dict.fromkeys(TASK_GROUPS["pybullet"], "")}}


def study_cells(variants: list[Variant], study: dict[str, str]) -> tuple[dict, list[str]] | None:
    """Metric II of every (task, strategy) of `study` on the grid's seeds of its task's variant, and the strategies;
    None unless every task has every strategy of its variant at one seed count of at least MIN_SEEDS."""
    by_suffix = {variant.suffix: variant for variant in variants}
    if any(suffix not in by_suffix for suffix in study.values()):
        return None
    schedules = by_suffix[next(iter(study.values()))].schedules
    cells = {(env_id, schedule): by_suffix[suffix].grid_values("II", env_id, schedule)
             for env_id, suffix in study.items() for schedule in schedules}
    counts = {len(values) if values is not None else 0 for values in cells.values()}
    if BASELINE not in schedules or len(schedules) < 2 or len(counts) != 1 or counts.pop() < MIN_SEEDS:
        return None
    return cells, schedules


def robot_improvement_tables(variants: list[Variant], out: Path) -> tuple[list[str], dict]:
    """The tables, and each study's estimates by its name (for the forest plot)."""
    sections, by_study = [], {}
    for name, study in ROBOT_STUDIES.items():
        if (found := study_cells(variants, study)) is None:
            continue
        cells, schedules = found
        tasks = list(study)
        estimates = by_study[name] = probability_of_improvement(cells, tasks, schedules)
        header, rows = IMPROVEMENT_HEADER, improvement_rows(estimates)
        with open(out / f"improvement_{name}.csv", "w", newline="") as file:
            csv.writer(file).writerows([header, *rows])
        settings = ", ".join(f"{env_id}{suffix}" for env_id, suffix in study.items())
        sections.append(write_markdown(out / f"improvement_{name}.md", header, rows,
                                       f"Probability that a run of the strategy beats one of {BASELINE}: "
                                       f"{'the MuJoCo robots' if name == 'mujoco_study' else 'the robots'}",
                                       f"rliable's, the mean over {settings} (each task at the settings of its "
                                       "variant, time limits bootstrapped), with 95% stratified bootstrap CIs"))
        improvement_figure(out / f"improvement_{name}.png", estimates, tasks,
                           "each at its study's settings, time limits bootstrapped")
    return sections, by_study


def mujoco_study_table(variants: list[Variant], out: Path) -> list[str]:
    """A row per MuJoCo robot that has runs at its study's settings: each strategy's Metric II over all its seeds
    (as metric_II and welch_ci count them), and its Welch interval against constant's where both have MIN_SEEDS."""
    by_suffix = {variant.suffix: variant for variant in variants}
    header, rows = ["task", *SCHEDULES], []
    for env_id, suffix in MUJOCO_STUDY.items():
        if (variant := by_suffix.get(suffix)) is None or env_id not in variant.envs:
            continue
        cells = variant.cells["II"]
        baseline = cells.get((env_id, BASELINE))
        row = [f"{env_id}{suffix}"]
        for schedule in SCHEDULES:
            if (values := cells.get((env_id, schedule))) is None:
                row.append("—")
                continue
            cell = variant.ours(values)
            if schedule != BASELINE and baseline is not None and (
                    interval := welch_against_baseline(values, baseline)) is not None:
                low, high, verdict = interval
                cell += f" [{low:.1f}, {high:.1f}]" + {"better": " ↑", "worse": " ↓"}.get(verdict, "")
            row.append(cell)
        rows.append(row)
    if not rows:
        return []
    with open(out / "mujoco_study.csv", "w", newline="") as file:
        csv.writer(file).writerows([header, *rows])
    return [write_markdown(out / "mujoco_study.md", header, rows,
                           f"The ε_t study on the MuJoCo robots: Metric II, and its 95% Welch interval against "
                           f"{BASELINE}'s",
                           "mean ± std over seeds (n= where not the grid's), then [low, high] of the strategy's "
                           f"Metric II minus {BASELINE}'s where each has {MIN_SEEDS} seeds or more, ↑ / ↓ where it "
                           "leaves out 0; each robot at its study's settings (Hopper-v5 at CleanRL's, the others at "
                           "the RL Zoo's), time limits bootstrapped")]
