"""Finished runs and reference tables as report.py reads them: the run directories, their metrics, and the order
of tasks and strategies."""

from __future__ import annotations

import csv
import itertools
import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runs import ENVPOOL_SUFFIX, NO_BOOTSTRAP_SUFFIX, run_status, variant_suffix
from tasks import study_tasks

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


def grid_seeds(cell_seeds: Iterable[Iterable[int]]) -> frozenset[int]:
    """The seeds of a variant's grid: the seed set that most of its (task, strategy) cells were run with (a tie: the
    larger set). A check's extra seeds of a few cells are not the grid's: the others do not miss them, and a
    probability of improvement leaves them out."""
    counts = Counter(frozenset(seeds) for seeds in cell_seeds)
    return max(counts, key=lambda seeds: (counts[seeds], len(seeds), sorted(seeds)))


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
    clip_lower: float | None = None  # movavg's floor ε_lb (config.json's clip_lower)
    lengths: np.ndarray = field(default_factory=lambda: np.zeros(0))  # each training episode's length
    time_limit: int | None = None  # config.json's max_episode_steps (None: the env's registered one)
    clip_upper: float | None = None  # movavg's ceiling ε_ub (config.json's clip_upper; None: ε0)

    @property
    def metric_one(self) -> float:
        return float(self.returns.mean())

    @property
    def metric_two(self) -> float:
        return float(self.returns[-LAST_EPISODES:].mean())

    @property
    def core_seconds(self) -> float:
        """Its share of the training time of the processes it ran in: a population's time shared among its members
        (summary.json's train_seconds is the process's for every member)."""
        if not self.sessions or any("train_seconds" not in session for session in self.sessions):
            return self.train_seconds  # sessions from before summary.json timed each: one process per run
        return sum(session["train_seconds"] / session.get("population", 1) for session in self.sessions)

    @property
    def at_half(self) -> float | None:
        """The mean of the last LAST_EPISODES episodes that ended by T/2 (None: none had)."""
        halfway = self.returns[self.steps <= self.total_timesteps / 2][-LAST_EPISODES:]
        return float(halfway.mean()) if len(halfway) else None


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
        steps, returns, lengths = read_columns(run_dir / "episodes.csv", "global_step", "return", "length")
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
                                config.get("clip_init", FinishedRun.clip_init), summary.get("sessions"), evaluation,
                                config.get("clip_lower"), lengths.astype(int), config.get("max_episode_steps"),
                                config.get("clip_upper")))
    for variant in sorted({key[3] for key in keys}):
        variant_keys = {key for key in keys if key[3] == variant}
        cells = {}
        for env_id, schedule, seed, _ in variant_keys:
            cells.setdefault((env_id, schedule), set()).add(seed)
        envs, schedules = ({cell[i] for cell in cells} for i in range(2))
        seeds = grid_seeds(cells.values())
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
    """Tasks in the order of tasks.TASK_GROUPS (the study's, then those that extend it), then any others sorted."""
    return ordered(env_ids, study_tasks(extensions=True))
