"""Loading a checkpoint runs no code: its env state unpickles only into what a run's saved envs are made of, and its
env id is one that gymnasium has registered."""

import os
import pickle
import posix
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from gymnasium.envs.registration import load_env_creator

import env_state
import envs
import ppo_clip
import runs
from conftest import TINY, python


class Call:
    """Pickles as `function(*args)`: what a crafted checkpoint's env state makes the unpickler call."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args

    def __call__(self, *args):  # pickle accepts only a callable as the function of a reduce
        raise AssertionError("never called while pickling")


def payloads(marker):
    """Env states that, unpickled by pickle.loads, create the file `marker`."""
    command = f"touch {marker}"
    return {
        "os.system": Call(os.system, command),
        "posix.system": Call(posix.system, command),
        "builtins.eval": Call(eval, f"open({str(marker)!r}, 'w').close()"),
        "subprocess.Popen": Call(subprocess.Popen, ["touch", str(marker)]),
        "load_env_creator": Call(Call(load_env_creator, "os:system"), command),
    }


@pytest.fixture(scope="module")
def interrupted_run(tmp_path_factory):
    """A CartPole run's directory whose checkpoint holds its envs mid-episode, marked as not finished."""
    run_dir = tmp_path_factory.mktemp("trust") / "run"
    assert ppo_clip.main([*TINY, "--run-dir", str(run_dir)]) == 0
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["env_state"] is not None
    state["finished"] = False
    torch.save(state, run_dir / "checkpoint.pt")
    return run_dir


def crafted(interrupted_run, tmp_path, env_state=None, **config):
    """A copy of the interrupted run with its checkpoint's env state (bytes, or any value) and config changed."""
    run_dir = tmp_path / "run"
    shutil.copytree(interrupted_run, run_dir)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    if env_state is not None:
        state["env_state"] = runs.pack_bytes(env_state) if isinstance(env_state, bytes) else env_state
    state["config"].update(config)
    torch.save(state, run_dir / "checkpoint.pt")
    return run_dir


def contents(run_dir):
    return {path.name: path.read_bytes() for path in sorted(run_dir.iterdir())}


def test_the_os_system_checkpoint_is_refused_in_one_line_and_runs_nothing(interrupted_run, tmp_path):
    marker = tmp_path / "PWNED"
    run_dir = crafted(interrupted_run, tmp_path, pickle.dumps(payloads(marker)["os.system"]))
    before = contents(run_dir)
    result = python("--resume", "--run-dir", run_dir)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert "posix.system" in result.stderr and str(run_dir / "checkpoint.pt") in result.stderr
    assert not marker.exists()
    assert contents(run_dir) == before


@pytest.mark.parametrize("name", ["builtins.eval", "subprocess.Popen", "posix.system", "load_env_creator"])
def test_other_callables_are_refused_by_name(name, interrupted_run, tmp_path, cli):
    marker = tmp_path / "PWNED"
    run_dir = crafted(interrupted_run, tmp_path, pickle.dumps(payloads(marker)[name]))
    before = contents(run_dir)
    code, _, err = cli("--resume", "--run-dir", run_dir)
    assert code == 2 and err.count("\n") == 1, err
    refused = {"load_env_creator": "gymnasium.envs.registration.load_env_creator"}.get(name, name)
    assert f"refused: its env state names {refused}," in err
    assert not marker.exists()
    assert contents(run_dir) == before


