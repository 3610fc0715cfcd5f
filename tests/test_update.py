"""ppo_update: every minibatch of every epoch is trained on once, and the logged statistics are the means over
the minibatches of what each one computed (kept in tensors during the update, summarised once at its end)."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppo_clip import LOGGED, ActorCritic, Args, Minibatches, NatureCNN, RolloutBuffer, minibatch_loss, ppo_update

CONFIG = Args(minibatch_size=16, update_epochs=3, vf_coef=0.5, ent_coef=0.01, max_grad_norm=0.5)


SPACES = [gym.spaces.Discrete(3), gym.spaces.Box(-1, 1, (2,), np.float32)]


def rollout(action_space):
    """An agent, its optimizer and a rollout of 8 envs × 8 steps (4 minibatches of 16 per epoch) to update on."""
    obs_space = gym.spaces.Box(-1, 1, (4,), np.float32)
    torch.manual_seed(3)
    agent = ActorCritic(obs_space, action_space, [16], "tanh", True, -0.5)
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-3, eps=1e-5)
    buffer = RolloutBuffer(8, 8, obs_space, action_space, "cpu")
    buffer.obs[:] = torch.randn(8, 8, 4)
    with torch.no_grad():
        dist, _ = agent(buffer.obs.flatten(0, 1))
        actions = dist.sample()
        buffer.actions[:] = actions.view(buffer.actions.shape)
        buffer.logprobs[:] = (dist.log_prob(actions) + 0.2 * torch.randn(64)).view(8, 8)
    return agent, optimizer, buffer, torch.randn(8, 8), torch.randn(8, 8)


@pytest.mark.parametrize("action_space", SPACES)
def test_statistics_are_means_over_the_minibatches(action_space):
    agent, optimizer, buffer, advantages, returns = rollout(action_space)

    calls = []

    def recording_loss(agent, obs, *args, **kwargs):
        loss, ratio, log_ratio, logged = minibatch_loss(agent, obs, *args, **kwargs)
        calls.append((obs.clone(), ratio.detach().clone(), log_ratio.detach().clone(),
                      torch.stack([logged[name] for name in LOGGED])))
        return loss, ratio, log_ratio, logged

    clip_range = 0.1
    stats = ppo_update(agent, optimizer, buffer, advantages, returns, clip_range, CONFIG, recording_loss)

    assert len(calls) == 3 * 4
    every_obs = buffer.obs.flatten(0, 1)
    for epoch in range(3):  # each epoch trains on every sample exactly once, in a new order
        seen = torch.cat([obs for obs, *_ in calls[4 * epoch:4 * epoch + 4]])
        assert not torch.equal(seen, every_obs)
        assert torch.equal(seen[seen[:, 0].argsort()], every_obs[every_obs[:, 0].argsort()])
    logged = torch.stack([call[3] for call in calls])
    assert stats["losses/policy_loss"] == pytest.approx(logged[:, 0].mean().item(), rel=1e-5)
    assert stats["losses/value_loss"] == pytest.approx(logged[:, 1].mean().item(), rel=1e-5)
    assert stats["losses/entropy"] == pytest.approx(logged[:, 2].mean().item(), rel=1e-5)
    kl = [((ratio - 1) - log_ratio).mean().item() for _, ratio, log_ratio, _ in calls]
    clipped = [((ratio - 1).abs() > clip_range).float().mean().item() for _, ratio, _, _ in calls]
    assert 0 < np.mean(clipped) < 1  # some ratios leave 1 ± ε, some do not
    assert stats["losses/approx_kl"] == pytest.approx(np.mean(kl), rel=1e-5, abs=1e-8)
    assert stats["losses/clipfrac"] == pytest.approx(np.mean(clipped), rel=1e-6)
    last_epoch = torch.cat([ratio for _, ratio, _, _ in calls[-4:]])
    assert stats["losses/ratio_deviation"] == pytest.approx((last_epoch - 1).abs().mean().item(), rel=1e-5)
    last_minibatch = calls[-1][1]  # what the authors' movavg feeds on: the update's last minibatch only
    assert stats["losses/ratio_deviation_last_minibatch"] == pytest.approx((last_minibatch - 1).abs().mean().item(),
                                                                           rel=1e-5)
    assert stats["losses/ratio_deviation_last_minibatch"] != pytest.approx(stats["losses/ratio_deviation"], rel=1e-3)
    if isinstance(action_space, gym.spaces.Box):
        assert stats["policy/action_std"] == pytest.approx(logged[:, 3].mean().item(), rel=1e-5)
        assert logged[0, 3].item() == pytest.approx(np.exp(-0.5), rel=1e-5)  # the first step sees the initial σ
    else:
        assert "policy/action_std" not in stats


@pytest.mark.parametrize("action_space", SPACES)
def test_every_step_clips_the_global_gradient_norm(action_space):
    agent, optimizer, buffer, advantages, returns = rollout(action_space)
    config = dataclasses.replace(CONFIG, max_grad_norm=0.01)
    # The gradient of a minibatch, unclipped, is far above the bound, so that a step without the clip exceeds it.
    samples = (buffer.obs, buffer.actions, buffer.logprobs, advantages, returns)
    minibatch = (tensor[:2].flatten(0, 1) for tensor in samples)
    loss, *_ = minibatch_loss(agent, *minibatch, clip_range=0.2, vf_coef=config.vf_coef, ent_coef=config.ent_coef)
    loss.backward()
    assert global_norm(agent) > 10 * config.max_grad_norm
    agent.zero_grad()

    norms = []  # the global norm of each step's gradient, as the optimizer is about to apply it
    optimizer.register_step_pre_hook(lambda *_: norms.append(global_norm(agent)))
    ppo_update(agent, optimizer, buffer, advantages, returns, 0.2, config)
    assert len(norms) == 3 * 4
    assert norms == pytest.approx([config.max_grad_norm] * len(norms), rel=1e-4)


def global_norm(agent) -> float:
    return torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in agent.parameters()])).item()


def test_minibatch_frames_scaled_into_one_buffer_train_as_frames_the_cnn_scales():
    """ppo_update keeps a pixel rollout's frames uint8 through the shuffle and scales each minibatch's into one float
    buffer, channels-last, reused by every minibatch of every epoch: the same floats in the same layout as the CNN's
    own NatureCNN.scale of uint8 frames, so the same weights, bit for bit, as an update whose minibatches arrive as
    bytes (aa15264's, which cast and divided each minibatch's frames into fresh tensors)."""
    obs_space = gym.spaces.Box(0, 255, (4, 64, 64), np.uint8)
    action_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    config = dataclasses.replace(CONFIG, minibatch_size=8, update_epochs=2)
    results, seen = [], []
    for as_frames in (False, True):
        torch.manual_seed(7)
        agent = ActorCritic(obs_space, action_space, [], "relu", False, -2.0, use_sde=True)
        agent.reset_noise(4)
        optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5)
        buffer = RolloutBuffer(4, 4, obs_space, action_space, "cpu")
        buffer.obs[:] = torch.randint(0, 256, buffer.obs.shape, dtype=torch.uint8)
        buffer.obs[0, 0, :, 0] = torch.arange(256, dtype=torch.uint8).view(4, 64)  # every byte value
        buffer.actions[:] = torch.randn(buffer.actions.shape)
        buffer.logprobs[:] = torch.randn(4, 4)
        advantages, returns = torch.randn(4, 4), torch.randn(4, 4)

        def loss(agent, obs, *args, as_frames=as_frames, **kwargs):
            seen.append((obs.dtype, obs.data_ptr(), obs.is_contiguous(memory_format=torch.channels_last)))
            if as_frames:  # back to the exact bytes (k/255 · 255 rounds to k): the CNN scales this minibatch itself
                obs = (obs * 255.0).round().to(torch.uint8)
            return minibatch_loss(agent, obs, *args, **kwargs)

        stats = ppo_update(agent, optimizer, buffer, advantages, returns, 0.4, config, loss)
        results.append(([parameter.detach().clone() for parameter in agent.parameters()], stats))
    assert len(seen) == 2 * config.update_epochs * 2  # two runs × epochs × minibatches
    assert {dtype for dtype, _, _ in seen} == {torch.float32}  # the update hands its loss floats
    assert all(channels_last for _, _, channels_last in seen)
    assert len({pointer for _, pointer, _ in seen[:4]}) == 1  # one buffer for every minibatch of an update
    (scaled_in_update, stats_in_update), (scaled_by_cnn, stats_by_cnn) = results
    assert all(torch.equal(a, b) for a, b in zip(scaled_in_update, scaled_by_cnn, strict=True))
    assert stats_in_update == stats_by_cnn


def test_pixel_minibatches_keep_the_rollout_as_bytes_channels_last():
    """The rollout's frames are held channels-last and stay uint8 and channels-last through the shuffle (a float
    copy of CarRacing's 4,096 frames would be 268 MB, and a shuffled one as much again); only one minibatch of floats
    is held, in the same layout, so that scaling it is one contiguous pass."""
    obs_space = gym.spaces.Box(0, 255, (4, 64, 64), np.uint8)
    buffer = RolloutBuffer(4, 4, obs_space, gym.spaces.Box(-1, 1, (3,), np.float32), "cpu")
    assert buffer.obs.shape == (4, 4, 4, 64, 64) and buffer.obs.stride()[2:] == (1, 64 * 4, 4)
    buffer.obs[:] = torch.randint(0, 256, buffer.obs.shape, dtype=torch.uint8)
    minibatches = Minibatches(buffer, torch.zeros(4, 4), torch.zeros(4, 4), minibatch_size=8)
    minibatches.shuffle()
    shuffled = minibatches.shuffled[0]
    assert shuffled.dtype == torch.uint8 and shuffled.is_contiguous(memory_format=torch.channels_last)
    assert minibatches.frames.shape == (8, 4, 64, 64)
    (_, first), (_, second) = minibatches
    assert first[0] is second[0] is minibatches.frames
    assert torch.equal(second[0], NatureCNN.scale(minibatches.shuffled[0][8:]))
    vector = RolloutBuffer(4, 4, gym.spaces.Box(-1, 1, (4,), np.float32), gym.spaces.Discrete(2), "cpu")
    assert Minibatches(vector, torch.zeros(4, 4), torch.zeros(4, 4), minibatch_size=8).frames is None
