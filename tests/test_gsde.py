"""gSDE (Raffin et al. 2021): log-prob and entropy against torch.distributions, and when the noise is resampled."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import scalars
from ppo_clip import ActorCritic, GSDEHead, RolloutBuffer, collect_rollout

LATENT, ACTIONS, ENVS = 6, 3, 4


@pytest.fixture
def head():
    torch.manual_seed(0)
    head = GSDEHead(LATENT, ACTIONS, ortho_init=False, log_std_init=-1.0)
    with torch.no_grad():
        head.log_std.add_(0.5 * torch.randn(LATENT, ACTIONS))  # a σ matrix with distinct entries
    return head


def effective_std(head, latent):
    """σ_eff,j = sqrt(Σ_i z_i² σ_ij² + 1e-6), written out with loops."""
    sigma = head.log_std.exp()
    std = torch.zeros(latent.shape[0], ACTIONS, dtype=torch.float64)
    for n in range(latent.shape[0]):
        for j in range(ACTIONS):
            std[n, j] = math.sqrt(sum(latent[n, i].item() ** 2 * sigma[i, j].item() ** 2 for i in range(LATENT)) + 1e-6)
    return std


def test_log_prob_matches_normal_reference(head):
    latent = torch.randn(ENVS, LATENT)
    head.reset_noise(ENVS)
    dist = head(latent)
    actions = dist.sample()
    reference = torch.distributions.Normal(head.mean(latent).double(), effective_std(head, latent))
    assert torch.allclose(dist.log_prob(actions).double(), reference.log_prob(actions.double()).sum(-1), atol=1e-5)
    other = torch.randn(ENVS, ACTIONS)
    assert torch.allclose(dist.log_prob(other).double(), reference.log_prob(other.double()).sum(-1), atol=1e-5)


def test_entropy(head):
    latent = torch.randn(ENVS, LATENT)
    std = effective_std(head, latent)
    expected = (0.5 * torch.log(2 * math.pi * math.e * std**2)).sum(-1)  # a Gaussian's entropy, per dimension
    assert torch.allclose(head(latent).entropy().double(), expected, atol=1e-5)


def test_sample_is_mean_plus_features_times_noise_matrix(head):
    latent = torch.randn(ENVS, LATENT)
    head.reset_noise(ENVS)
    dist = head(latent)
    actions = dist.sample()
    for n in range(ENVS):
        expected = head.mean(latent[n]) + latent[n] @ head.exploration_matrices[n]
        assert torch.allclose(actions[n], expected, atol=1e-6)
    assert torch.equal(dist.sample(), actions)  # the same state, the same matrix: the same action
    head.reset_noise(ENVS)
    assert not torch.allclose(head(latent).sample(), actions)


def test_noise_matrices_have_std_sigma(head):
    torch.manual_seed(1)
    head.reset_noise(20_000)
    empirical = head.exploration_matrices.std(dim=0)
    assert torch.allclose(empirical, head.log_std.exp().detach(), rtol=0.05)


def test_gradients_reach_mean_and_log_std_but_not_features_through_the_noise(head):
    latent = torch.randn(ENVS, LATENT, requires_grad=True)
    dist = head(latent)
    dist.entropy().sum().backward()  # the entropy depends on z only through the detached noise features
    assert head.log_std.grad is not None and head.log_std.grad.abs().sum() > 0
    assert latent.grad is None or torch.all(latent.grad == 0)


class Constant(gym.Env):
    """An env with a fixed observation, so that any change in a - μ(s) is a change of the noise matrix."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
    action_space = gym.spaces.Box(-100.0, 100.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.linspace(-1, 1, 5, dtype=np.float32), {}

    def step(self, action):
        return np.linspace(-1, 1, 5, dtype=np.float32), 0.0, False, False, {}


@pytest.mark.parametrize("sample_freq, expected_changes", [(4, [4, 8, 12]), (-1, [])])
def test_rollout_resamples_every_sample_freq_steps(sample_freq, expected_changes):
    torch.manual_seed(0)
    vec_env = gym.vector.SyncVectorEnv([Constant, Constant], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    agent = ActorCritic(vec_env.single_observation_space, vec_env.single_action_space, [8], "tanh", False, 0.0,
                        use_sde=True)
    obs, _ = vec_env.reset(seed=0)
    buffer = RolloutBuffer(16, 2, vec_env.single_observation_space, vec_env.single_action_space, "cpu")
    collect_rollout(vec_env, agent, buffer, torch.as_tensor(obs), 0, "cpu", sample_freq)
    actions = buffer.actions[:, 0]
    changes = [t for t in range(1, 16) if not torch.allclose(actions[t], actions[t - 1])]
    assert changes == expected_changes
    assert not torch.allclose(buffer.actions[0, 0], buffer.actions[0, 1])  # each env has its own matrix
    first = buffer.actions.clone()
    collect_rollout(vec_env, agent, buffer, torch.as_tensor(obs), 0, "cpu", sample_freq)
    assert not torch.allclose(buffer.actions[0], first[0])  # and a new one at each rollout start
    vec_env.close()


def test_short_hopper_run_with_gsde(tmp_path, cli):
    run_dir = tmp_path / "hopper"
    code, _, err = cli("--env-id", "HopperBulletEnv-v0", "--num-envs", "2", "--num-steps", "128", "--minibatch-size",
                       "64", "--update-epochs", "2", "--total-timesteps", "512", "--eval-episodes", "0",
                       "--run-dir", run_dir)
    assert code == 0, err
    assert json.loads((run_dir / "config.json").read_text())["use_sde"] is True
    assert len((run_dir / "episodes.csv").read_text().splitlines()) > 1
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["agent"]["action_head.log_std"].shape == (256, 3)
    noise = [event.value for event in scalars(run_dir, "policy/action_std")]
    assert len(noise) == 2 and all(0 < value < 1 for value in noise)  # log_std_init −2: σ = 0.135 per weight


def test_no_use_sde_falls_back_to_the_diagonal_gaussian(tmp_path, cli):
    run_dir = tmp_path / "hopper"
    code, _, err = cli("--env-id", "HopperBulletEnv-v0", "--no-use-sde", "--num-envs", "2", "--num-steps", "64",
                       "--minibatch-size", "64", "--update-epochs", "1", "--total-timesteps", "128",
                       "--eval-episodes", "0", "--run-dir", run_dir)
    assert code == 0, err
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["agent"]["action_head.log_std"].shape == (3,)


def test_use_sde_needs_continuous_actions(cli):
    code, _, err = cli("--env-id", "CartPole-v1", "--use-sde")
    assert code != 0 and "--use-sde" in err and "--no-use-sde" in err
