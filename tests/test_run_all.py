"""run_all.sh: the grid, its filters, skipping finished runs, resuming interrupted ones, and Slurm."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

import schedules
import tasks
from conftest import ROOT, checkpoint_step, episode_rows, finish, wait_until

pytestmark = pytest.mark.slow  # trains, starts processes or runs the grid

ENVS, SCHEDULES = tasks.study_tasks(), list(schedules.SCHEDULES)  # the one list of each


def run_all(*args, timeout=600):
    return subprocess.run(["bash", str(ROOT / "run_all.sh"), "--python", sys.executable, *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def dry_run(out, *args):
    result = run_all("--dry-run", "--out", out, *args)
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()


def flag(command, name):
    words = command.split()
    return words[words.index(name) + 1] if name in words else None


def test_full_grid_is_225_distinct_commands(tmp_path):
    commands = dry_run(tmp_path / "grid")
    assert len(commands) == 225 == len(set(commands))
    assert all(f"{sys.executable} {ROOT / 'ppo_clip.py'} " in command for command in commands)
    grid = {(flag(c, "--env-id"), flag(c, "--clip-schedule"), flag(c, "--seed")) for c in commands}
    assert grid == {(e, s, str(n)) for e in ENVS for s in SCHEDULES for n in range(1, 6)}
    assert all(flag(c, "--run-dir") == str(tmp_path / "grid" / f"{flag(c, '--env-id')}__{flag(c, '--clip-schedule')}"
                                            f"__{flag(c, '--seed')}") for c in commands)
    assert all(flag(c, "--total-timesteps") is None for c in commands)  # the study's budgets, from envs.py
    assert not (tmp_path / "grid").exists()  # a dry run writes nothing


def test_filters(tmp_path):
    commands = dry_run(tmp_path, "--envs", "Acrobot-v1,HopperBulletEnv-v0", "--schedules", "zshape", "--seeds", "3,7")
    assert sorted((flag(c, "--env-id"), flag(c, "--clip-schedule"), flag(c, "--seed")) for c in commands) == [
        ("Acrobot-v1", "zshape", "3"), ("Acrobot-v1", "zshape", "7"),
        ("HopperBulletEnv-v0", "zshape", "3"), ("HopperBulletEnv-v0", "zshape", "7")]
    assert len(dry_run(tmp_path, "--envs", "CarRacing-v3")) == 25
    assert len(dry_run(tmp_path, "--schedules", "movavg,linear")) == 90
    assert len(dry_run(tmp_path, "--seeds", "1")) == 45


def test_timesteps_scale(tmp_path):
    commands = dry_run(tmp_path, "--timesteps-scale", "0.01", "--seeds", "1", "--schedules", "constant")
    budgets = {flag(c, "--env-id"): int(flag(c, "--total-timesteps")) for c in commands}
    assert budgets["CartPole-v1"] == 1000 and budgets["HopperBulletEnv-v0"] == 10_000
    assert budgets["Walker2DBulletEnv-v0"] == 20_000 and budgets["Acrobot-v1"] == 2000


def test_compile_reaches_every_run(tmp_path):
    plain = dry_run(tmp_path, "--envs", "Pendulum-v1", "--seeds", "1,2")
    compiled = dry_run(tmp_path, "--envs", "Pendulum-v1", "--seeds", "1,2", "--compile")
    assert len(compiled) == 10 and all(c.split().count("--compile") == 1 for c in compiled)
    assert [c.replace(" --compile", "") for c in compiled] == plain and not any("--compile" in c for c in plain)


def test_no_truncation_bootstrap_runs_go_to_their_own_directories(tmp_path):
    plain = dry_run(tmp_path, "--envs", "CartPole-v1,Acrobot-v1", "--seeds", "1,2")
    study = dry_run(tmp_path, "--envs", "CartPole-v1,Acrobot-v1", "--seeds", "1,2", "--no-truncation-bootstrap")
    assert len(study) == 20 and all(c.split().count("--no-truncation-bootstrap") == 1 for c in study)
    assert [flag(c, "--run-dir") for c in study] == [flag(c, "--run-dir") + "__no-truncation-bootstrap" for c in plain]


def test_a_run_that_was_not_evaluated_is_evaluated(tmp_path):
    out = tmp_path / "grid"
    grid = ["--out", out, "--envs", "CartPole-v1", "--schedules", "constant", "--seeds", "1",
            "--timesteps-scale", "0.02"]
    assert run_all(*grid).returncode == 0
    run_dir = out / "CartPole-v1__constant__1"
    checkpoint = (run_dir / "checkpoint.pt").read_bytes()
    (run_dir / "eval.json").unlink()  # as if the evaluation had been interrupted
    [command] = dry_run(out, *grid[2:])
    assert command.endswith(" --resume")
    result = run_all(*grid)
    assert result.returncode == 0 and "1 runs to make" in result.stderr
    assert (run_dir / "eval.json").exists() and (run_dir / "checkpoint.pt").read_bytes() == checkpoint
    assert dry_run(out, *grid[2:]) == []


@pytest.mark.parametrize("args, words", [
    (["--schedules", "cosine"], ["--schedules", "cosine", "movavg"]),  # grid.py's checks (tests/test_grid.py has all)
    (["--python", "/no/such/python"], ["--python", "/no/such/python", "not found"]),  # run_all.sh's own
])
def test_bad_options_are_one_line_exit_2_and_write_nothing(args, words, tmp_path):
    result = subprocess.run(["bash", str(ROOT / "run_all.sh"), "--out", str(tmp_path / "out"), *args], cwd=ROOT,
                            capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("run_all.sh: error: ")
    assert all(word in result.stderr for word in words)
    assert not (tmp_path / "out").exists()


def test_finished_runs_are_skipped_and_interrupted_ones_resumed(tmp_path):
    out = tmp_path / "grid"
    grid = ["--out", out, "--envs", "CartPole-v1", "--schedules", "constant,linear", "--seeds", "1",
            "--timesteps-scale", "0.1", "--jobs", "2"]
    result = run_all(*grid)
    assert result.returncode == 0, result.stderr
    assert (out / "report" / "metric_II.md").exists()
    finished = (out / "CartPole-v1__constant__1" / "checkpoint.pt").read_bytes()

    # Interrupt the linear run half way, as Slurm's time limit would: SIGTERM to the task script that runs it, which
    # must reach the run so that it saves a checkpoint. Leave a third run that stopped before its first checkpoint.
    shutil.rmtree(out / "CartPole-v1__linear__1")
    [task_script] = (out / ".grid").glob("*/task.sh")
    run_dirs = (task_script.parent / "run_dirs.txt").read_text().splitlines()
    task_line = run_dirs.index(str(out / "CartPole-v1__linear__1"))
    process = subprocess.Popen(["bash", str(task_script), str(task_line)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    wait_until(lambda: episode_rows(out / "CartPole-v1__linear__1") >= 20, process)
    process.send_signal(signal.SIGTERM)
    assert finish(process)[0] == 130
    interrupted_at = checkpoint_step(out / "CartPole-v1__linear__1")
    started = out / "CartPole-v1__zshape__1"
    started.mkdir()
    (started / "config.json").write_text("{}")

    grid[5] = "constant,linear,zshape"
    commands = dry_run(out, *grid[2:])
    assert len(commands) == 2  # constant is finished: skipped
    assert [c for c in commands if "linear" in c][0].endswith(" --resume")
    assert [c for c in commands if "zshape" in c][0].endswith(" --overwrite")

    result = run_all(*grid)
    assert result.returncode == 0, result.stderr
    assert "2 runs to make, 1 finished runs skipped" in result.stderr
    assert (out / "CartPole-v1__constant__1" / "checkpoint.pt").read_bytes() == finished
    for schedule in ("linear", "zshape"):
        state = torch.load(out / f"CartPole-v1__{schedule}__1" / "checkpoint.pt", weights_only=True)
        assert state["finished"] and state["global_step"] >= 10_000
    log = (out / "logs" / "CartPole-v1__linear__1.log").read_text()
    assert "--resume" in log and interrupted_at < 10_000
    steps = [int(line.split(",")[0]) for line in
             (out / "CartPole-v1__linear__1" / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] > interrupted_at
    assert "missing or incomplete" not in result.stdout


def slurm_available():
    if shutil.which("sbatch") is None:
        return False
    return subprocess.run(["sinfo", "-h"], capture_output=True).returncode == 0


requires_slurm = pytest.mark.skipif(
    not slurm_available() and not os.environ.get("REQUIRE_SLURM"),
    reason="no Slurm cluster here (.ci/start-slurm.sh starts one; CI sets REQUIRE_SLURM=1)",
)


@requires_slurm
def test_slurm_array_with_wait(tmp_path):
    out = tmp_path / "slurm"
    result = run_all("--launcher", "slurm", "--wait", "--out", out, "--envs", "CartPole-v1", "--schedules",
                     "constant,linear", "--seeds", "1", "--timesteps-scale", "0.01", "--jobs", "2",
                     "--time", "00:10:00", "--sbatch-args", "--job-name=ppo-test")
    assert result.returncode == 0, result.stderr + result.stdout
    assert "Slurm array" in result.stderr
    for schedule in ("constant", "linear"):
        assert torch.load(out / f"CartPole-v1__{schedule}__1" / "checkpoint.pt", weights_only=True)["finished"]
    assert len(list((out / "logs").glob("slurm-*_*.out"))) == 2  # one array task per run
    assert (out / "report" / "report.md").read_text().count("| CartPole-v1 |") >= 2


@requires_slurm
def test_slurm_report_job_runs_after_the_array(tmp_path):
    out = tmp_path / "slurm"
    result = run_all("--launcher", "slurm", "--out", out, "--envs", "CartPole-v1", "--schedules", "zshape",
                     "--seeds", "1,2", "--timesteps-scale", "0.01")
    assert result.returncode == 0, result.stderr
    assert "report job" in result.stderr
    deadline = time.time() + 300
    while not (out / "report" / "report.md").exists():
        assert time.time() < deadline, "the report job did not run"
        time.sleep(1)
    for seed in (1, 2):
        assert torch.load(out / f"CartPole-v1__zshape__{seed}" / "checkpoint.pt", weights_only=True)["finished"]


def test_scaled_runs_do_not_pass_for_the_study(tmp_path):
    commands = subprocess.run(["bash", str(ROOT / "run_all.sh"), "--python", sys.executable, "--dry-run",
                               "--timesteps-scale", "0.5", "--envs", "CartPole-v1", "--seeds", "1"],
                              cwd=tmp_path, capture_output=True, text=True).stdout.splitlines()
    assert all(flag(c, "--run-dir").startswith(str(tmp_path / "runs" / "paper-scale0.5")) for c in commands)
    out = tmp_path / "grid"
    run_dir = out / "CartPole-v1__constant__1"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text('{"total_timesteps": 1000}')
    result = run_all("--dry-run", "--out", out, "--envs", "CartPole-v1", "--schedules", "constant", "--seeds", "1")
    assert result.returncode == 2 and "1000 timesteps" in result.stderr and "100000" in result.stderr


def test_runs_per_process_trains_populations_whose_members_are_runs(tmp_path):
    out = tmp_path / "grid"
    result = run_all("--out", out, "--envs", "CartPole-v1", "--schedules", "constant,zshape", "--seeds", "1,2",
                     "--timesteps-scale", "0.02", "--runs-per-process", "4", "--jobs", "1")
    assert result.returncode == 0, result.stderr
    assert "4 runs to make in 1 processes" in result.stderr
    for schedule, seed in ((s, seed) for s in ("constant", "zshape") for seed in (1, 2)):
        run_dir = out / f"CartPole-v1__{schedule}__{seed}"
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["finished"] and summary["sessions"][0]["population"] == 4
        assert (run_dir / "eval.json").exists()
    assert (out / "logs" / "population__CartPole-v1__constant__1__and_3.log").exists()
    assert (out / "report" / "report.md").exists()
    again = run_all("--out", out, "--envs", "CartPole-v1", "--schedules", "constant,zshape", "--seeds", "1,2",
                    "--timesteps-scale", "0.02", "--runs-per-process", "4", "--dry-run")
    assert "0 runs to make, 4 finished runs skipped" in again.stderr


@requires_slurm
def test_slurm_array_task_per_population(tmp_path):
    out = tmp_path / "slurm"
    result = run_all("--launcher", "slurm", "--wait", "--out", out, "--envs", "CartPole-v1", "--schedules",
                     "constant,linear", "--seeds", "1", "--timesteps-scale", "0.01", "--runs-per-process", "2",
                     "--time", "00:10:00")
    assert result.returncode == 0, result.stderr + result.stdout
    for schedule in ("constant", "linear"):
        assert json.loads((out / f"CartPole-v1__{schedule}__1" / "summary.json").read_text())["sessions"][0][
            "population"] == 2
    assert len(list((out / "logs").glob("slurm-*_*.out"))) == 1  # one array task for the population
