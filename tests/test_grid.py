"""grid.py, behind run_all.sh, without training: the runs of a grid, which are finished, how each one starts (decided
when it starts), the directories in the way, the task list, and local runs (at most --jobs at a time, their logs, the
signals they get). tests/test_run_all.py runs run_all.sh itself, with ppo_clip.py and Slurm."""

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import pytest
import torch

import configuration
import envs
import grid
import ppo_clip
import runs
import schedules
import tasks
from conftest import ROOT, finish, wait_until


def checked(out, *argv):
    return grid.check(grid.parse(["--out", str(out), *map(str, argv)]))


def checkpoint(run_dir, finished):
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps({"total_timesteps": 100_000}))
    torch.save({"format": runs.CHECKPOINT_FORMAT, "finished": finished}, run_dir / "checkpoint.pt")


def test_scale_and_variant(tmp_path):
    [run] = grid.grid_runs(checked(tmp_path, "--envs", "Acrobot-v1", "--schedules", "movavg", "--seeds", "3",
                                   "--timesteps-scale", "1e-3", "--no-truncation-bootstrap", "--compile"))
    assert run.run_dir == tmp_path / ("Acrobot-v1__movavg__3" + runs.NO_BOOTSTRAP_SUFFIX)
    assert run.budget == 200
    assert run.command[-4:] == ["--total-timesteps", "200", "--compile", "--no-truncation-bootstrap"]
    assert run.command[:2] == [sys.executable, str(ROOT / "ppo_clip.py")]


def test_each_run_is_skipped_resumed_restarted_or_started(tmp_path, capsys):
    out = tmp_path / "grid"
    evaluated, unevaluated, interrupted, started = (out / f"CartPole-v1__constant__{seed}" for seed in (1, 2, 3, 4))
    checkpoint(evaluated, finished=True)
    (evaluated / "eval.json").write_text("{}")
    checkpoint(unevaluated, finished=True)
    checkpoint(interrupted, finished=False)
    started.mkdir()
    (started / "episodes.csv").write_text("global_step,return,length\n")  # stopped before its first checkpoint
    assert grid.make(checked(out, "--envs", "CartPole-v1", "--schedules", "constant", "--dry-run")) == 0
    printed, messages = capsys.readouterr()
    flags = {line.split()[line.split().index("--seed") + 1]: line.split()[-1] for line in printed.splitlines()}
    assert flags == {"2": "--resume", "3": "--resume", "4": "--overwrite", "5": str(out / "CartPole-v1__constant__5")}
    assert messages == "run_all.sh: 4 runs to make, 1 finished runs skipped (dry run: nothing started)\n"
    assert sorted(path.name for path in out.iterdir()) == sorted(path.name for path in (evaluated, unevaluated,
                                                                                           interrupted, started))


def test_a_finished_run_kept_without_checkpoint_or_evaluation_is_not_started_over(tmp_path, capsys):
    kept = tmp_path / "CartPole-v1__constant__1"  # as results/ keeps a run, here without its eval.json
    kept.mkdir()
    (kept / "config.json").write_text(json.dumps({"total_timesteps": 100_000}))
    (kept / "summary.json").write_text(json.dumps({"finished": True}))
    assert grid.status(kept) == "finished"
    assert grid.make(checked(tmp_path, "--envs", "CartPole-v1", "--schedules", "constant", "--seeds", "1",
                             "--dry-run")) == 0
    assert capsys.readouterr().err == "run_all.sh: 0 runs to make, 1 finished runs skipped (dry run: nothing started)\n"


def test_directories_in_the_way_stop_the_grid_before_it_starts(tmp_path, capsys):
    damaged, other_budget = tmp_path / "Pendulum-v1__zshape__1", tmp_path / "Pendulum-v1__zshape__2"
    damaged.mkdir()
    (damaged / "checkpoint.pt").write_bytes(b"not a checkpoint")
    checkpoint(other_budget, finished=False)  # 100,000 steps, not Pendulum's budget
    assert grid.make(checked(tmp_path, "--envs", "Pendulum-v1", "--schedules", "zshape", "--dry-run")) == 2
    printed, messages = capsys.readouterr()
    assert printed == "" and messages.splitlines() == [
        f"run_all.sh: error: {damaged}: its checkpoint is unreadable; move the directory away to start the run over",
        f"run_all.sh: error: {other_budget}: holds a run of 100000 timesteps, this grid asks for "
        f"{tasks.STUDY_SETTINGS['Pendulum-v1']['total_timesteps']}; use another --out"]


