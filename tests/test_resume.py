"""Interrupted runs: Ctrl-C and crashes leave a usable checkpoint, and --resume ends where an uninterrupted run ends."""

import json
import shutil
import signal

import pytest
import torch

import runs
from conftest import ROOT, assert_same_run, checkpoint_step, episode_rows, finish, scalars, start, wait_until

pytestmark = pytest.mark.slow  # trains, starts processes or runs the grid


def clip_range_steps(run_dir):
    return [event.step for event in scalars(run_dir, "charts/clip_range")]


def test_ctrl_c_then_resume_gives_the_same_weights(tmp_path):
    args = ["--env-id", "CartPole-v1", "--total-timesteps", "16384", "--clip-schedule", "movavg", "--seed", "5"]
    reference = start(*args, "--run-dir", tmp_path / "reference")
    interrupted = start(*args, "--run-dir", tmp_path / "interrupted")
    wait_until(lambda: episode_rows(tmp_path / "interrupted") >= 20, interrupted)
    interrupted.send_signal(signal.SIGINT)
    code, out, err = finish(interrupted)
    assert code == 130, err
    assert "--resume" in out and "Stopping after this iteration" in err
    state = torch.load(tmp_path / "interrupted" / "checkpoint.pt", weights_only=True)
    assert not state["finished"] and 0 < state["global_step"] < 16384

    code, _, err = finish(start("--resume", "--run-dir", tmp_path / "interrupted"))
    assert code == 0, err
    assert finish(reference)[0] == 0
    assert_same_run(tmp_path / "interrupted", tmp_path / "reference")
    assert clip_range_steps(tmp_path / "interrupted") == [256 * k for k in range(1, 65)]
    summary = json.loads((tmp_path / "interrupted" / "summary.json").read_text())
    assert summary["resumes"] == 1
    first, second = summary["sessions"]
    assert first["from_step"] == 0 and first["to_step"] == second["from_step"] == state["global_step"]
    assert second["to_step"] == 16384
    for session in (first, second):  # each session names the code and the CPU that made it (docs/runs.md)
        assert session["commit"] == runs.git("rev-parse", "HEAD") and isinstance(session["dirty"], bool)
        assert session["cpu"] and session["cpu_capability"]


def test_crash_then_resume_gives_the_same_weights(tmp_path):
    # Acrobot: normalisation statistics and per-env discounted returns are part of the state to restore.
    args = ["--env-id", "Acrobot-v1", "--num-envs", "4", "--num-steps", "64", "--total-timesteps", "12800",
            "--checkpoint-interval", "0", "--seed", "2"]
    reference = start(*args, "--run-dir", tmp_path / "reference")
    crashed = start(*args, "--run-dir", tmp_path / "crashed")
    wait_until(lambda: checkpoint_step(tmp_path / "crashed") >= 2560, crashed)
    crashed.send_signal(signal.SIGKILL)
    finish(crashed)
    assert checkpoint_step(tmp_path / "crashed") < 12800

    code, _, err = finish(start("--resume", "--run-dir", tmp_path / "crashed"))
    assert code == 0, err
    assert finish(reference)[0] == 0
    assert_same_run(tmp_path / "crashed", tmp_path / "reference")
    assert clip_range_steps(tmp_path / "crashed") == [256 * k for k in range(1, 51)]


@pytest.mark.parametrize("env_id", ["LunarLanderContinuous-v3", "HopperBulletEnv-v0"])
def test_resume_of_box2d_and_pybullet_tasks_continues_with_new_episodes(env_id, tmp_path):
    # Box2D and PyBullet envs cannot be saved mid-episode: the resumed run (in a new process, which has no physics
    # server connection of the old one) starts new episodes and completes.
    run_dir = tmp_path / "run"
    args = ["--env-id", env_id, "--num-envs", "2", "--num-steps", "64", "--update-epochs", "1", "--minibatch-size",
            "64", "--total-timesteps", "12800", "--checkpoint-interval", "0", "--run-dir", run_dir]
    process = start(*args)
    wait_until(lambda: checkpoint_step(run_dir) >= 1280, process)
    process.send_signal(signal.SIGTERM)
    code, _, err = finish(process)
    assert code == 130, err
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["env_state"] is None and not state["finished"]

    code, out, err = finish(start("--resume", "--run-dir", run_dir))
    assert code == 0, err
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["global_step"] == 12800
    steps = [int(line.split(",")[0]) for line in (run_dir / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps
    assert clip_range_steps(run_dir) == [128 * k for k in range(1, 101)]


# Runs stopped mid-run by aa15264's code (tests/fixtures/aa15264/README.md), made on this CPU with these kernels.
OLD_CHECKPOINTS = ROOT / "tests" / "fixtures" / "aa15264"
OLD_MACHINE = {"cpu": "AMD EPYC", "cpu_capability": "AVX2"}


@pytest.mark.parametrize("name, flags", [
    ("CartPole-v1__movavg__5", ["--env-id", "CartPole-v1", "--total-timesteps", "16384", "--clip-schedule", "movavg",
                                "--seed", "5"]),
    ("Hopper-v5__zshape__2", ["--env-id", "Hopper-v5", "--time-feature", "--total-timesteps", "4096", "--num-steps",
                              "256", "--minibatch-size", "64", "--net-arch", "32,32", "--clip-schedule", "zshape",
                              "--seed", "2"]),
])
def test_a_checkpoint_written_at_aa15264_resumes_to_the_uninterrupted_run(name, flags, tmp_path):
    run_dir = tmp_path / name
    shutil.copytree(OLD_CHECKPOINTS / name, run_dir)
    saved = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert not saved["finished"] and saved["env_state"] is not None and 0 < saved["global_step"] < 4096 * 4
    kept = [line for line in (run_dir / "episodes.csv").read_text().splitlines()[1:]
            if int(line.split(",")[0]) <= saved["global_step"]]

    code, _, err = finish(start("--resume", "--run-dir", run_dir))
    assert code == 0, err
    code, _, err = finish(start(*flags, "--run-dir", tmp_path / "reference"))
    assert code == 0, err
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert resumed["finished"] and resumed["config"] == saved["config"]
    assert (run_dir / "episodes.csv").read_text().splitlines()[1:len(kept) + 1] == kept  # the saved part, as it was
    old, new = json.loads((run_dir / "summary.json").read_text())["sessions"]
    assert "commit" not in old and new["from_step"] == saved["global_step"]
    if {key: value for key, value in runs.processor().items() if key in OLD_MACHINE} == OLD_MACHINE:
        assert_same_run(run_dir, tmp_path / "reference")  # on the CPU that made it: the uninterrupted run, exactly
