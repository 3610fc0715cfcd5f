"""The MuJoCo tasks that extend the study: the RL Zoo's settings, a run and its files, exact resume, a missing mujoco
package, and videos rendered off-screen."""

import json
import os
import signal
import subprocess
import sys

import imageio_ffmpeg
import pytest
import torch

import configuration
import ppo_clip
import runs
import schedules
import tasks
from conftest import ROOT, assert_same_run, checkpoint_step, finish, read_episodes, resolve, start, wait_until

MUJOCO = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"]
# Each value as DLR-RM/rl-baselines3-zoo's hyperparams/ppo.yml writes it for the v4 task, keys renamed to Args'.
ZOO_NETWORK = dict(net_arch=[256, 256], activation="relu", log_std_init=-2.0, ortho_init=False)
SB3_NETWORK = dict(net_arch=[64, 64], activation="tanh", log_std_init=0.0, ortho_init=True)
ZOO = {
    "Hopper-v5": dict(minibatch_size=32, gamma=0.999, learning_rate=9.80828e-05, ent_coef=0.00229519, clip_init=0.2,
                      update_epochs=5, gae_lambda=0.99, max_grad_norm=0.7, vf_coef=0.835671, **ZOO_NETWORK),
    "Walker2d-v5": dict(minibatch_size=32, gamma=0.99, learning_rate=5.05041e-05, ent_coef=0.000585045, clip_init=0.1,
                        update_epochs=20, gae_lambda=0.95, max_grad_norm=1.0, vf_coef=0.871923, **SB3_NETWORK),
    "HalfCheetah-v5": dict(minibatch_size=64, gamma=0.98, learning_rate=2.0633e-05, ent_coef=0.000401762,
                           clip_init=0.1, update_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096,
                           **ZOO_NETWORK),
}


@pytest.mark.parametrize("env_id", MUJOCO)
def test_each_task_resolves_to_the_zoo_settings(env_id):
    config = resolve("--env-id", env_id)
    expected = {"env_id": env_id, "total_timesteps": 1_000_000, "num_envs": 1, "num_steps": 512, "normalize": True,
                "lr_schedule": "constant", "use_sde": False, "time_feature": False, "pixels": False, **ZOO[env_id]}
    assert {key: config[key] for key in expected} == expected


def test_the_group_extends_the_study_without_joining_its_grid():
    assert tasks.TASK_GROUPS["mujoco"] == tuple(MUJOCO)
    assert len(tasks.study_tasks()) == 9 and not set(MUJOCO) & set(tasks.study_tasks())
    assert tasks.study_tasks(extensions=True) == tasks.study_tasks() + MUJOCO
    epilog = configuration.build_parser(ppo_clip.Args).epilog
    assert "  mujoco (extends the study" in epilog
    [hopper] = [line.split() for line in epilog.splitlines() if line.startswith("    Hopper-v5 ")]
    assert hopper == ["Hopper-v5", "1e+06", "1", "512", "32", "5", "0.999", "0.99", "9.80828e-05", "constant", "0.2"]