@pytest.mark.parametrize("argv, message", [
    (["--envs", "CartPole-v1,Pong-v5"], "--envs: unknown task 'Pong-v5'; allowed: " + ", ".join(
        tasks.study_tasks(extensions=True))),
    (["--schedules", "cosine"], "--schedules: unknown strategy 'cosine'; allowed: " + ", ".join(schedules.SCHEDULES)),
    (["--seeds", "1,two"], "--seeds: 'two' is not a non-negative integer"),
    (["--jobs", "0"], "--jobs: '0' is not a positive integer"),
    (["--launcher", "pbs"], "--launcher: 'pbs'; allowed: local, slurm"),
    (["--timesteps-scale", "0"], "--timesteps-scale: '0' is not a number > 0"),
    (["--partition", "cpu"], "--partition, --time, --account, --sbatch-args and --wait need --launcher slurm"),
    (["--seeds", "1,2,1"], "--seeds: '1' is given twice"),
    (["--seeds", "1,01"], "--seeds: '01' is given twice"),  # one run directory, CartPole-v1__constant__1
    (["--envs", "CartPole-v1,Hopper-v5,CartPole-v1"], "--envs: 'CartPole-v1' is given twice"),
    (["--schedules", ""], "--schedules is empty; allowed: " + ", ".join(schedules.SCHEDULES)),
    (["--timesteps-scale", "1e"], "--timesteps-scale: '1e' is not a number > 0"),
    (["--timesteps-scale", "-1"], "--timesteps-scale: '-1' is not a number > 0"),  # a value, not an option
    (["--frobnicate"], "unknown option '--frobnicate' (see --help)"),
    (["--env"], "unknown option '--env' (see --help)"),  # no abbreviations
    (["--wait"], "--partition, --time, --account, --sbatch-args and --wait need --launcher slurm"),
    (["--out"], "--out needs a value"),
    (["--out=x"], "unknown option '--out=x' (see --help)"),
    (["--runs-per-process", "0"], "--runs-per-process: '0' is not a positive integer"),
    (["--settings", "zoo"], "--settings: 'zoo'; allowed: study, cleanrl"),
    (["--env-backend", "brax"], "--env-backend: 'brax'; allowed: gymnasium, envpool"),
])
def test_bad_options(argv, message):
    with pytest.raises(grid.UsageError) as error:
        grid.check(grid.parse(argv))
    assert str(error.value) == message


@pytest.mark.parametrize("strategy, key, value", [("zshape", "clip_end", 0.1), ("movavg", "clip_lower", 0.1),
                                                  ("linear", "clip_end", 0.2), ("exponential", "clip_alpha", 1.0)])
def test_a_task_whose_settings_hold_a_strategy_constant_stops_the_grid_before_it_starts(strategy, key, value, tmp_path,
                                                                                        monkeypatch, capsys):
    # Walker2d-v5's ε0 is 0.1: zshape's and movavg's old default of 0.1, as a task's setting, would hold them there.
    monkeypatch.setitem(tasks.STUDY_SETTINGS["Walker2d-v5"], key, value)
    out = tmp_path / "grid"
    argv = ["run", "--out", str(out), "--envs", "CartPole-v1,Walker2d-v5", "--schedules", f"constant,{strategy}"]
    assert grid.main([*argv, "--dry-run"]) == 2  # checked with the options, before any run directory is looked at
    printed, message = capsys.readouterr()
    assert printed == "" and not out.exists() and len(message.splitlines()) == 1
    assert message.startswith(f"run_all.sh: error: --envs Walker2d-v5 with --schedules {strategy}: ppo_clip.py would "
                              f"refuse its runs, with the task's settings: --clip-schedule {strategy} with "
                              f"{tasks.flag(key)} {value:g} ")
    assert "would be constant" in message


def test_every_task_and_strategy_of_the_grid_is_a_run_that_ppo_clip_makes(tmp_path):
    # The MuJoCo tasks at ε0 = 0.1 included: zshape's and movavg's floors default to min(0.1, ε0/2).
    every_task = tasks.study_tasks(extensions=True)
    made = grid.grid_runs(checked(tmp_path, "--envs", ",".join(every_task), "--seeds", "1"))
    assert len(made) == len(every_task) * len(schedules.SCHEDULES)


