"""N ActorCritics of ppo_clip.py as one, for population.py: their parameters stacked into one flat tensor, called
through the lecture's own ActorCritic and minibatch_loss with torch.func.vmap (functional_call over views of the flat
tensor), so that one batched operation does the work of N. StackedPolicy is the agent that ppo_clip's
collect_rollout and ppo_update see; MemberLoss and clip_member_grad_norms are the update's hooks for it.
"""

from __future__ import annotations

import copy
import dataclasses
import warnings

import torch
import torch.nn as nn
from torch.func import functional_call, stack_module_state, vmap

import distributions
import ppo_clip

# The gradients' views (StackedPolicy) have the strides of the parameters they belong to, which is what the update
# wants; autograd warns that a non-dense parameter's gradient "may impair performance" all the same.
warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")

# Each member's parameters are one row of a flat (N, L) tensor, L a multiple of FLAT_ALIGN. CPU kernels run
# vectors of 8-16 floats, unrolled, and the elements of a short remainder another way (fused Adam rounds them
# differently): with rows of such a length, a member's elements sit at the same vector lanes whatever N is, and none
# is ever in a remainder, so its arithmetic is the same in any population.
FLAT_ALIGN = 256


class PolicyStep(nn.Module):
    """What the rollout needs of one member's ActorCritic at a step, as tensors (what vmap returns): π(·|s) as its
    distribution's tensor fields, gSDE's noise z·W (drawn inside the call, where the member's noise matrices are the
    module's), and V(s)."""

    def __init__(self, agent: ppo_clip.ActorCritic):
        super().__init__()
        self.agent = agent

    def forward(self, obs):
        dist, values = self.agent(obs)
        tensors = {field.name: getattr(dist, field.name) for field in dataclasses.fields(dist)
                   if isinstance(getattr(dist, field.name), torch.Tensor)}
        noise = dist.noise() if getattr(dist, "noise", None) is not None else torch.zeros(())
        return tensors, noise, values


class MemberDistributions:
    """The members' π(·|s) at a rollout step, as collect_rollout uses a distribution: the lecture's distribution
    over the stacked tensors (N, num_envs, ...), its samples each member's own draw, flat over the N·num_envs envs."""

    def __init__(self, dist, generators: list[torch.Generator], gsde: bool):
        self.dist, self.generators, self.gsde = dist, generators, gsde

    def sample(self) -> torch.Tensor:
        if self.gsde:  # a = μ(s) + z·W, W drawn at reset_noise: nothing more to draw
            return self.dist.sample().flatten(0, 1)
        tensors = [field.name for field in dataclasses.fields(self.dist) if field.name != "noise"]
        return torch.stack([dataclasses.replace(self.dist, **{name: getattr(self.dist, name)[i] for name in tensors})
                            .sample(generator) for i, generator in enumerate(self.generators)]).flatten(0, 1)

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        return self.dist.log_prob(actions.view(len(self.generators), -1, *actions.shape[1:])).flatten()


