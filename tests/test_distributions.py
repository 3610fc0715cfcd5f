"""The hand-written distributions compute what torch.distributions computes: values, samples and gradients."""

import pytest
import torch

from distributions import Categorical, DiagGaussian


def test_categorical_matches_torch():
    torch.manual_seed(0)
    logits = (3 * torch.randn(64, 5)).requires_grad_()
    actions = torch.randint(0, 5, (64,))
    ours, reference = Categorical.from_logits(logits), torch.distributions.Categorical(logits=logits)
    assert torch.allclose(ours.log_prob(actions), reference.log_prob(actions), atol=1e-6)
    assert torch.allclose(ours.entropy(), reference.entropy(), atol=1e-6)
    assert torch.equal(ours.mode, reference.mode)
    (grad_ours,) = torch.autograd.grad((ours.log_prob(actions) + 0.1 * ours.entropy()).sum(), logits)
    (grad_reference,) = torch.autograd.grad((reference.log_prob(actions) + 0.1 * reference.entropy()).sum(), logits)
    assert torch.allclose(grad_ours, grad_reference, atol=1e-6)


def test_categorical_samples_match_torch():
    logits = torch.randn(4096, 3)
    torch.manual_seed(1)
    ours = Categorical.from_logits(logits).sample()
    torch.manual_seed(1)
    reference = torch.distributions.Categorical(logits=logits).sample()
    assert (ours == reference).float().mean() > 0.999  # the same draws (softmax vs exp(log-softmax) may round apart)


@pytest.mark.parametrize("per_sample_std", [False, True])
def test_diag_gaussian_matches_torch(per_sample_std):
    torch.manual_seed(2)
    mean = torch.randn(64, 3, requires_grad=True)
    log_std = (0.5 * torch.randn(64, 3) if per_sample_std else 0.5 * torch.randn(3)).requires_grad_()
    actions = torch.randn(64, 3) * 2
    ours = DiagGaussian.from_log_std(mean, log_std)
    reference = torch.distributions.Independent(torch.distributions.Normal(mean, log_std.exp().expand_as(mean)), 1)
    assert torch.allclose(ours.log_prob(actions), reference.log_prob(actions), atol=1e-5)
    assert torch.allclose(ours.entropy(), reference.entropy(), atol=1e-5)
    assert ours.entropy().shape == (64,)
    loss_ours = (ours.log_prob(actions) - 0.3 * ours.entropy()).sum()
    loss_reference = (reference.log_prob(actions) - 0.3 * reference.entropy()).sum()
    for ours_grad, reference_grad in zip(torch.autograd.grad(loss_ours, (mean, log_std)),
                                         torch.autograd.grad(loss_reference, (mean, log_std)), strict=True):
        assert torch.allclose(ours_grad, reference_grad, atol=1e-4)
    torch.manual_seed(3)
    sample = ours.sample()
    torch.manual_seed(3)
    assert torch.equal(sample, reference.sample())