def test_help_gives_every_option_with_its_default():
    text = " ".join(grid.usage().split())  # wrapped to the terminal
    assert text.startswith("usage: bash run_all.sh")
    for flag in grid.option_parser().flags:
        assert flag in text, flag
    assert "(default: 1,2,3,4,5)" in text and f"(default: {grid.DEFAULT_OUT};" in text
    assert grid.parse([])["seeds"] == "1,2,3,4,5" and grid.parse([])["out"] is None


def test_slurm_options_go_to_sbatch(tmp_path):
    options = checked(tmp_path, "--launcher", "slurm", "--dry-run", "--partition", "cpu", "--sbatch-args",
                      " --qos=low  --mem-per-cpu=4G", "--time", "1:00:00", "--jobs", "7")
    assert options.sbatch == ["--partition=cpu", "--qos=low", "--mem-per-cpu=4G", "--time=1:00:00"]
    leading_dash = checked(tmp_path, "--launcher", "slurm", "--dry-run", "--sbatch-args", "--qos=low")
    assert leading_dash.sbatch == ["--qos=low"]  # the value of --sbatch-args, though it looks like an option
    assert options.jobs == 7 and options.launcher == "slurm"


def test_a_run_starts_as_its_directory_stands_when_it_starts(tmp_path):
    run_dir = tmp_path / "CartPole-v1__linear__1"
    [run] = grid.grid_runs(checked(tmp_path, "--envs", "CartPole-v1", "--schedules", "linear", "--seeds", "1"))
    directory = grid.write_task_list(tmp_path, [grid.Task([run.run_dir], run.command)])
    assert directory.parent == tmp_path / ".grid" and (tmp_path / "logs").is_dir()
    assert grid.task_command(directory, 0) == (run.command, tmp_path / "logs" / "CartPole-v1__linear__1.log")
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    assert grid.task_command(directory, 0)[0] == [*run.command, "--overwrite"]
    checkpoint(run_dir, finished=False)
    assert grid.task_command(directory, 0)[0] == [*run.command, "--resume"]


# A stand-in for ppo_clip.py: marks its start, records each SIGINT or SIGTERM, and exits 130 half a second after the
# first (long enough for a second one to arrive); without a signal, exits with its second argument after a moment.
STAND_IN = """
import os, pathlib, signal, sys, time
run_dir = pathlib.Path(sys.argv[1])
run_dir.mkdir()
signals = []
for signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(signum, lambda signum, frame: signals.append(signum))
print("started", os.getpid(), flush=True)
deadline = time.time() + float(sys.argv[3])
while time.time() < deadline and not signals:
    time.sleep(0.01)
if signals:
    time.sleep(0.5)
    (run_dir / "signals").write_text(" ".join(map(str, signals)))
    sys.exit(130)
sys.exit(int(sys.argv[2]))
"""


def task_list(out, *stand_ins):
    """A task list of stand-ins for runs: (name, exit code, seconds) each."""
    (out / "stand_in.py").write_text(STAND_IN)
    return grid.write_task_list(out, [
        grid.Task([out / name], [sys.executable, str(out / "stand_in.py"), str(out / name), str(code), str(seconds)])
        for name, code, seconds in stand_ins])