@pytest.mark.slow
def test_run_all_runs_them_when_named(tmp_path):
    # (its default grid is the study's nine tasks: test_run_all.py)
    result = subprocess.run(["bash", str(ROOT / "run_all.sh"), "--python", sys.executable, "--dry-run", "--out",
                             str(tmp_path), "--envs", ",".join(MUJOCO), "--seeds", "1"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    commands = [command.split() for command in result.stdout.splitlines()]
    grid = {(words[words.index("--env-id") + 1], words[words.index("--clip-schedule") + 1]) for words in commands}
    assert len(commands) == 15 and grid == {(env_id, name) for env_id in MUJOCO for name in schedules.SCHEDULES}
    assert not any("--total-timesteps" in words for words in commands)  # their budget, 1e6, from envs.py


@pytest.mark.slow
@pytest.mark.parametrize("env_id", MUJOCO)
def test_a_short_run_trains_and_writes_its_files(env_id, tmp_path, cli):
    run_dir = tmp_path / "run"
    code, out, err = cli("--env-id", env_id, "--total-timesteps", 512, "--eval-episodes", 1, "--max-episode-steps", 50,
                         "--run-dir", run_dir)
    assert code == 0, err
    assert "evaluation of" in out
    assert {"checkpoint.pt", "config.json", "episodes.csv", "updates.csv", "summary.json", "eval.json"} <= {
        path.name for path in run_dir.iterdir()}
    config = json.loads((run_dir / "config.json").read_text())
    assert config["versions"]["mujoco"] == "3.17.0" and config["update_epochs"] == ZOO[env_id]["update_epochs"]
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["global_step"] == 512
    assert state["normalization"] is not None and state["env_state"] is not None  # saved mid-episode
    assert read_episodes(run_dir)  # 50-step episodes end within the 512 steps
    assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 1


@pytest.mark.slow
def test_resume_continues_the_episodes_exactly(tmp_path, cli):
    # MuJoCo's integration state is saved with the envs: the resumed run ends with the weights, normalisation
    # statistics and episodes.csv of a run that was never interrupted.
    args = ["--env-id", "Hopper-v5", "--num-steps", 64, "--minibatch-size", 64, "--update-epochs", 2,
            "--total-timesteps", 3200, "--checkpoint-interval", 0, "--seed", 4]
    interrupted = start(*args, "--run-dir", tmp_path / "interrupted")
    wait_until(lambda: checkpoint_step(tmp_path / "interrupted") >= 640, interrupted)
    interrupted.send_signal(signal.SIGTERM)
    code, _, err = finish(interrupted)
    assert code == 130, err
    state = torch.load(tmp_path / "interrupted" / "checkpoint.pt", weights_only=True)
    assert state["env_state"] is not None and not state["finished"] and state["global_step"] < 3200

    code, _, err = finish(start("--resume", "--run-dir", tmp_path / "interrupted"))
    assert code == 0, err
    code, _, err = cli(*args, "--eval-episodes", 0, "--run-dir", tmp_path / "reference")
    assert code == 0, err
    assert_same_run(tmp_path / "interrupted", tmp_path / "reference")


def test_a_missing_mujoco_package_is_one_line(tmp_path, cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # `import mujoco` raises ImportError, as when not installed
    code, out, err = cli("--env-id", "Hopper-v5", "--run-dir", tmp_path / "new")
    assert code == 2 and not (tmp_path / "new").exists()
    assert err.startswith("ppo_clip.py: error: --env-id Hopper-v5 needs the mujoco package") and err.count("\n") == 1
    assert "pip install -r requirements.txt" in err
    # a checkpoint of a MuJoCo run, resumed or evaluated where mujoco does not import
    (tmp_path / "old").mkdir()
    torch.save({"format": runs.CHECKPOINT_FORMAT, "config": {"env_id": "Walker2d-v5"}, "finished": False},
               tmp_path / "old" / "checkpoint.pt")
    for flags in (["--resume", "--run-dir"], ["--eval-only", "--checkpoint"]):
        target = tmp_path / "old" / ("checkpoint.pt" if "--checkpoint" in flags else "")
        code, _, err = cli(*flags, target)
        assert code == 2 and err.count("\n") == 1 and "--env-id Walker2d-v5 needs the mujoco package" in err


@pytest.mark.slow
def test_video_renders_off_screen_without_a_display(tmp_path):
    # A fresh process with no display and no MUJOCO_GL: envs.py picks OSMesa; MuJoCo writes no MUJOCO_LOG.TXT here.
    environment = {key: value for key, value in os.environ.items() if key not in ("DISPLAY", "MUJOCO_GL")}
    args = ["--env-id", "HalfCheetah-v5", "--total-timesteps", 512, "--eval-episodes", 1, "--max-episode-steps", 30,
            "--capture-video", "--run-dir", tmp_path / "run"]
    result = subprocess.run([sys.executable, str(ROOT / "ppo_clip.py"), *map(str, args)], cwd=tmp_path,
                            env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    videos = list((tmp_path / "run" / "videos").glob("*.mp4"))
    assert len(videos) == 1 and imageio_ffmpeg.count_frames_and_secs(str(videos[0]))[0] >= 30
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


# CleanRL's ppo_continuous_action.py on the MuJoCo robots (the PPO paper's settings), written out independently
CLEANRL = dict(total_timesteps=1_000_000, num_envs=1, num_steps=2048, minibatch_size=64, update_epochs=10,
               learning_rate=3e-4, lr_schedule="linear", gamma=0.99, gae_lambda=0.95, clip_init=0.2, ent_coef=0.0,
               vf_coef=0.5, max_grad_norm=0.5, net_arch=[64, 64], activation="tanh", ortho_init=True,
               log_std_init=0.0, normalize=True)


@pytest.mark.parametrize("env_id", MUJOCO)
def test_cleanrl_settings_are_a_variant_of_their_own(env_id, tmp_path, cli):
    settings = resolve("--env-id", env_id, "--settings", "cleanrl")
    assert {key: settings[key] for key in CLEANRL} == CLEANRL and settings["settings"] == "cleanrl"
    assert runs.variant_suffix(settings) == "__cleanrl"
    assert runs.variant_suffix(resolve("--env-id", env_id)) == ""  # the Zoo's: the task's own settings
    code, _, err = cli("--env-id", "CartPole-v1", "--settings", "cleanrl", "--run-dir", tmp_path / "run")
    assert code == 2 and "--settings cleanrl has settings for Hopper-v5, Walker2d-v5, HalfCheetah-v5, not " \
                          "CartPole-v1" in err and not (tmp_path / "run").exists()
    assert "--settings cleanrl, for Hopper-v5, Walker2d-v5, HalfCheetah-v5" in tasks.settings_help(
        configuration.saved_settings(ppo_clip.Args()))  # what --help prints after the flags
