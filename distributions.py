"""The action distributions of ppo_clip.py's heads: π(·|s) for discrete actions (Categorical) and for continuous ones
(DiagGaussian, and gSDE's state-dependent noise through it). They give torch.distributions' values (tests/
test_distributions.py compares them) without its validation, wrapping and lazy properties, which cost more than the
arithmetic at these sizes (benchmarks/README.md). Their fields are tensors (and gSDE's noise function), so that
population.py can rebuild one from the tensors that vmap returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

LOG_SQRT_2PI = 0.5 * np.log(2 * np.pi)


@dataclass(eq=False)
class Categorical:
    """π(·|s) = softmax(logits), kept as its log-probabilities (one log-softmax, in from_logits)."""

    log_probs: torch.Tensor

    @classmethod
    def from_logits(cls, logits: torch.Tensor) -> Categorical:
        return cls(torch.log_softmax(logits, dim=-1))

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.multinomial(self.log_probs.exp(), 1, True, generator=generator).squeeze(-1)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        return self.log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> torch.Tensor:
        return -(self.log_probs.exp() * self.log_probs).sum(-1)

    @property
    def mode(self) -> torch.Tensor:
        return self.log_probs.argmax(-1)


@dataclass(eq=False)
class DiagGaussian:
    """N(μ, diag(σ²)) over the action dimensions, log-prob and entropy summed over them:

        log π(a|s) = Σ_j −(a_j − μ_j)² / (2σ_j²) − log σ_j − log √(2π)        H = Σ_j ½ + log √(2π) + log σ_j

    written out from log σ (from_log_std expands a state-independent log σ to every state).
    """

    mean: torch.Tensor
    log_std: torch.Tensor
    stddev: torch.Tensor
    noise: Callable[[], torch.Tensor] | None = None  # gSDE: each state's exploration noise z·W, not a fresh draw

    @classmethod
    def from_log_std(cls, mean: torch.Tensor, log_std: torch.Tensor, noise=None) -> DiagGaussian:
        log_std = log_std.expand_as(mean)
        return cls(mean, log_std, log_std.exp(), noise)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        with torch.no_grad():
            if self.noise is None:
                return torch.normal(self.mean, self.stddev, generator=generator)
            return self.mean + self.noise()

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        return (-((actions - self.mean) ** 2) / (2 * self.stddev**2) - self.log_std - LOG_SQRT_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (0.5 + LOG_SQRT_2PI + self.log_std).sum(-1)

    @property
    def mode(self) -> torch.Tensor:
        return self.mean