def run_here(directory, count, jobs):
    """grid.run_here in its own process and process group, as run_all.sh runs it from a terminal."""
    return subprocess.Popen([sys.executable, "-c", "import sys; from pathlib import Path; import grid; "
                             f"sys.exit(grid.run_here(Path({str(directory)!r}), {count}, {jobs}))"],
                            cwd=ROOT, process_group=0, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def started(log):
    return log.exists() and "started" in log.read_text()


def test_local_runs_go_jobs_at_a_time_and_log_each_start(tmp_path):
    directory = task_list(tmp_path, ("a", 0, 0.3), ("b", 3, 0.3), ("c", 0, 0.3))
    process = run_here(directory, 3, 2)
    assert process.wait(timeout=120) == 1  # b failed
    for name, code in zip("abc", "030", strict=True):
        when, command, output = re.fullmatch(r"(\S+) (.*)\n(started \d+)\n", (tmp_path / "logs" / f"{name}.log")
                                             .read_text()).groups()
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", when)
        assert command == shlex.join([sys.executable, str(tmp_path / "stand_in.py"), str(tmp_path / name), code, "0.3"])
    starts = {name: os.stat(tmp_path / name).st_mtime for name in "abc"}
    assert starts["c"] >= min(starts["a"], starts["b"]) + 0.3  # c waited for a slot


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_reaches_each_run_once_and_starts_no_more(tmp_path, signum):
    directory = task_list(tmp_path, ("a", 0, 60), ("b", 0, 60), ("c", 0, 60))
    process = run_here(directory, 3, 2)
    wait_until(lambda: started(tmp_path / "logs" / "a.log") and started(tmp_path / "logs" / "b.log"), process)
    start = time.time()
    os.killpg(process.pid, signum)  # as a terminal's Ctrl-C does: to the foreground process group
    assert process.wait(timeout=60) == 128 + signum and time.time() - start < 30
    assert [(tmp_path / name / "signals").read_text() for name in "ab"] == [str(int(signum))] * 2
    assert not (tmp_path / "c").exists() and not (tmp_path / "logs" / "c.log").exists()


def test_a_slurm_task_becomes_the_run(tmp_path):
    """task.sh N execs grid.py, which execs run N: Slurm's SIGTERM to the batch shell reaches the run itself."""
    directory = task_list(tmp_path, ("a", 0, 1), ("b", 4, 0))
    process = subprocess.Popen(["bash", str(directory / "task.sh"), "1"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    assert finish(process)[0] == 4
    assert (tmp_path / "logs" / "b.log").read_text().splitlines()[1:] == [f"started {process.pid}"]
    assert not (tmp_path / "a").exists()


def test_runs_per_process_packs_only_runs_without_a_checkpoint(tmp_path, capsys):
    out = tmp_path / "grid"
    finished, interrupted, started = (out / f"CartPole-v1__constant__{seed}" for seed in (1, 2, 3))
    checkpoint(finished, finished=True)
    (finished / "eval.json").write_text("{}")
    checkpoint(interrupted, finished=False)
    started.mkdir()
    (started / "episodes.csv").write_text("global_step,return,length\n")
    assert grid.make(checked(out, "--envs", "CartPole-v1,CarRacing-v3", "--schedules", "constant,zshape",
                             "--seeds", "1,2,3,4", "--runs-per-process", "3", "--compile", "--dry-run")) == 0
    printed, messages = capsys.readouterr()
    lines = [shlex.split(line) for line in printed.splitlines()]
    singles = [words for words in lines if words[1].endswith("ppo_clip.py")]
    populations = [words for words in lines if words[1].endswith("population.py")]
    assert [words[words.index("--env-id") + 1:][:1] + words[-1:] for words in singles if "CartPole-v1" in words] == [
        ["CartPole-v1", "--resume"]]  # the interrupted run, alone
    assert sum("CarRacing-v3" in words for words in singles) == 8  # pixels: one process per run
    assert all("--compile" in words for words in singles + populations)
    members = [words[words.index("--members") + 1] for words in populations]
    # the run stopped before its first checkpoint is packed as the runs that have not started are; even sizes, ≤ 3
    assert members == ["constant:3,constant:4,zshape:1", "zshape:2,zshape:3,zshape:4"]
    assert [words[-1] for words in populations] == ["--overwrite", "--compile"]  # its files go
    assert all(words[words.index("--out") + 1] == str(out) for words in populations)
    assert messages == "run_all.sh: 15 runs to make in 11 processes, 1 finished runs skipped (dry run: nothing " \
                       "started)\n"


def population_checkpoint(run_dir, step, members):
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"total_timesteps": 100_000}))
    torch.save({"format": runs.CHECKPOINT_FORMAT, "finished": False, "global_step": step,
                "sessions": [{"population": len(members), "population_members": members}]}, run_dir / "checkpoint.pt")


@pytest.mark.parametrize("steps, resumed", [((2048, 2048), "population"), ((2048, 4096), "alone")])
def test_an_interrupted_population_resumes_as_one_where_its_members_are_at_one_step(steps, resumed, tmp_path,
                                                                                       capsys):
    out, names = tmp_path / "grid", ["CartPole-v1__zshape__1", "CartPole-v1__zshape__2"]
    for name, step in zip(names, steps, strict=True):
        population_checkpoint(out / name, step, names)
    assert grid.make(checked(out, "--envs", "CartPole-v1", "--schedules", "zshape", "--seeds", "1,2",
                             "--runs-per-process", "4", "--dry-run")) == 0
    lines = [shlex.split(line) for line in capsys.readouterr().out.splitlines()]
    assert all(words[-1] == "--resume" for words in lines)
    if resumed == "population":
        assert len(lines) == 1 and lines[0][lines[0].index("--members") + 1] == "zshape:1,zshape:2"
    else:
        assert len(lines) == 2 and all(words[1].endswith("ppo_clip.py") for words in lines)