class StackedPolicy:
    """N ActorCritics as one flat parameter tensor, called through the lecture's ActorCritic (vmapped
    functional_call over views of it shaped as each parameter, stacked). It is the agent of ppo_clip's
    collect_rollout and ppo_update for all members at once: observations arrive flat, N·num_envs rows, member i's
    envs at rows i·num_envs to (i+1)·num_envs − 1."""

    def __init__(self, agents: list[ppo_clip.ActorCritic], generators: list[torch.Generator], envs_per_member: int):
        self.template = copy.deepcopy(agents[0]).to("meta")
        self.action_head = self.template.action_head
        self.generators, self.envs_per_member = generators, envs_per_member
        params, self.buffers = stack_module_state(agents)
        self.layout, offset = {}, 0  # name → (first column, shape)
        for name, tensor in params.items():
            self.layout[name] = (offset, tensor.shape[1:])
            offset += tensor[0].numel()
        self.flat = torch.zeros(len(agents), -(-offset // FLAT_ALIGN) * FLAT_ALIGN, device=params[name].device)
        with torch.no_grad():
            for name, tensor in params.items():
                self.param_view(self.flat, name).copy_(tensor)
        # The parameters autograd sees are views of the flat tensor, their gradients views of one flat gradient that
        # backward accumulates into in place: one Adam step and one norm per row then cover them all. (A graph that
        # sliced a flat leaf would zero-fill a gradient of the flat tensor's size for every parameter.)
        self.flat.grad = torch.zeros_like(self.flat)
        self.params = {}
        for name in self.layout:
            self.params[name] = self.param_view(self.flat, name).requires_grad_()
            self.params[name].grad = self.param_view(self.flat.grad, name)
        self.gsde = isinstance(agents[0].action_head, ppo_clip.GSDEHead)
        self.policy_step = PolicyStep(self.template)
        self.forward = vmap(self.member_forward)
        self.envs = self.last_obs = None  # MemberEnvs, and the observations of the last call (for value())

    def param_view(self, flat: torch.Tensor, name: str) -> torch.Tensor:
        """Parameter `name` of every member (or of one, for a 1-d row), a view into `flat` (parameters, gradients
        or Adam's moments)."""
        first, shape = self.layout[name]
        return flat[..., first:first + shape.numel()].view(*flat.shape[:-1], *shape)

    def parameters(self) -> list[torch.Tensor]:
        return [self.flat]  # what ppo_clip.make_optimizer's Adam steps: N Adams, as Adam works element by element

    def zero_grad(self) -> None:
        self.flat.grad.zero_()  # in place: the flat gradient stays the memory the parameters' gradients view

    def member_forward(self, params, buffers, obs):
        return functional_call(self.policy_step, (params, buffers), (obs,))

    def __call__(self, obs: torch.Tensor) -> tuple[MemberDistributions, torch.Tensor]:
        """The members' distributions and values (flat, N·num_envs) for observations of all members' envs."""
        self.last_obs = obs
        params = {f"agent.{name}": value for name, value in self.params.items()}
        buffers = {f"agent.{name}": value for name, value in self.buffers.items()}
        tensors, noise, values = self.forward(params, buffers, obs.view(len(self.generators), -1, *obs.shape[1:]))
        if "stddev" in tensors:
            dist = distributions.DiagGaussian(**tensors, noise=(lambda: noise) if self.gsde else None)
        else:
            dist = distributions.Categorical(**tensors)
        return MemberDistributions(dist, self.generators, self.gsde), values.flatten()

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(s) of all members' envs, or of the final observations of the last step's truncated episodes: those are
        computed in the population's full shape too (batched products round by shape), beside the last step's."""
        if len(obs) == len(self.last_obs):
            return self(obs)[1]
        full = self.last_obs.clone()
        full[self.envs.truncated] = obs
        return self(full)[1][self.envs.truncated]

    def reset_noise(self, num_envs: int) -> None:
        """gSDE: new exploration matrices, each member's from its own generator."""
        if self.gsde:
            log_std = self.params["action_head.log_std"]
            self.buffers["action_head.exploration_matrices"] = torch.stack([
                ppo_clip.GSDEHead.draw_exploration_matrices(log_std[i], self.envs_per_member, generator)
                for i, generator in enumerate(self.generators)])

    def member_loss(self, params, buffers, obs, actions, old_logprobs, advantages, returns, clip_range, vf_coef,
                    ent_coef):
        """ppo_clip.minibatch_loss of one member (vmapped over the population by MemberLoss)."""
        def agent(member_obs):
            return functional_call(self.template, (params, buffers), (member_obs,))

        return ppo_clip.minibatch_loss(agent, obs, actions, old_logprobs, advantages, returns, clip_range, vf_coef,
                                       ent_coef)

    def copy_to(self, agents: list[ppo_clip.ActorCritic]) -> None:
        with torch.no_grad():
            for i, agent in enumerate(agents):
                for name, tensor in agent.named_parameters():
                    tensor.copy_(self.param_view(self.flat[i], name))


class MemberLoss:
    """ppo_update's loss_function for a population: minibatch_loss vmapped over the members (each its own advantage
    normalisation and ε_t), summed, as member i's loss depends on its own parameters only. With --compile, the
    vmapped loss is compiled for its fixed shapes; ε_t is a tensor input, not a constant."""

    def __init__(self, policy: StackedPolicy, compile_loss: bool):
        self.loss = vmap(policy.member_loss, in_dims=(0,) * 8 + (None, None))
        self.loss = torch.compile(self.loss, dynamic=False) if compile_loss else self.loss
        self.clip_ranges, self.clip_tensor = None, None

    def __call__(self, agent: StackedPolicy, obs, actions, old_logprobs, advantages, returns, clip_range: list,
                 vf_coef: float, ent_coef: float):
        if clip_range != self.clip_ranges:  # the members' ε_t, a tensor made once per update
            self.clip_ranges, self.clip_tensor = clip_range, torch.tensor(clip_range, device=agent.flat.device)
        loss, ratio, log_ratio, logged = self.loss(agent.params, agent.buffers, obs, actions, old_logprobs,
                                                   advantages, returns, self.clip_tensor, vf_coef, ent_coef)
        return loss.sum(), ratio, log_ratio, logged


def clip_grad_norms_(flat: torch.Tensor, max_norm: float) -> torch.Tensor:
    """nn.utils.clip_grad_norm_ of each member apart (a row of the flat parameters): its gradients scaled by
    min(1, max_norm / (‖g‖ + 1e-6)), ‖g‖ the 2-norm of the member's gradients. Returns the members' norms."""
    norms = flat.grad.norm(dim=1)
    flat.grad.mul_((max_norm / (norms + 1e-6)).clamp(max=1.0).unsqueeze(1))
    return norms


def clip_member_grad_norms(agent: StackedPolicy, max_norm: float) -> None:
    """ppo_update's clip_gradients for a population: each member's gradients clipped to its own norm."""
    clip_grad_norms_(agent.flat, max_norm)
