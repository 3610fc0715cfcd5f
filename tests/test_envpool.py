"""--env-backend envpool: EnvPool's envs step as gymnasium's from the same state, and the rollout sees from them what
it sees from gymnasium's (SAME_STEP autoreset, final observations, raw episode returns, time feature)."""

import json
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import ppo_clip
import runs
import tasks
from conftest import checkpoint_step, finish, start, wait_until

envpool = pytest.importorskip("envpool")


@pytest.mark.parametrize("env_id, steps", [("CartPole-v1", None), ("Acrobot-v1", None), ("Hopper-v5", None),
                                           ("Walker2d-v5", None), ("HalfCheetah-v5", 20)])
def test_envpool_steps_as_gymnasium_from_the_same_state(env_id, steps):
    # checked until the episode ends (or for 20 steps on HalfCheetah, whose chaotic dynamics amplify rounding)
    pool = envpool.make_gymnasium(env_id, num_envs=1, seed=3)
    tasks.register(env_id)  # MuJoCo set up as a run sets it up (no MUJOCO_LOG.TXT in the working directory)
    env = gym.make(env_id)
    obs, _ = pool.reset()
    env.reset(seed=3)
    envs.set_state_from_observation(env.unwrapped, obs[0])
    env.action_space.seed(3)
    float64 = obs.dtype == np.float64
    for step in range(steps or env.spec.max_episode_steps):
        action = env.action_space.sample()
        obs, reward, terminated, truncated, _ = pool.step(np.array([action]))
        expected_obs, expected_reward, expected_terminated, expected_truncated, _ = env.step(action)
        assert (terminated[0], truncated[0]) == (expected_terminated, expected_truncated), step
        if float64:
            np.testing.assert_allclose(obs[0], expected_obs, rtol=0, atol=1e-9, err_msg=f"step {step}")
        else:
            np.testing.assert_allclose(obs[0], expected_obs, rtol=1e-5, atol=1e-5, err_msg=f"step {step}")
        assert reward[0] == pytest.approx(expected_reward, rel=1e-6, abs=1e-6), step
        if terminated[0] or truncated[0]:
            break
    assert steps is None or step == steps - 1


def test_envpool_pendulum_moves_by_the_speed_before_its_clip():
    # Why --env-backend envpool does not run Pendulum-v1: full torque along the swing spins the pendulum up to its top
    # speed of 8, where EnvPool's angle moves by the unclipped speed and gymnasium's by the clipped one.
    pool = envpool.make_gymnasium("Pendulum-v1", num_envs=1, seed=3)
    env = gym.make("Pendulum-v1")
    obs, _ = pool.reset()
    env.reset(seed=3)
    envs.set_state_from_observation(env.unwrapped, obs[0])
    for step in range(200):
        torque = np.float32(2.0 if obs[0][2] >= 0 else -2.0)
        obs, *_ = pool.step(np.array([[torque]]))
        expected_obs, *_ = env.step(np.array([torque]))
        if abs(expected_obs[2]) == 8.0:
            break
        np.testing.assert_allclose(obs[0], expected_obs, rtol=1e-5, atol=1e-5, err_msg=f"step {step}")
    assert abs(obs[0][2]) == 8.0 and np.abs(obs[0][:2] - expected_obs[:2]).max() > 1e-3, step


@pytest.mark.parametrize("env_id, ended, going_on", [
    ("Acrobot-v1", [-1.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 1.0, 0.0, 0.0, 0.0]),  # the tip above the bar; hanging
    ("CartPole-v1", [2.5, 0.0, 0.0, 0.0], [2.3, 0.0, 0.2, 0.0]),  # off the track; within it, the pole under 12°
    ("Hopper-v5", [0.6] + [0.0] * 10, [1.25] + [0.0] * 10)])  # fallen below 0.7; standing
def test_an_episodes_own_end_is_read_from_gymnasiums_rule(env_id, ended, going_on):
    tasks.register(env_id)
    env = gym.make(env_id).unwrapped
    assert envs.ends_by_rule(env, np.array(ended)) and not envs.ends_by_rule(env, np.array(going_on))


def test_halfcheetah_has_no_end_of_its_own():
    tasks.register("HalfCheetah-v5")
    assert not envs.ends_by_rule(gym.make("HalfCheetah-v5").unwrapped, np.zeros(17))


def vector_env(env_id, **settings):
    args = ppo_clip.Args(env_id=env_id, env_backend="envpool", **settings)
    vec_env = envs.make_vec_env(args, 3)
    return vec_env, vec_env.reset(seed=5)[0]


def test_an_ended_episode_resets_in_the_same_step_with_its_final_observation_and_raw_return():
    vec_env, obs = vector_env("CartPole-v1")
    returns, ended = np.zeros(3), 0
    for _ in range(200):
        obs, rewards, terminations, truncations, infos = vec_env.step(np.ones(3, dtype=np.int64))
        returns += rewards
        done = terminations | truncations
        if done.any():
            for i, ret, length in envs.finished_episodes(infos):
                assert ret == returns[i] == length  # CartPole's raw return: +1 a step
                assert infos["final_obs"][i].shape == (4,) and not np.array_equal(infos["final_obs"][i], obs[i])
                ended += 1
            returns[done] = 0.0
        assert rewards.dtype == np.float64 and np.all(rewards == 1.0)  # no reset step with reward 0
    assert ended >= 20


