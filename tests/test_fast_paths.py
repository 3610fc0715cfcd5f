"""The speed tricks compute what the plain versions compute: fused Adam, channels-last convolutions, and the
torch.compile'd loss of --compile."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

import runs
from ppo_clip import ActorCritic, Args, NatureCNN, clipped_surrogate, make_optimizer, minibatch_loss


def ppo_loss(agent, obs, actions, old_logprobs, advantages, returns):
    dist, values = agent(obs)
    ratio = (dist.log_prob(actions) - old_logprobs).exp()
    return (-clipped_surrogate(ratio, advantages, 0.2).mean() + 0.5 * ((values - returns) ** 2).mean()
            - 0.01 * dist.entropy().mean())


def test_make_optimizer_is_a_fused_adam_that_matches_plain_adam():
    """make_optimizer: Adam at the run's learning rate with SB3's eps, fused, stepping as the plain loop does."""
    obs_space = gym.spaces.Box(-1, 1, (6,), np.float32)
    act_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    torch.manual_seed(4)
    batch = (torch.randn(128, 6), torch.randn(128, 2), torch.randn(128), torch.randn(128), torch.randn(128))
    args = Args(learning_rate=1e-3)
    agents = []
    for make in (lambda agent: torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5, fused=False),
                 lambda agent: make_optimizer(agent, args)):
        torch.manual_seed(5)
        agent = ActorCritic(obs_space, act_space, [32, 32], "tanh", True, -0.5)
        optimizer = make(agent)
        for _ in range(20):
            optimizer.zero_grad()
            ppo_loss(agent, *batch).backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
            optimizer.step()
        agents.append(agent)
    assert {key: optimizer.defaults[key] for key in ("lr", "eps", "fused")} == {"lr": 1e-3, "eps": 1e-5, "fused": True}
    assert [len(group["params"]) for group in optimizer.param_groups] == [len(list(agents[1].parameters()))]
    torch.manual_seed(5)
    initial = ActorCritic(obs_space, act_space, [32, 32], "tanh", True, -0.5)
    for start, plain, fused in zip(initial.parameters(), agents[0].parameters(), agents[1].parameters(), strict=True):
        assert not torch.equal(fused, start)  # every parameter trained
        assert torch.allclose(plain, fused, atol=1e-5)


def test_channels_last_cnn_matches_the_plain_layout():
    """NatureCNN runs its convolutions channels-last; the features and every gradient are those of plain NCHW."""
    space = gym.spaces.Box(0, 255, (4, 64, 64), np.uint8)
    torch.manual_seed(6)
    cnn = NatureCNN(space, ortho_init=True)
    plain = copy.deepcopy(cnn)
    plain.cnn.to(memory_format=torch.contiguous_format)
    assert cnn.cnn[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert plain.cnn[0].weight.is_contiguous()
    frames = torch.randint(0, 256, (16, 4, 64, 64), dtype=torch.uint8)
    weights = torch.randn(16, 512)
    features = cnn(frames)
    plain_features = plain.linear(plain.cnn(frames.float() / 255.0))
    assert torch.allclose(features, plain_features, atol=1e-5)
    (features * weights).sum().backward()
    (plain_features * weights).sum().backward()
    for parameter, plain_parameter in zip(cnn.parameters(), plain.parameters(), strict=True):
        scale = plain_parameter.grad.abs().max()  # sums of thousands of terms, added in another order: ~1e-6 of it
        assert scale > 0 and (parameter.grad - plain_parameter.grad).abs().max() <= 1e-5 * scale


@pytest.mark.parametrize("action_space, use_sde", [
    (gym.spaces.Discrete(3), False),
    (gym.spaces.Box(-1, 1, (2,), np.float32), False),
    (gym.spaces.Box(-1, 1, (2,), np.float32), True),
])
@pytest.mark.slow
def test_compiled_loss_matches_eager(action_space, use_sde):
    """--compile: the torch.compile'd minibatch loss gives the eager loss, ratios, logged values and gradients,
    for every ε it is given (one compilation: ε is an input, not a constant)."""
    obs_space = gym.spaces.Box(-1, 1, (5,), np.float32)
    torch.manual_seed(7)
    agent = ActorCritic(obs_space, action_space, [32, 32], "tanh", True, -0.5, use_sde)
    obs = torch.randn(64, 5)
    with torch.no_grad():
        agent.reset_noise(64)
        dist, _ = agent(obs)
        actions = dist.sample()
        old_logprobs = dist.log_prob(actions) + 0.3 * torch.randn(64)  # ratios on both sides of 1 ± ε
    batch = (obs, actions, old_logprobs, torch.randn(64), torch.randn(64))
    compiled_loss = runs.compiled(minibatch_loss)
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    for clip_range in (0.2, 0.1, 0.05):
        results = []
        for loss_function in (minibatch_loss, compiled_loss):
            agent.zero_grad()
            loss, ratio, log_ratio, logged = loss_function(agent, *batch, clip_range=clip_range, vf_coef=0.5,
                                                           ent_coef=0.01)
            loss.backward()
            results.append((loss, ratio, log_ratio, logged, [p.grad.clone() for p in agent.parameters()]))
        (loss, ratio, log_ratio, logged, grads), (c_loss, c_ratio, c_log_ratio, c_logged, c_grads) = results
        assert ((ratio - 1).abs() > clip_range).any()  # the clipping is exercised
        torch.testing.assert_close(c_loss, loss)
        torch.testing.assert_close(c_ratio, ratio)
        torch.testing.assert_close(c_log_ratio, log_ratio)
        torch.testing.assert_close(c_logged, logged)
        for grad, c_grad in zip(grads, c_grads, strict=True):
            torch.testing.assert_close(c_grad, grad, rtol=1e-4, atol=1e-6)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1