def test_a_population_task_starts_as_its_members_stand(tmp_path):
    out = tmp_path / "grid"
    members = [out / "CartPole-v1__constant__1", out / "CartPole-v1__constant__2"]
    directory = grid.write_task_list(out, [grid.Task(members, ["python", "population.py"])])
    assert grid.task_command(directory, 0) == (["python", "population.py"],
                                               out / "logs" / "population__CartPole-v1__constant__1__and_1.log")
    members[0].mkdir()
    (members[0] / "episodes.csv").write_text("global_step,return,length\n")  # stopped before the first checkpoint
    assert grid.task_command(directory, 0)[0][-1] == "--overwrite"
    for member in members:
        member.mkdir(exist_ok=True)
        torch.save({"format": runs.CHECKPOINT_FORMAT, "finished": False}, member / "checkpoint.pt")
    assert grid.task_command(directory, 0)[0][-1] == "--resume"


def test_named_settings_and_the_env_backend_are_variants_of_the_grid(tmp_path):
    made = grid.grid_runs(checked(tmp_path, "--envs", "Hopper-v5", "--schedules", "constant", "--seeds", "1",
                                  "--settings", "cleanrl", "--env-backend", "envpool"))
    assert [run.run_dir.name for run in made] == [f"Hopper-v5__constant__1{runs.ENVPOOL_SUFFIX}__cleanrl"]
    assert made[0].command[-4:] == ["--env-backend", "envpool", "--settings", "cleanrl"]
    assert made[0].budget == tasks.NAMED_SETTINGS["cleanrl"]["Hopper-v5"]["total_timesteps"]
    with pytest.raises(grid.UsageError, match="--settings cleanrl has settings for Hopper-v5"):
        checked(tmp_path, "--envs", "CartPole-v1", "--settings", "cleanrl")


def test_slurm_warns_each_run_in_time_to_finish_an_iteration_and_write_its_checkpoint(tmp_path, monkeypatch):
    """sbatch is asked for SIGTERM ahead of the time limit by a lead that covers the longest iteration of the committed
    breakdowns (CarRacing-v3's), on a machine 3.5× slower than the one measured (machines of one kind differ by that
    much), and the writing of that task's checkpoint, timed here and given the same margin."""
    commands = []

    def sbatch(command, **kwargs):
        commands.append(command)
        return subprocess.CompletedProcess(command, 0, stdout="123\n")

    monkeypatch.setattr(grid.subprocess, "run", sbatch)
    stand_in = tmp_path / "bin" / "sbatch"  # for check(), which looks for sbatch; submit's calls go to the recorder
    stand_in.parent.mkdir()
    stand_in.write_text("#!/bin/sh\nexit 1\n")
    stand_in.chmod(0o755)
    monkeypatch.setenv("PATH", f"{stand_in.parent}{os.pathsep}{os.environ['PATH']}")
    options = checked(tmp_path / "out", "--launcher", "slurm", "--envs", "CarRacing-v3", "--schedules", "constant",
                      "--seeds", "1")
    assert grid.submit(options, tmp_path, 1) == 0
    signals = [flag for flag in commands[0] if flag.startswith("--signal")]
    assert len(signals) == 1, commands[0]
    match = re.fullmatch(r"--signal=B:TERM@(\d+)", signals[0])
    assert match, signals[0]  # B: to the batch shell, which task.sh makes the run; TERM: the run saves a checkpoint

    iterations = {}
    for path in (ROOT / "benchmarks" / "measurements" / "breakdown").glob("*.json"):
        measured = json.loads(path.read_text())
        iterations[measured["task"]] = measured["rollout"] + measured["gae"] + measured["update"]
    longest = max(iterations, key=iterations.get)
    assert longest == "CarRacing-v3" and iterations[longest] > 30

    args = configuration.resolve_flags(ppo_clip.Args, ["--env-id", longest])
    vec_env = envs.make_vec_env(args, 1, "sync")
    agent = ppo_clip.make_agent(args, vec_env.single_observation_space, vec_env.single_action_space, "cpu")
    vec_env.close()
    optimizer = ppo_clip.make_optimizer(agent, args)
    for parameter in agent.parameters():  # Adam's state at full size, as a checkpoint of a run under way holds it
        parameter.grad = torch.zeros_like(parameter)
    optimizer.step()
    start = time.perf_counter()
    runs.save_checkpoint({"model": agent.state_dict(), "optimizer": optimizer.state_dict()}, tmp_path / "c.pt")
    checkpoint_seconds = time.perf_counter() - start
    assert int(match[1]) >= 3.5 * (iterations[longest] + checkpoint_seconds)
