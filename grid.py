"""The study's grid as run_all.sh makes it: which runs to make, how each one starts, and where it runs.

    python grid.py run [OPTIONS]    what run_all.sh execs (bash run_all.sh --help lists the options)
    python grid.py task DIR N       make run N (0-based) of the task list in DIR: what a Slurm array task runs

Tasks and budgets come from envs.py, strategies from schedules.py, run directories and their status from runs.py,
each run's settings (checked before any run starts) from ppo_clip.Args through configuration.run_settings.
Each run is one ppo_clip.py process, made here (--jobs at a time) or by one task of a Slurm job array. A run decides
only when it starts whether to resume (start_flags), so that rerunning the same command, or a Slurm task that starts
hours after it was submitted, continues whatever its directory holds by then.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import configuration
    import envs
    import runs
    import schedules
    import tasks
    from configuration import (
        UsageError,  # a bad option: one line, 'run_all.sh: error: ...', exit code 2, nothing written
    )
    from ppo_clip import Args
except ImportError as error:  # run_all.sh's one-line error, not a traceback, for a Python without the packages
    print(f"run_all.sh: error: {sys.executable} cannot import the project's modules ({error}); give --python the "
          "Python of the project's environment", file=sys.stderr)
    sys.exit(2)

HERE = Path(__file__).absolute().parent  # not resolved: the commands name the directory as run_all.sh was given it
DEFAULT_OUT = "runs/paper"  # with --timesteps-scale F: runs/paper-scaleF
NUMBER = re.compile(r"([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?")


# Slurm sends SIGTERM this many seconds before a task's time limit. A run stopped by it finishes the iteration under
# way and writes its checkpoint, and both must fit in the lead: the longest iteration of the study's tasks is
# CarRacing-v3's, about a minute on one core (benchmarks/measurements/breakdown/), and machines of one kind differ by
# up to 3.5×. tests/test_grid.py checks the lead against the committed measurements; docs/runs.md sizes --time.
SLURM_SIGNAL_LEAD = 300


def cores() -> int:
    return len(os.sched_getaffinity(0))


class OptionParser(argparse.ArgumentParser):
    """argparse with run_all.sh's errors: each a UsageError of one line, in the words run_all.sh has always used."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.flags, self.value_flags = set(), set()  # every option, and those that take a value

    def add_argument(self, *flags, **kwargs):
        action = super().add_argument(*flags, **kwargs)
        self.note(action)
        return action

    def note(self, action: argparse.Action) -> None:
        self.flags.update(action.option_strings)
        if action.nargs != 0:
            self.value_flags.update(action.option_strings)

    def error(self, message: str):
        raise UsageError(message)


class SbatchFlag(argparse.Action):
    """--partition, --time and --account go to sbatch as FLAG=VALUE, --sbatch-args as its words, in the order given."""

    def __call__(self, parser, namespace, value, option_string=None):
        words = value.split() if option_string == "--sbatch-args" else [f"{option_string}={value}"]
        namespace.sbatch = [*namespace.sbatch, *words]