def test_truncations_stay_apart_and_the_time_feature_counts_down():
    vec_env, obs = vector_env("HalfCheetah-v5", max_episode_steps=10, time_feature=True)
    assert obs.shape == (3, 18) and np.all(obs[:, -1] == 1.0)
    for step in range(1, 11):
        obs, _, terminations, truncations, infos = vec_env.step(np.zeros((3, 6), np.float32))
        if step < 10:
            np.testing.assert_allclose(obs[:, -1], 1.0 - step / 10)
    assert not terminations.any() and truncations.all()
    assert np.all(obs[:, -1] == 1.0)  # the new episodes' first observations
    assert all(final[-1] == 0.0 for final in infos["final_obs"])  # the ended episodes' last ones: no time left
    assert [length for _, _, length in envs.finished_episodes(infos)] == [10, 10, 10]


@pytest.mark.parametrize("env_id", ["Walker2d-v5", "Hopper-v5", "CartPole-v1"])
def test_the_adapter_steps_as_gymnasiums_vector_env_through_resets(env_id):
    # Both vector envs in lockstep, gymnasium's sub-envs put in EnvPool's state at every reset. A time limit of 25
    # steps makes truncations beside the terminations, some on one step: terminated, not bootstrapped.
    args = ppo_clip.Args(env_id=env_id, max_episode_steps=25)
    pool_env = envs.make_vec_env(args, 3, backend="envpool")
    gym_env = envs.make_vec_env(args, 3)
    obs, _ = pool_env.reset(seed=7)
    gym_env.reset(seed=7)
    for i, sub_env in enumerate(gym_env.envs):
        envs.set_state_from_observation(sub_env.unwrapped, obs[i])
    gym_env.action_space.seed(7)
    atol = 1e-9 if obs.dtype == np.float64 else 1e-3  # a state rebuilt from float32 observations drifts in an episode
    ended = {"terminated": 0, "truncated": 0, "both": 0}
    for step in range(300):
        actions = gym_env.action_space.sample()
        obs, rewards, terminations, truncations, infos = pool_env.step(actions)
        expected_obs, expected_rewards, expected_terminations, expected_truncations, expected_infos = (
            gym_env.step(actions))
        assert np.array_equal(terminations, expected_terminations), step
        assert np.array_equal(truncations, expected_truncations), step
        np.testing.assert_allclose(rewards, expected_rewards, rtol=1e-6, atol=1e-6, err_msg=f"step {step}")
        done = terminations | truncations
        np.testing.assert_allclose(obs[~done], expected_obs[~done], rtol=0, atol=atol, err_msg=f"step {step}")
        for i in np.flatnonzero(done):
            np.testing.assert_allclose(infos["final_obs"][i], expected_infos["final_obs"][i], rtol=0, atol=atol)
            envs.set_state_from_observation(gym_env.envs[i].unwrapped, obs[i])  # EnvPool's next episode
        episodes, expected_episodes = envs.finished_episodes(infos), envs.finished_episodes(expected_infos)
        assert [(i, length) for i, _, length in episodes] == [(i, length) for i, _, length in expected_episodes]
        for (_, ret, _), (_, expected_ret, _) in zip(episodes, expected_episodes, strict=True):
            assert ret == pytest.approx(expected_ret, rel=1e-6, abs=1e-5)
        ended["terminated"] += terminations.sum()
        ended["truncated"] += truncations.sum()
        ended["both"] += (terminations & truncations).sum()
    assert ended["truncated"] >= 3, ended
    assert ended["terminated"] >= 3 and ended["both"] >= 1, ended


def test_normalisation_wraps_envpool_as_gymnasium(tmp_path):
    vec_env, obs = vector_env("Acrobot-v1", normalize=True)
    assert isinstance(vec_env, envs.VecNormalize) and obs.dtype == np.float32
    for _ in range(600):  # past Acrobot's 500-step limit: final observations are normalised too
        obs, _, _, truncations, infos = vec_env.step(np.zeros(3, np.int64))
    assert np.abs(obs).max() <= 10.0


def test_an_envpool_run_is_a_variant_of_its_own(tmp_path, cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli("--env-id", "CartPole-v1", "--env-backend", "envpool", "--total-timesteps", 1024,
                       "--eval-episodes", 1)
    assert code == 0, err
    run_dir = tmp_path / "runs" / f"CartPole-v1__constant__1{runs.ENVPOOL_SUFFIX}"
    assert json.loads((run_dir / "config.json").read_text())["env_backend"] == "envpool"
    assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 1  # evaluated on gymnasium's env
    assert runs.variant_suffix({"truncation_bootstrap": False, "env_backend": "envpool"}) == (
        runs.NO_BOOTSTRAP_SUFFIX + runs.ENVPOOL_SUFFIX)


@pytest.mark.parametrize("env_id", ["HopperBulletEnv-v0", "LunarLanderContinuous-v3", "CarRacing-v3", "Pendulum-v1"])
def test_a_task_envpool_does_not_run_here_is_one_line(env_id, tmp_path, cli):
    code, _, err = cli("--env-id", env_id, "--env-backend", "envpool", "--run-dir", tmp_path / "run")
    assert code == 2 and err.count("\n") == 1 and f"not {env_id}; use --env-backend gymnasium" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_resumed_envpool_run_starts_new_episodes_and_ends_at_its_budget(tmp_path):
    run_dir = tmp_path / "run"
    args = ["--env-id", "Acrobot-v1", "--env-backend", "envpool", "--num-steps", "64", "--update-epochs", "2",
            "--total-timesteps", "6144", "--checkpoint-interval", "0", "--run-dir", run_dir]
    process = start(*args)
    wait_until(lambda: checkpoint_step(run_dir) >= 1024, process)
    process.send_signal(signal.SIGTERM)
    code, _, err = finish(process)
    assert code == 130, err
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["env_state"] is None  # EnvPool's: not saved
    code, _, err = finish(start("--resume", "--run-dir", run_dir))
    assert code == 0, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["global_step"] == 6144
    first, second = summary["sessions"]
    assert "new_episodes" not in first and second["new_episodes"] is True