@pytest.mark.parametrize("env_id", ["os:system", "evilmodule:Env", "gymnasium.envs.registration:EnvSpec", 5])
def test_an_env_id_with_a_module_path_is_refused_and_imports_nothing(env_id, interrupted_run, tmp_path, cli,
                                                                       monkeypatch):
    modules = tmp_path / "modules"
    modules.mkdir()
    marker = tmp_path / "IMPORTED"
    (modules / "evilmodule.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(modules)
    run_dir = crafted(interrupted_run, tmp_path, env_id=env_id)
    before = contents(run_dir)
    for flags in (["--resume", "--run-dir", run_dir], ["--eval-only", "--checkpoint", run_dir / "checkpoint.pt"]):
        code, _, err = cli(*flags)
        assert code == 2 and err.count("\n") == 1, err
        assert f"its config names the env id {env_id!r}" in err and "refused" in err
    assert not marker.exists() and "evilmodule" not in sys.modules
    assert contents(run_dir) == before


def wrong_env_states(interrupted_run):
    saved = torch.load(interrupted_run / "checkpoint.pt", weights_only=True)["env_state"].numpy().tobytes()
    return {"an int": pickle.dumps(5), "a list of ints": pickle.dumps([1, 2, 3]), "truncated": saved[:len(saved) // 2],
            "too few envs": pickle.dumps([]), "not bytes": 7, "a float tensor": torch.zeros(4)}


@pytest.mark.parametrize("kind", ["an int", "a list of ints", "truncated", "too few envs", "not bytes",
                                  "a float tensor"])
def test_a_wrong_env_state_is_the_damaged_checkpoint_error(kind, interrupted_run, tmp_path, cli):
    run_dir = crafted(interrupted_run, tmp_path, wrong_env_states(interrupted_run)[kind])
    before = contents(run_dir)
    code, _, err = cli("--resume", "--run-dir", run_dir)
    assert code == 2 and err.count("\n") == 1, err
    assert f"--resume: checkpoint {run_dir / 'checkpoint.pt'}: not a readable checkpoint (its env state" in err
    assert contents(run_dir) == before


def test_eval_only_reads_no_env_state(interrupted_run, tmp_path, cli, monkeypatch):
    marker = tmp_path / "PWNED"
    run_dir = crafted(interrupted_run, tmp_path, pickle.dumps(payloads(marker)["os.system"]))
    monkeypatch.setattr(env_state, "load_env_state", lambda *args: pytest.fail("--eval-only read the env state"))
    code, out, err = cli("--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--eval-episodes", 1)
    assert code == 0, err
    assert "evaluation of CartPole-v1" in out and not marker.exists()


def vector_env(env_id, **settings):
    args = ppo_clip.Args(env_id=env_id, **settings)
    vec_env = envs.make_vec_env(args, 2)
    vec_env.reset(seed=3)
    vec_env.action_space.seed(3)
    return args, vec_env


@pytest.mark.parametrize("env_id, settings", [
    ("CartPole-v1", {}), ("CartPole-v1", {"time_feature": True, "max_episode_steps": 20}), ("Pendulum-v1", {}),
    ("Acrobot-v1", {}), ("MountainCarContinuous-v0", {}), ("FrozenLake-v1", {}),
    ("Hopper-v5", {}), ("Walker2d-v5", {"time_feature": True}), ("HalfCheetah-v5", {}),
])
def test_saved_envs_load_and_continue_exactly(env_id, settings):
    # every family that is saved mid-episode (classic control, toy text, MuJoCo) goes through the allow-list and
    # steps on exactly as the envs it was saved from
    args, original = vector_env(env_id, **settings)
    for _ in range(7):
        original.step(original.action_space.sample())
    restored = envs.make_vec_env(args, 2, sub_envs=env_state.load_env_state(env_state.env_state(original), args, 2))
    for _ in range(40):
        actions = original.action_space.sample()
        for left, right in zip(original.step(actions), restored.step(actions), strict=True):
            if isinstance(left, dict):
                continue  # infos: their final_obs are compared through the observations they reset to
            assert np.array_equal(left, right)


def test_a_mujoco_env_is_rebuilt_only_with_its_own_constructor_arguments():
    args, vec_env = vector_env("Hopper-v5")
    vec_env.envs[0].unwrapped._ezpickle_args = ("/etc/passwd", *vec_env.envs[0].unwrapped._ezpickle_args[1:])
    with pytest.raises(env_state.EnvStateError,
                       match="refused: its env state builds HopperEnv with arguments other than"):
        env_state.load_env_state(env_state.env_state(vec_env), args, 2)


def test_a_mujoco_env_class_cannot_be_built_outside_its_restore():
    # pickled as pickle pickles it, a MuJoCo env would be rebuilt by EzPickle.__setstate__ from the pickle's arguments
    args, vec_env = vector_env("Hopper-v5")
    state = pickle.dumps(vec_env.envs)
    with pytest.raises(env_state.EnvStateError, match="not a readable checkpoint"):
        env_state.load_env_state(state, args, 2)


def test_an_env_of_another_task_is_refused():
    args, vec_env = vector_env("Pendulum-v1")
    with pytest.raises(env_state.EnvStateError, match="refused: .* names gymnasium.envs.classic_control.pendulum"):
        env_state.load_env_state(env_state.env_state(vec_env), ppo_clip.Args(env_id="CartPole-v1"), 2)