def option_parser() -> OptionParser:
    """Every run_all.sh option, its default and its help, once."""
    allowed, strategies = ", ".join(tasks.study_tasks(extensions=True)), ", ".join(schedules.SCHEDULES)
    parser = OptionParser(prog="bash run_all.sh", add_help=False, allow_abbrev=False,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument
    add("-h", "--help", action="store_true", help="show this help and exit")
    add("--envs", metavar="LIST", default=",".join(tasks.study_tasks()),
        help="comma list of tasks (default: the study's nine; the MuJoCo tasks, which extend the study, run only when "
             f"named); allowed: {allowed}")
    add("--schedules", metavar="LIST", default=",".join(schedules.SCHEDULES),
        help=f"comma list of strategies (default: all five): {strategies}")
    add("--seeds", metavar="LIST", default="1,2,3,4,5",
        help="comma list of seeds, non-negative integers (default: %(default)s)")
    add("--jobs", metavar="N", default=str(cores()),
        help="runs in parallel; with slurm, the array's throttle (default: number of cores, %(default)s)")
    add("--launcher", metavar="local|slurm", default="local",
        help="run here, or submit one Slurm job array (one run per task, 1 CPU each) (default: %(default)s)")
    add("--timesteps-scale", metavar="F", default="1", help="multiply every task's budget by F > 0 (default: 1)")
    add("--out", metavar="DIR", help=f"where the runs go (default: {DEFAULT_OUT}; with --timesteps-scale F: "
                                     f"{DEFAULT_OUT}-scaleF)")
    add("--dry-run", action="store_true", help="print one 'python ppo_clip.py ...' command per run to be made, and "
                                               "run nothing")
    add("--no-truncation-bootstrap", dest="no_bootstrap", action="store_true",
        help="run as the study's Stable-Baselines3 (< 1.4.0) did: a time limit ends an episode like a termination "
             "(no bootstrap from V(final observation)); the runs go to "
             "OUT/ENV__SCHEDULE__SEED__no-truncation-bootstrap")
    add("--compile", action="store_true",
        help="pass --compile to every run: torch.compile the loss, for faster gradient steps on the 64x64 MLP tasks "
             "after a compilation per run (worth it for the 1e6 and 2e6 step budgets: benchmarks/README.md)")
    add("--env-backend", metavar="gymnasium|envpool", default="gymnasium",
        help="the runs' envs (default: %(default)s); envpool: EnvPool's, for the tasks it runs "
             f"({', '.join(envs.ENVPOOL_TASKS)}), in OUT/ENV__SCHEDULE__SEED__envpool")
    add("--settings", metavar="NAME", default="study",
        help=f"the tasks' settings: study (the default) or {', '.join(tasks.NAMED_SETTINGS)}, for the tasks they cover "
             "(python ppo_clip.py --help lists them), in OUT/ENV__SCHEDULE__SEED__NAME")
    add("--runs-per-process", metavar="N", default="1",
        help="train up to N runs of a task that have no checkpoint in one process (population.py): each is the run it "
             "would be alone, for a fraction of the core-hours; 1 (the default): one process per run. Interrupted "
             "runs resume as they were made, and pixel tasks (CarRacing) always run one per process")
    add("--python", metavar="PATH", help="the Python to run with (default: $PYTHON, or python3 from PATH)")
    slurm = parser.add_argument_group("slurm only")
    for action in (
            slurm.add_argument("--partition", "--time", "--account", action=SbatchFlag, dest="sbatch", default=[],
                               metavar="VALUE", help="passed to sbatch as --partition, --time, --account"),
            slurm.add_argument("--sbatch-args", action=SbatchFlag, dest="sbatch", metavar='"ARGS"',
                               help='further sbatch flags, e.g. "--qos=low --mem-per-cpu=4G"'),
            slurm.add_argument("--wait", action="store_true", help="wait for the array to finish, then make the "
                               "report here; without it, the report is a Slurm job that starts once every task of "
                               "the array has ended")):
        parser.note(action)
    return parser


@dataclasses.dataclass
class Grid:
    """run_all.sh's options, checked."""

    env_ids: list[str]
    schedules: list[str]
    seeds: list[int]
    out: Path
    scale: str  # as given: it names the default --out, and "1" means the study's budgets, passed as no flag
    jobs: int
    launcher: str
    sbatch: list[str]  # sbatch's flags from --partition, --time, --account and --sbatch-args
    dry_run: bool
    compile: bool
    no_bootstrap: bool
    wait: bool
    runs_per_process: int = 1
    env_backend: str = "gymnasium"
    settings: str = "study"


def parse(argv: list[str]) -> dict:
    """run_all.sh's options: strings, True for the switches, and sbatch's flags. A value flag takes the next word as
    its value whatever it starts with (an --sbatch-args of "--qos=low"); --flag=value is not an option (run_all.sh
    reads --python before grid.py does, as two words)."""
    parser = option_parser()
    words, argv = [], list(argv)
    while argv:
        word = argv.pop(0)
        if word not in parser.flags:
            raise UsageError(f"unknown option '{word}' (see --help)")
        if word in parser.value_flags:
            if not argv:
                raise UsageError(f"{word} needs a value")
            word = f"{word}={argv.pop(0)}"  # argparse's own spelling of "this is the value"
        words.append(word)
    return vars(parser.parse_args(words))


def usage() -> str:
    return option_parser().format_help().rstrip()


def listed(flag: str, value: str, hint: str) -> list[str]:
    if value == "":
        raise UsageError(f"{flag} is empty; {hint}")
    return value.split(",")


def no_repeats(flag: str, items: list[str], key=str) -> None:
    """Two runs of one directory at once would clobber each other."""
    seen = set()
    for item in items:
        if key(item) in seen:
            raise UsageError(f"{flag}: '{item}' is given twice")
        seen.add(key(item))


def check(given: dict) -> Grid:
    """The options checked, every one of them before anything starts; UsageError names the flag and what it allows.
    (--python is run_all.sh's: it has started this Python with it, so sys.executable is that Python.)"""
    all_envs, all_schedules = tasks.study_tasks(extensions=True), list(schedules.SCHEDULES)
    allowed_envs, allowed_schedules = ", ".join(all_envs), ", ".join(all_schedules)
    env_ids = listed("--envs", given["envs"], f"allowed: {allowed_envs}")
    strategies = listed("--schedules", given["schedules"], f"allowed: {allowed_schedules}")
    seeds = listed("--seeds", given["seeds"], "give non-negative integers such as 1,2,3")
    for env_id in env_ids:
        if env_id not in all_envs:
            raise UsageError(f"--envs: unknown task '{env_id}'; allowed: {allowed_envs}")
    for strategy in strategies:
        if strategy not in all_schedules:
            raise UsageError(f"--schedules: unknown strategy '{strategy}'; allowed: {allowed_schedules}")
    for seed in seeds:
        if not re.fullmatch("[0-9]+", seed):
            raise UsageError(f"--seeds: '{seed}' is not a non-negative integer")
    no_repeats("--envs", env_ids)
    no_repeats("--schedules", strategies)
    no_repeats("--seeds", seeds, key=int)  # 1 and 01 are one run directory
    env_backend = given["env_backend"]
    if env_backend not in ("gymnasium", "envpool"):
        raise UsageError(f"--env-backend: '{env_backend}'; allowed: gymnasium, envpool")
    named = given["settings"]
    if named not in ("study", *tasks.NAMED_SETTINGS):
        raise UsageError(f"--settings: '{named}'; allowed: study, {', '.join(tasks.NAMED_SETTINGS)}")
    for env_id, strategy in itertools.product(env_ids, strategies):  # as ppo_clip.py will check each run
        try:
            configuration.run_settings(Args, env_id, {"clip_schedule": strategy, "env_backend": env_backend,
                                             "settings": named})
        except (ValueError, tasks.MissingPackage) as error:
            raise UsageError(f"--envs {env_id} with --schedules {strategy}: ppo_clip.py would refuse its runs, with "
                             f"the task's settings: {error}") from None
    jobs = given["jobs"]
    if not re.fullmatch("[1-9][0-9]*", jobs):
        raise UsageError(f"--jobs: '{jobs}' is not a positive integer")
    runs_per_process = given["runs_per_process"]
    if not re.fullmatch("[1-9][0-9]*", runs_per_process):
        raise UsageError(f"--runs-per-process: '{runs_per_process}' is not a positive integer")
    launcher = given["launcher"]
    if launcher not in ("local", "slurm"):
        raise UsageError(f"--launcher: '{launcher}'; allowed: local, slurm")
    scale = given["timesteps_scale"]
    if not NUMBER.fullmatch(scale) or float(scale) <= 0:
        raise UsageError(f"--timesteps-scale: '{scale}' is not a number > 0")
    if launcher == "local" and (given["sbatch"] or given["wait"]):
        raise UsageError("--partition, --time, --account, --sbatch-args and --wait need --launcher slurm")
    if launcher == "slurm" and not given["dry_run"] and shutil.which("sbatch") is None:
        raise UsageError("--launcher slurm: sbatch is not on PATH")
    # A quick look at a smaller scale must not pass for the study's runs. Absolute: a Slurm task may start elsewhere.
    out = Path.cwd() / (given["out"] or (DEFAULT_OUT if scale == "1" else f"{DEFAULT_OUT}-scale{scale}"))
    return Grid(env_ids=env_ids, schedules=strategies, seeds=[int(seed) for seed in seeds], out=out, scale=scale,
                jobs=int(jobs), launcher=launcher, sbatch=given["sbatch"], dry_run=given["dry_run"],
                compile=given["compile"], no_bootstrap=given["no_bootstrap"],
                wait=given["wait"], runs_per_process=int(runs_per_process), env_backend=env_backend,
                settings=named)


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    """A run of the grid: where it goes, its budget, and the ppo_clip.py command that makes it alone."""

    run_dir: Path
    budget: int  # total timesteps
    command: list[str]  # ppo_clip.py's, before start_flags
    env_id: str
    member: tuple[str, int]  # (strategy, seed): how population.py --members names it


def grid_runs(grid: Grid) -> list[PlannedRun]:
    """Every run of the grid, task by task, then strategy, then seed."""
    made = []
    for env_id in grid.env_ids:
        budget = max(1, round(tasks.task_settings(env_id, grid.settings)["total_timesteps"] * float(grid.scale)))
        for strategy in grid.schedules:
            for seed in grid.seeds:
                name = runs.default_run_dir(env_id, strategy, seed, runs.variant_suffix(
                    {"truncation_bootstrap": not grid.no_bootstrap, "env_backend": grid.env_backend,
                     "settings": grid.settings})).name
                command = [sys.executable, str(HERE / "ppo_clip.py"), "--env-id", env_id, "--clip-schedule", strategy,
                           "--seed", str(seed), "--run-dir", str(grid.out / name)]
                if grid.scale != "1":
                    command += ["--total-timesteps", str(budget)]
                if grid.compile:
                    command.append("--compile")
                command += variant_flags(grid)
                if grid.no_bootstrap:
                    command.append("--no-truncation-bootstrap")
                made.append(PlannedRun(grid.out / name, budget, command, env_id, (strategy, seed)))
    return made


def status(run_dir: Path) -> str:
    """runs.run_status, and 'unevaluated' for a finished run whose evaluation did not happen and can (--resume makes
    it from the checkpoint). A finished run kept without its checkpoint (results/) is finished: there is nothing to
    evaluate, and starting it over would delete it."""
    found = runs.run_status(run_dir)
    unevaluated = not (run_dir / "eval.json").exists() and (run_dir / "checkpoint.pt").exists()
    return "unevaluated" if found == "finished" and unevaluated else found


def saved_budget(run_dir: Path) -> int | None:
    """The total timesteps that the run in `run_dir` was started with, where its config.json says."""
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return config.get("total_timesteps") if isinstance(config, dict) else None


def problem(run: PlannedRun, found: str) -> str | None:
    """Why the grid cannot make `run` as it stands (its status is `found`), or None."""
    if found == "started" and (run.run_dir / "checkpoint.pt").exists():
        return f"{run.run_dir}: its checkpoint is unreadable; move the directory away to start the run over"
    budget = saved_budget(run.run_dir)
    if found != "absent" and budget is not None and budget != run.budget:
        return f"{run.run_dir}: holds a run of {budget} timesteps, this grid asks for {run.budget}; use another --out"
    return None


def start_flags(run_dirs: list[Path]) -> list[str]:
    """How a task starts, from what its directories hold when it starts: --resume from checkpoints, --overwrite the
    files of runs that stopped before their first checkpoint (ppo_clip.py and population.py refuse them otherwise),
    or a fresh start."""
    if all((run_dir / "checkpoint.pt").exists() for run_dir in run_dirs):
        return ["--resume"]
    return ["--overwrite"] if any(runs.run_files(run_dir) for run_dir in run_dirs) else []


@dataclasses.dataclass(frozen=True)
class Task:
    """What one process makes (one task of a Slurm array): a run, or a population of runs of one task."""

    run_dirs: list[Path]
    command: list[str]  # before start_flags

    @property
    def log_name(self) -> str:
        first = self.run_dirs[0].name
        return f"{first}.log" if len(self.run_dirs) == 1 else f"population__{first}__and_{len(self.run_dirs) - 1}.log"


def population_command(grid: Grid, env_id: str, members: list[tuple[str, int]], budget: int) -> list[str]:
    command = [sys.executable, str(HERE / "population.py"), "--env-id", env_id, "--members",
               ",".join(f"{strategy}:{seed}" for strategy, seed in members), "--out", str(grid.out)]
    if grid.scale != "1":
        command += ["--total-timesteps", str(budget)]
    if grid.compile:
        command.append("--compile")
    return command + variant_flags(grid) + (["--no-truncation-bootstrap"] if grid.no_bootstrap else [])


def variant_flags(grid: Grid) -> list[str]:
    """The flags of the grid's env backend and named settings, where they are not the default."""
    return ([] if grid.env_backend == "gymnasium" else ["--env-backend", grid.env_backend]) + (
        [] if grid.settings == "study" else ["--settings", grid.settings])


def saved_population(run_dir: Path) -> tuple[list[str], int | None]:
    """The members of the population that the interrupted run in `run_dir` was last trained in (none for a single
    run), and the step of its checkpoint."""
    try:
        state = runs.load_checkpoint(run_dir / "checkpoint.pt", "--resume")
    except UsageError:
        return [], None
    return state.get("sessions", [{}])[-1].get("population_members", []), state.get("global_step")


def pack(grid: Grid, pending: list[PlannedRun], found: dict[Path, str]) -> list[Task]:
    """The processes that make the pending runs. With --runs-per-process N, runs of a task without a checkpoint (not
    started, or stopped before their first checkpoint: start_flags gives their population --overwrite) go into
    populations of up to N; an interrupted population resumes as one where all its members are interrupted at one
    step (else, as every other interrupted run, its members resume alone)."""
    if grid.runs_per_process == 1:
        return [Task([run.run_dir], run.command) for run in pending]
    by_dir, made, packed = {run.run_dir: run for run in pending}, [], set()
    saved = {run.run_dir: saved_population(run.run_dir) for run in pending if found[run.run_dir] == "interrupted"}
    for run_dir, (names, _) in saved.items():
        members = [grid.out / name for name in names]
        if members and run_dir not in packed and all(member in saved for member in members) and len(
                {saved[member][1] for member in members}) == 1:
            run = by_dir[run_dir]
            made.append(Task(members, population_command(grid, run.env_id, [by_dir[m].member for m in members],
                                                          run.budget)))
            packed.update(members)
    fresh = {}
    for run in pending:
        if run.run_dir in packed:
            continue
        if found[run.run_dir] not in ("absent", "started") or tasks.task_settings(run.env_id,
                                                                                   grid.settings).get("pixels"):
            made.append(Task([run.run_dir], run.command))
        else:
            fresh.setdefault(run.env_id, []).append(run)
    for env_id, env_runs in fresh.items():
        count = -(-len(env_runs) // grid.runs_per_process)  # populations of even sizes, none above N
        for chunk in (env_runs[len(env_runs) * k // count:len(env_runs) * (k + 1) // count] for k in range(count)):
            made.append(Task([run.run_dir for run in chunk], population_command(
                grid, env_id, [run.member for run in chunk], chunk[0].budget)) if len(chunk) > 1 else
                Task([chunk[0].run_dir], chunk[0].command))
    return made


def write_task_list(out: Path, tasks: list[Task]) -> Path:
    """OUT/.grid/TIME.XXXXXXXX/: commands.txt and run_dirs.txt (line N+1: task N, its run directories) and task.sh N,
    which makes task N. One directory per invocation, so that the tasks of an array still queued from an earlier one
    read their own."""
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / ".grid").mkdir(exist_ok=True)
    directory = Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%dT%H%M%S.", time.gmtime()), dir=out / ".grid"))
    (directory / "commands.txt").write_text("".join(shlex.join(task.command) + "\n" for task in tasks))
    (directory / "run_dirs.txt").write_text("".join(shlex.join(map(str, task.run_dirs)) + "\n" for task in tasks))
    task = shlex.join([sys.executable, str(HERE / "grid.py"), "task", str(directory)])
    (directory / "task.sh").write_text("#!/usr/bin/env bash\n# Make run number $1 (0-based) of commands.txt.\n"
                                       f'exec {task} "$1"\n')
    return directory


def task_command(directory: Path, n: int) -> tuple[list[str], Path]:
    """Task n of the task list in `directory`: its command with its start_flags as of now, and its log file."""
    command = shlex.split((directory / "commands.txt").read_text().splitlines()[n])
    task = Task([Path(name) for name in shlex.split((directory / "run_dirs.txt").read_text().splitlines()[n])],
                command)
    return command + start_flags(task.run_dirs), task.run_dirs[0].parent / "logs" / task.log_name


def open_log(path: Path, command: list[str]):
    """The run's log, appended to: each start adds the time and the command, then the run's own output."""
    log = open(path, "a")
    log.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {shlex.join(command)}\n")
    log.flush()
    return log


def task(directory: Path, n: int) -> None:
    """Make run n of the task list in `directory`, with its output in its log."""
    command, log_path = task_command(directory, n)
    log = open_log(log_path, command)
    os.dup2(log.fileno(), sys.stdout.fileno())
    os.dup2(log.fileno(), sys.stderr.fileno())
    # The run replaces this process (as task.sh's shell, and Slurm's batch shell, were replaced by this one), so that
    # SIGTERM from Slurm's time limit or scancel reaches the run itself, which then saves a checkpoint.
    os.execv(command[0], command)


def run_here(directory: Path, count: int, jobs: int) -> int:
    """Make the `count` runs of the task list in `directory` here, `jobs` at a time. SIGINT and SIGTERM go on to the
    running runs, which finish their iteration, save a checkpoint and exit, and no further run starts.
    Returns 0 if every run succeeded, 1 if one failed, and 128 + the signal's number if stopped by one."""
    waiting, running, stopped_by, failed = list(range(count)), [], [], False

    def forward(signum, frame):
        stopped_by.append(signum)
        for process in running:
            process.send_signal(signum)

    previous = {signum: signal.signal(signum, forward) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        while running or (waiting and not stopped_by):
            while waiting and not stopped_by and len(running) < jobs:
                command, log_path = task_command(directory, waiting.pop(0))
                with open_log(log_path, command) as log:
                    # Its own process group: a Ctrl-C in the terminal reaches the run once, through forward(). Twice
                    # would stop it at once, without a checkpoint.
                    running.append(subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                                    stderr=subprocess.STDOUT, process_group=0))
            os.waitid(os.P_ALL, 0, os.WEXITED | os.WNOWAIT)  # until a run ends; poll() below collects it
            for process in [process for process in running if process.poll() is not None]:
                running.remove(process)
                failed |= process.returncode != 0
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 128 + stopped_by[0] if stopped_by else int(failed)


def report(out: Path) -> int:
    return subprocess.run([sys.executable, str(HERE / "report.py"), str(out)]).returncode


def say(message: str) -> None:
    print(f"run_all.sh: {message}", file=sys.stderr)


def submit(grid: Grid, directory: Path, count: int) -> int:
    """One Slurm job array, one task with 1 CPU per run, at most --jobs at a time; then the report, made here after
    the array with --wait, or else by a job that starts when every task has ended."""
    out, task_script = grid.out, shlex.quote(str(directory / "task.sh"))
    # --signal: SIGTERM SLURM_SIGNAL_LEAD seconds before the time limit, to the batch shell, which task.sh makes the
    # run itself.
    array = subprocess.run(
        ["sbatch", "--parsable", "--job-name=ppo-clip-grid", f"--array=0-{count - 1}%{grid.jobs}", "--cpus-per-task=1",
         "--ntasks=1", f"--signal=B:TERM@{SLURM_SIGNAL_LEAD}", f"--output={out}/logs/slurm-%A_%a.out", *grid.sbatch,
         *(["--wait"] if grid.wait else []), f"--wrap=exec bash {task_script} $SLURM_ARRAY_TASK_ID"],
        stdout=subprocess.PIPE, text=True)
    if array.returncode:
        say(f"the array ended with failed tasks (or sbatch failed); see {out}/logs/")
        report(out)
        return 1
    array_job = array.stdout.strip().split(";")[0]  # --parsable: JOB or JOB;CLUSTER
    if grid.wait:
        say(f"Slurm array {array_job} finished")
        return report(out)
    report_job = subprocess.run(
        ["sbatch", "--parsable", "--job-name=ppo-clip-report", f"--dependency=afterany:{array_job}", "--ntasks=1",
         "--cpus-per-task=1", f"--output={out}/logs/slurm-report-%j.out", *grid.sbatch,
         f"--wrap={shlex.join([sys.executable, str(HERE / 'report.py'), str(out)])}"],
        stdout=subprocess.PIPE, text=True)
    if report_job.returncode:
        return report_job.returncode
    say(f"submitted Slurm array {array_job} ({count} runs) and report job {report_job.stdout.strip().split(';')[0]}, "
        f"which starts when every task has ended; the report goes to {out}/report")
    return 0


def make(grid: Grid) -> int:
    """The runs that are not finished: printed (--dry-run), or made here or on Slurm; then report.py. Exit codes: 0,
    1 some runs failed, 2 a run directory in the way (one line each), 128 + N stopped by signal N."""
    every_run = grid_runs(grid)
    found = [status(run.run_dir) for run in every_run]
    problems = [text for text in map(problem, every_run, found) if text]
    if problems:
        print("".join(f"run_all.sh: error: {text}\n" for text in problems), end="", file=sys.stderr)
        return 2
    pending = [run for run, run_status in zip(every_run, found, strict=True) if run_status != "finished"]
    skipped = len(every_run) - len(pending)
    tasks = pack(grid, pending, {run.run_dir: run_status for run, run_status in zip(every_run, found, strict=True)})
    processes = f" in {len(tasks)} processes" if len(tasks) < len(pending) else ""
    if grid.dry_run:
        for task in tasks:
            print(shlex.join(task.command + start_flags(task.run_dirs)))
        say(f"{len(pending)} runs to make{processes}, {skipped} finished runs skipped (dry run: nothing started)")
        return 0
    say(f"{len(pending)} runs to make{processes}, {skipped} finished runs skipped; out: {grid.out}")
    if not pending:
        return report(grid.out)
    directory = write_task_list(grid.out, tasks)
    if grid.launcher == "slurm":
        return submit(grid, directory, len(tasks))
    code = run_here(directory, len(tasks), grid.jobs)
    if code > 1:
        say("stopped: the runs that were running saved a checkpoint; rerun the same command to continue")
        return code
    if code:
        say(f"some runs failed; see {grid.out}/logs/. Rerun the same command to retry them.")
    return report(grid.out) or code


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "task" and argv[2].isdigit():
        task(Path(argv[1]), int(argv[2]))
    if argv[:1] != ["run"]:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    try:
        given = parse(argv[1:])
        if given["help"]:
            print(usage())
            return 0
        return make(check(given))
    except UsageError as error:
        print(f"run_all.sh: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
