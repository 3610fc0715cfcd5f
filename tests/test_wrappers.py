"""Observation normalisation, reward scaling and the time feature."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import envs
import tasks
from envs import RunningMeanStd, TimeFeature, VecNormalize
from ppo_clip import Args

GAMMA = 0.99


def pendulum(num_envs, normalize):
    return envs.make_vec_env(Args(env_id="Pendulum-v1", normalize=normalize, gamma=GAMMA), num_envs)


def record(num_envs=4, steps=300, seed=0):
    """A raw and a normalised Pendulum vector env driven by the same seeded actions, side by side."""
    raw = pendulum(num_envs, False)
    normalised = pendulum(num_envs, True)
    actions = np.random.default_rng(seed).uniform(-2, 2, (steps, num_envs, 1)).astype(np.float32)
    raw_obs, _ = raw.reset(seed=seed)
    norm_obs, _ = normalised.reset(seed=seed)
    sequence = [(raw_obs, None, None, norm_obs, None)]
    for action in actions:
        raw_obs, reward, term, trunc, _ = raw.step(action)
        norm_obs, scaled, *_ = normalised.step(action)
        sequence.append((raw_obs, reward, term | trunc, norm_obs, scaled))
    return sequence, normalised


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, (n, 5)) * [1, 10, 0.1, 1, 5] for n in (1, 7, 64, 3, 200)]
    rms = RunningMeanStd((5,))
    for batch in batches:
        rms.update(batch)
    data = np.concatenate(batches)
    assert rms.count == len(data)
    assert np.allclose(rms.mean, data.mean(axis=0), rtol=1e-12)
    assert np.allclose(rms.var, data.var(axis=0), rtol=1e-10)


def test_observation_normalisation_against_numpy():
    sequence, _ = record()
    seen = []
    for raw_obs, _, _, norm_obs, _ in sequence:
        seen.append(raw_obs)
        data = np.concatenate(seen)  # the statistics include the observation being normalised
        expected = np.clip((raw_obs - data.mean(0)) / np.sqrt(data.var(0) + 1e-8), -10, 10)
        assert np.allclose(norm_obs, expected, atol=1e-5)
    assert len(seen) > 100


def test_reward_scaling_against_numpy():
    sequence, _ = record()
    discounted = np.zeros(4)
    history = []
    ended = 0
    for _, reward, done, _, scaled in sequence[1:]:
        discounted = discounted * GAMMA + reward
        history.append(discounted.copy())
        expected = np.clip(reward / np.sqrt(np.concatenate(history).var() + 1e-8), -10, 10)
        assert np.allclose(scaled, expected, rtol=1e-6)
        discounted[done] = 0.0
        ended += done.sum()
    assert ended >= 4  # Pendulum's 200-step limit passed: the discounted return was reset


def test_reward_scaling_clips():
    vec = VecNormalize(SyncVectorEnv([lambda: gym.make("CartPole-v1")], autoreset_mode=AutoresetMode.SAME_STEP),
                       GAMMA)
    vec.ret_rms.var = np.array(1e-6)
    assert vec.scale_reward(np.array([1.0, -1.0])).tolist() == [10.0, -10.0]


def test_final_observation_is_normalised_too():
    # V(final obs) bootstraps a truncated episode, so the final obs must be scaled like every other input of V.
    raw = pendulum(1, False)
    normalised = pendulum(1, True)
    raw.reset(seed=2)
    normalised.reset(seed=2)
    action = np.full((1, 1), 0.5, np.float32)
    for _ in range(200):  # Pendulum's time limit
        _, _, _, raw_trunc, raw_infos = raw.step(action)
        _, _, _, trunc, infos = normalised.step(action)
    assert raw_trunc[0] and trunc[0] and infos["_final_obs"][0]
    final = infos["final_obs"][0]
    assert final.dtype == np.float32
    assert np.allclose(final, normalised.normalize_obs(raw_infos["final_obs"][0]), atol=1e-6)
    assert not np.allclose(final, raw_infos["final_obs"][0], atol=1e-2)


def test_statistics_frozen_and_restored_through_a_checkpoint(tmp_path):
    _, trained = record(steps=100)
    path = tmp_path / "stats.pt"
    torch.save({"normalization": trained.state_dict()}, path)
    state = torch.load(path, weights_only=True)["normalization"]

    evaluation = pendulum(4, True)
    evaluation.load_statistics(state)
    evaluation.training = False
    obs, _ = evaluation.reset(seed=5)
    for _ in range(50):
        obs, reward, *_ = evaluation.step(np.ones((4, 1), np.float32))
    for rms, saved in ((evaluation.obs_rms, state["obs_rms"]), (evaluation.ret_rms, state["ret_rms"])):
        assert rms.mean.tolist() == pytest.approx(saved["mean"]) and rms.count == saved["count"]
        assert np.asarray(rms.var).tolist() == pytest.approx(saved["var"])
    assert np.allclose(trained.normalize_obs(obs.astype(np.float64)), evaluation.normalize_obs(obs.astype(np.float64)))
    assert np.array_equal(trained.obs_rms.mean, evaluation.obs_rms.mean)


def test_time_feature_is_one_minus_k_over_K():
    env = TimeFeature(gym.make("Pendulum-v1"))
    assert env.max_steps == 200
    assert env.observation_space.shape == (4,)
    obs, _ = env.reset(seed=0)
    assert obs[-1] == 1.0
    for k in range(1, 201):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs[-1] == pytest.approx(1 - k / 200)
        assert env.observation_space.contains(obs)
    assert truncated and obs[-1] == 0.0
    obs, _ = env.reset()
    assert obs[-1] == 1.0


def test_time_feature_on_pybullet_hopper():
    tasks.resolve_env_id("HopperBulletEnv-v0")
    env = envs.make_env("HopperBulletEnv-v0", time_feature=True)()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (16,) and obs[-1] == 1.0
    for k in range(1, 4):
        obs, *_ = env.step(env.action_space.sample())
        assert obs[-1] == pytest.approx(1 - k / 1000)
    env.close()


def test_evaluation_uses_the_checkpoint_statistics_frozen(tmp_path, monkeypatch):
    import ppo_clip
    import runs

    run_dir = tmp_path / "acrobot"
    assert ppo_clip.main(["--env-id", "Acrobot-v1", "--num-envs", "2", "--num-steps", "64", "--total-timesteps",
                          "256", "--eval-episodes", "0", "--run-dir", str(run_dir)]) == 0
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    saved = state["normalization"]["obs_rms"]
    assert saved["count"] > 256  # the training run's statistics, not a fresh start

    def refuse_update(self, batch):
        raise AssertionError("evaluation updated the normalisation statistics")

    seen = []
    normalize_obs = VecNormalize.normalize_obs

    def spy(self, obs):
        seen.append((self.obs_rms.mean.tolist(), self.obs_rms.count))
        return normalize_obs(self, obs)

    monkeypatch.setattr(RunningMeanStd, "update", refuse_update)
    monkeypatch.setattr(VecNormalize, "normalize_obs", spy)
    result = runs.evaluate(state, Args, ppo_clip.make_agent, 2, torch.device("cpu"))
    assert result["episodes"] == 2
    assert seen and all(mean == pytest.approx(saved["mean"]) and count == saved["count"] for mean, count in seen)
