"""PPO-Clip with a time-dependent clipping range ε_t, in one file.

    L(θ) = E[ min( r·Â, clip(r, 1 − ε_k, 1 + ε_k)·Â ) ],     r = π_θ(a|s) / π_θold(a|s)

ε_k is held fixed during update k and recomputed before it by one of five strategies (schedules.py): constant,
linear, exponential, zshape, movavg. The surrogate is `clipped_surrogate()` in section 5; training_loop() at the end
puts the pieces together. The method and the study's settings: docs/method.md.

The file reads top to bottom:
    1. Args             every setting, its default and its --help line; the study's tasks override the defaults
    2. networks         separate policy and value MLPs (or a Nature-CNN); categorical, Gaussian or gSDE actions
    3. rollout          n_envs × n_steps transitions from a SAME_STEP vector env, with truncation bootstrapping
    4. advantages       GAE(γ, λ)
    5. the objective    the clipped surrogate with ε_t, and the loss of one minibatch
    6. update           K epochs of minibatch Adam on the loss
    7. training loop    rollout → ε_t → learning rate → GAE → update → movavg's observation → logging
The run machinery (run directory, checkpoints, resume, Ctrl-C, evaluation) is runs.py, the flags and the order of a
run's settings configuration.py, the tasks tasks.py, the environments and their wrappers envs.py, the action
distributions distributions.py. population.py trains many runs at once through this file's own training_loop.

Train CartPole with the study's settings (python ppo_clip.py --help lists every flag):  python ppo_clip.py
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import configuration
import envs
import runs
import tasks
from configuration import sde_sample_freq, setting
from distributions import Categorical, DiagGaussian
from schedules import FLOOR, SCHEDULES, clip_end_help, make_clip_schedule

# ==== 1. Args ==================================================================================================

# --clip-feed → the statistic of ppo_update that movavg's window receives after each update.
CLIP_FEEDS = {"last-minibatch": "losses/ratio_deviation_last_minibatch", "last-epoch": "losses/ratio_deviation"}
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}  # --activation → the hidden layers' nonlinearity
TASK, PPO, MODEL = "task and clipping strategy", "PPO hyperparameters", "networks and observations"


@dataclass
class Args(configuration.RunOptions):
    """Every setting of a run, with its default and its --help line: the field num_envs is the flag --num-envs. The
    study's tasks replace the defaults with theirs (tasks.STUDY_SETTINGS); the defaults are Stable-Baselines3's PPO,
    for any other gymnasium environment. How to run it (run directory, evaluation, device): RunOptions."""

    env_id: str = setting(TASK, "CartPole-v1", "gymnasium id; the tasks listed below get their settings")
    clip_schedule: str = setting(TASK, "constant", "how ε changes during training", choices=SCHEDULES)
    clip_init: float = setting(TASK, 0.2, "initial clip range ε0", low=0, low_open=True)
    clip_end: float | None = setting(TASK, None, clip_end_help, low=0)  # its help names each strategy's default
    clip_alpha: float = setting(TASK, 0.99, "exponential: α per 1% of training", low=0, high=1, low_open=True)
    clip_window: int = setting(TASK, 5, "movavg: window length n", low=1)
    clip_lower: float | None = setting(TASK, None, f"movavg: lower bound ε_lb (default: {FLOOR})", low=0)
    clip_upper: float | None = setting(TASK, None, "movavg: upper bound ε_ub (default: ε0)", low=0)
    clip_feed: Literal[tuple(CLIP_FEEDS)] = setting(TASK, "last-minibatch", "movavg: mean |r - 1| fed to the window "
                                                    "after an update: over its last minibatch (authors' code) or epoch")
    truncation_bootstrap: bool = setting(TASK, True, "bootstrap a time limit from V(final obs); --no-truncation-"
                                         "bootstrap: as a termination, as the study's SB3 (< 1.4.0) did, in run "
                                         f"directories ending in {runs.NO_BOOTSTRAP_SUFFIX}")
    seed: int = setting(TASK, 1, "seeds torch and the environments", low=0)
    settings: Literal[("study", *tasks.NAMED_SETTINGS)] = setting(TASK, "study", "the task's settings: the study's "
                                                                 "(below), or other named ones (tasks.NAMED_SETTINGS)")
    env_backend: Literal["gymnasium", "envpool"] = setting(TASK, "gymnasium", "envpool: EnvPool's C++ vector env "
                                                           f"(envs.ENVPOOL_TASKS), in directories ending in "
                                                           f"{runs.ENVPOOL_SUFFIX}")

    total_timesteps: int = setting(PPO, 1_000_000, "budget T in env steps, all envs", low=1)
    num_envs: int = setting(PPO, 8, "parallel environments", low=1)
    num_steps: int = setting(PPO, 2048, "steps per env per rollout", low=1)
    minibatch_size: int = setting(PPO, 64, "samples per gradient step", low=1)
    update_epochs: int = setting(PPO, 10, "epochs K over each rollout", low=1)
    learning_rate: float = setting(PPO, 3e-4, "Adam step size", low=0, low_open=True)
    lr_schedule: Literal["constant", "linear"] = setting(PPO, "constant", "linear: decays to 0 with t/T")
    gamma: float = setting(PPO, 0.99, "discount γ", low=0, high=1)
    gae_lambda: float = setting(PPO, 0.95, "GAE λ", low=0, high=1)
    ent_coef: float = setting(PPO, 0.0, "entropy bonus coefficient c_e", low=0)
    vf_coef: float = setting(PPO, 0.5, "value loss coefficient c_v", low=0)
    max_grad_norm: float = setting(PPO, 0.5, "global gradient-norm clip", low=0, low_open=True)

    net_arch: list[int] = setting(MODEL, [64, 64], "hidden layers of the policy and value MLPs")
    activation: Literal[tuple(ACTIVATIONS)] = setting(MODEL, "tanh", "hidden activation")
    ortho_init: bool = setting(MODEL, True, "orthogonal initialisation")
    log_std_init: float = setting(MODEL, 0.0, "initial log std of Gaussian actions (or of gSDE's noise weights)")
    use_sde: bool = setting(MODEL, False, "generalized state-dependent exploration (gSDE), not the diagonal Gaussian")
    sde_sample_freq: int = setting(MODEL, -1, "gSDE: new noise every N steps; -1: per rollout", parser=sde_sample_freq)
    max_episode_steps: int | None = setting(MODEL, None, "episode time limit (default: the env's)", low=1)
    pixels: bool = setting(MODEL, False, "RGB observations: 64x64, grayscale, 4 stacked frames, Nature-CNN")
    normalize: bool = setting(MODEL, False, "running observation normalisation and reward scaling")
    time_feature: bool = setting(MODEL, False, "append the remaining-time feature 1 - k/K to observations")


# ==== 2. Networks: a feature extractor, separate policy and value MLPs, and a swappable action head ============


def layer_init(layer: nn.Module, gain: float, ortho_init: bool) -> nn.Module:
    """Orthogonal weights with the given gain and zero bias (SB3 / CleanRL), or torch's default init."""
    if ortho_init:
        nn.init.orthogonal_(layer.weight, gain)
        nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, hidden: list[int], activation: str, ortho_init: bool) -> nn.Sequential:
    """Hidden layers only (none: the identity); the heads that read the last layer's features are separate."""
    layers, last = [], in_dim
    for size in hidden:
        layers += [layer_init(nn.Linear(last, size), np.sqrt(2), ortho_init), ACTIVATIONS[activation]()]
        last = size
    return nn.Sequential(*layers)


class NatureCNN(nn.Module):
    """The DQN network of Mnih et al. (2015): conv 32 8×8/4, 64 4×4/2, 64 3×3/1, then fc 512, all ReLU. It reads
    uint8 frames (N, C, H, W) and scales them to [0, 1] itself, so that rollouts store bytes, not floats."""

    def __init__(self, observation_space: gym.spaces.Box, ortho_init: bool, features_dim: int = 512):
        super().__init__()
        channels = observation_space.shape[0]
        self.cnn = nn.Sequential(
            layer_init(nn.Conv2d(channels, 32, 8, stride=4), np.sqrt(2), ortho_init), nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2), np.sqrt(2), ortho_init), nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1), np.sqrt(2), ortho_init), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat_dim = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(layer_init(nn.Linear(flat_dim, features_dim), np.sqrt(2), ortho_init), nn.ReLU())
        self.features_dim = features_dim
        # Channels-last (NHWC) layout: the same convolutions, which oneDNN computes faster on CPUs (~20% per step).
        self.cnn.to(memory_format=torch.channels_last)

    @staticmethod
    def scale(obs: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """uint8 frames to float32 in [0, 1], channels-last, into `out` if given (Minibatches reuses one minibatch
        of floats, so that the update allocates no frames): a cast, then a divide in place."""
        out = torch.empty(obs.shape, device=obs.device, memory_format=torch.channels_last) if out is None else out
        return out.copy_(obs).div_(255.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        frames = self.scale(obs) if obs.dtype == torch.uint8 else obs
        return self.linear(self.cnn(frames))


class CategoricalHead(nn.Module):
    """Discrete actions: π(·|s) = Categorical(softmax(W·z + b))."""

    def __init__(self, latent_dim: int, num_actions: int, ortho_init: bool):
        super().__init__()
        self.logits = layer_init(nn.Linear(latent_dim, num_actions), 0.01, ortho_init)

    def forward(self, latent):
        return Categorical.from_logits(self.logits(latent))


class DiagGaussianHead(nn.Module):
    """Continuous actions: π(·|s) = N(μ(s), diag(σ²)) with a state-independent learned log σ (init log_std_init)."""

    def __init__(self, latent_dim: int, action_dim: int, ortho_init: bool, log_std_init: float):
        super().__init__()
        self.mean = layer_init(nn.Linear(latent_dim, action_dim), 0.01, ortho_init)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))

    def forward(self, latent):
        return DiagGaussian.from_log_std(self.mean(latent), self.log_std)


class GSDEHead(nn.Module):
    """Generalized state-dependent exploration (Raffin et al. 2021), as Stable-Baselines3 implements it. The noise
    is linear in the policy's last hidden features z (detached): z·W, W ~ N(0, σ²) of shape (latent_dim,
    action_dim), one W per env, held for `sde_sample_freq` steps; σ = exp(log_std) is learned. Given s, a = μ(s) + z·W
    has independent components of variance Σ_i z_i²·σ_ij²:  π(a|s) = N(μ(s), diag((z²)·σ²)), plus 1e-6 on the
    variance (as SB3) so that all-zero ReLU features cannot make it degenerate."""

    def __init__(self, latent_dim: int, action_dim: int, ortho_init: bool, log_std_init: float):
        super().__init__()
        self.mean = layer_init(nn.Linear(latent_dim, action_dim), 0.01, ortho_init)
        self.log_std = nn.Parameter(torch.full((latent_dim, action_dim), float(log_std_init)))
        self.register_buffer("exploration_matrices", torch.zeros(1, latent_dim, action_dim), persistent=False)

    def reset_noise(self, num_envs: int) -> None:
        self.exploration_matrices = self.draw_exploration_matrices(self.log_std, num_envs)

    @staticmethod
    def draw_exploration_matrices(log_std, num_envs: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """A fresh W ~ N(0, σ²) for each of `num_envs` envs."""
        std = log_std.detach().exp()
        return torch.normal(torch.zeros(num_envs, *std.shape, device=std.device), std, generator=generator)

    def forward(self, latent):
        features = latent.detach()  # the noise does not train the features (SB3's learn_features=False)
        variance = (features**2) @ (self.log_std.exp() ** 2)
        return DiagGaussian.from_log_std(self.mean(latent), 0.5 * torch.log(variance + 1e-6),
                                         lambda: self.noise(features))

    def noise(self, features: torch.Tensor) -> torch.Tensor:
        """z·W_i for each state, with the noise matrix W_i of the env that produced it (not a fresh draw: the same
        state gets the same perturbation until W is resampled)."""
        if features.shape[0] != self.exploration_matrices.shape[0]:
            raise RuntimeError(f"gSDE holds noise for {self.exploration_matrices.shape[0]} envs, got a batch of "
                               f"{features.shape[0]} states: call reset_noise(num_envs) first")
        return torch.bmm(features.unsqueeze(1), self.exploration_matrices).squeeze(1)


class ActorCritic(nn.Module):
    """π_θ(a|s) and V_φ(s): a feature extractor, then separate policy and value MLPs and their heads. Vector
    observations are their own features (no shared layers, as SB3's MlpPolicy); images go through a Nature-CNN whose
    features both heads share (as SB3's CnnPolicy)."""

    def __init__(self, observation_space, action_space, net_arch, activation, ortho_init, log_std_init,
                 use_sde=False):
        super().__init__()
        if len(observation_space.shape) == 3:
            self.features = NatureCNN(observation_space, ortho_init)
            features_dim = self.features.features_dim
        else:
            self.features, features_dim = nn.Identity(), observation_space.shape[0]
        latent_dim = net_arch[-1] if net_arch else features_dim
        self.policy_net = mlp(features_dim, net_arch, activation, ortho_init)
        self.value_net = mlp(features_dim, net_arch, activation, ortho_init)
        self.value_head = layer_init(nn.Linear(latent_dim, 1), 1.0, ortho_init)
        if isinstance(action_space, gym.spaces.Discrete):
            self.action_head = CategoricalHead(latent_dim, int(action_space.n), ortho_init)
        elif use_sde:
            self.action_head = GSDEHead(latent_dim, action_space.shape[0], ortho_init, log_std_init)
        else:
            self.action_head = DiagGaussianHead(latent_dim, action_space.shape[0], ortho_init, log_std_init)

    def forward(self, obs: torch.Tensor) -> tuple[Categorical | DiagGaussian, torch.Tensor]:
        """π(·|s) and V(s), computing the (possibly shared) features once."""
        features = self.features(obs)
        return self.action_head(self.policy_net(features)), self.value_head(self.value_net(features)).squeeze(-1)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_head(self.value_net(self.features(obs))).squeeze(-1)

    def reset_noise(self, num_envs: int) -> None:
        """gSDE: new exploration matrices; the other heads draw fresh noise at every step anyway."""
        if isinstance(self.action_head, GSDEHead):
            self.action_head.reset_noise(num_envs)


def make_agent(args: Args, observation_space, action_space, device) -> ActorCritic:
    return ActorCritic(observation_space, action_space, args.net_arch, args.activation, args.ortho_init,
                       args.log_std_init, args.use_sde).to(device)


def make_optimizer(agent: ActorCritic, args: Args) -> torch.optim.Adam:
    """Adam with eps 1e-5, as Stable-Baselines3. fused: one kernel for the whole parameter update instead of a loop
    over tensors (the same arithmetic)."""
    return torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)


def learning_rate_at(args: Args, global_step: int) -> float:
    """The learning rate: constant, or decayed linearly to 0 with the same progress t/T as ε."""
    decay = max(1.0 - global_step / args.total_timesteps, 0.0) if args.lr_schedule == "linear" else 1.0
    return args.learning_rate * decay

# ==== 3. Rollout ===============================================================================================


class RolloutBuffer:
    """One rollout, every tensor of shape (num_steps, num_envs, ...).

    `final_values[t, i]` is V(final obs) where env i's episode was truncated (time limit) at step t, and 0 elsewhere:
    a truncated episode did not end, so its return is bootstrapped; a terminated one is worth 0 after its end.
    """

    def __init__(self, num_steps, num_envs, observation_space, action_space, device):
        def zeros(*shape, dtype=torch.float32):
            return torch.zeros((num_steps, num_envs, *shape), dtype=dtype, device=device)

        discrete = isinstance(action_space, gym.spaces.Discrete)
        obs_dtype, shape = envs.obs_dtype(observation_space.dtype), observation_space.shape
        # Frames (C, H, W) are held channels-last, H·W·C in memory, the CNN's layout: a minibatch's scale is one pass.
        self.obs = (zeros(*shape[1:], shape[0], dtype=obs_dtype).permute(0, 1, 4, 2, 3) if len(shape) == 3
                    else zeros(*shape, dtype=obs_dtype))
        self.actions = zeros(dtype=torch.long) if discrete else zeros(*action_space.shape)
        self.logprobs, self.rewards, self.dones, self.values, self.final_values = (zeros() for _ in range(5))
        self.last_values = torch.zeros(num_envs, device=device)  # V(s) of the observation after the last step


def collect_rollout(vec_env, agent, buffer: RolloutBuffer, next_obs: torch.Tensor, global_step: int, device,
                    sde_sample_freq: int = -1, truncation_bootstrap: bool = True):
    """Fill `buffer` with num_steps steps of every env. Returns the next observation and the finished episodes,
    (global_step at their end, raw return, length).

    With SAME_STEP autoreset every step is a real transition: the observation returned for an env whose episode
    just ended is already the first of its next episode, and the ended episode's last observation is in
    infos["final_obs"], to bootstrap a truncation from (unless `truncation_bootstrap` is False, as the study's
    SB3 < 1.4.0 ran). gSDE's noise is drawn at the rollout's start and every `sde_sample_freq` steps (-1: never again).
    """
    num_steps, num_envs = buffer.rewards.shape
    episodes = []
    buffer.final_values.zero_()
    for step in range(num_steps):
        if step == 0 or (sde_sample_freq > 0 and step % sde_sample_freq == 0):
            agent.reset_noise(num_envs)
        global_step += num_envs
        with torch.inference_mode():  # no autograd bookkeeping at all (cheaper than no_grad for small batches)
            dist, values = agent(next_obs)
            actions = dist.sample()
            buffer.obs[step] = next_obs
            buffer.actions[step] = actions
            buffer.logprobs[step] = dist.log_prob(actions)
            buffer.values[step] = values

        obs, rewards, terminations, truncations, infos = vec_env.step(
            envs.env_actions(actions, vec_env.single_action_space))
        buffer.rewards[step] = torch.as_tensor(rewards, dtype=torch.float32, device=device)
        buffer.dones[step] = torch.as_tensor(terminations | truncations, dtype=torch.float32, device=device)
        truncated = np.flatnonzero(truncations & ~terminations)  # a termination wins when both are set
        if truncation_bootstrap and len(truncated):
            final_obs = envs.obs_to_tensor(np.stack(infos["final_obs"][truncated]), device)
            with torch.inference_mode():
                buffer.final_values[step, truncated] = agent.value(final_obs)
        episodes += [(global_step, ret, length) for _, ret, length in envs.finished_episodes(infos)]
        next_obs = envs.obs_to_tensor(obs, device)

    with torch.inference_mode():
        buffer.last_values[:] = agent.value(next_obs)
    return next_obs, episodes


# ==== 4. Advantages: GAE(γ, λ) =================================================================================


def compute_gae(rewards, values, next_values, dones, gamma: float, gae_lambda: float):
    """Generalised advantage estimation (Schulman et al. 2016), over tensors of shape (num_steps, num_envs).

        δ_t = r_t + γ·V(s_{t+1}) − V(s_t)                 next_values[t] = V(s_{t+1}), the true next state's value
        Â_t = δ_t + γλ·(1 − done_t)·Â_{t+1}               an episode end stops the sum
        returns_t = Â_t + V(s_t)                          the value targets (TD(λ) returns)
    """
    # The recursion runs backwards one step at a time over num_envs numbers: on numpy arrays, where such a small
    # operation costs about a microsecond, not several as a torch op does (the same float32 arithmetic).
    r, v, next_v, d = (tensor.cpu().numpy() for tensor in (rewards, values, next_values, dones))
    advantages = np.zeros_like(r)
    next_advantage = np.zeros_like(r[0])
    for t in reversed(range(r.shape[0])):
        delta = r[t] + gamma * next_v[t] - v[t]
        next_advantage = delta + gamma * gae_lambda * (1.0 - d[t]) * next_advantage
        advantages[t] = next_advantage
    advantages = torch.from_numpy(advantages).to(rewards.device)
    return advantages, advantages + values


def bootstrap_values(buffer: RolloutBuffer) -> torch.Tensor:
    """V(s_{t+1}) for every step: the next step's value within an episode, V(final obs) after a truncation,
    0 after a termination (`final_values` holds both), and the value after the rollout for its last step."""
    following = torch.cat([buffer.values[1:], buffer.last_values.unsqueeze(0)])
    return torch.where(buffer.dones.bool(), buffer.final_values, following)


# ==== 5. The ε_t objective =====================================================================================


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip_range: float | torch.Tensor) -> torch.Tensor:
    """The PPO-Clip objective per sample, with this update's ε_t (the article's Eq. 4; Schulman et al. 2017, Eq. 7):

        min( r·Â, clip(r, 1 − ε_t, 1 + ε_t)·Â )

    The min makes it a pessimistic bound: once r has moved past 1 ± ε_t in the direction that Â rewards, the
    clipped term is the smaller one and its gradient is zero, so the update stops pushing r further.
    """
    return torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - clip_range, 1.0 + clip_range) * advantages)


LOGGED = ("policy_loss", "value_loss", "entropy", "action_std")  # what minibatch_loss returns to be logged


def minibatch_loss(agent, obs, actions, old_logprobs, advantages, returns, clip_range, vf_coef: float,
                   ent_coef: float):
    """The loss of one minibatch,  −L(θ) + c_v·MSE(V, returns) − c_e·entropy  (Schulman et al. 2017, Eq. 9).

    Returns (loss, ratio, log_ratio, logged): logged holds the 0-dim tensors LOGGED (action_std: 0 for discrete
    actions), detached.
    """
    dist, values = agent(obs)
    log_ratio = dist.log_prob(actions) - old_logprobs
    ratio = log_ratio.exp()  # r = π_θ(a|s) / π_θold(a|s)
    if len(advantages) > 1:  # normalised per minibatch, as Stable-Baselines3 does
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

    policy_loss = -clipped_surrogate(ratio, advantages, clip_range).mean()
    value_loss = F.mse_loss(values, returns)
    entropy = dist.entropy().mean()
    loss = policy_loss + vf_coef * value_loss - ent_coef * entropy
    action_std = dist.stddev.mean() if isinstance(dist, DiagGaussian) else entropy.new_zeros(())
    logged = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy, "action_std": action_std}
    return loss, ratio, log_ratio, {name: value.detach() for name, value in logged.items()}


# ==== 6. Update ================================================================================================


class UpdateStatistics:
    """What ppo_update logs, kept in tensors allocated once and read out at its end (an .item() per minibatch costs more
    than some of a step's arithmetic): each minibatch's r, at the `part` it trained on, and its LOGGED values."""

    def __init__(self, epochs: int, batch_size: int, minibatch_size: int, device):
        self.ratios = torch.empty(epochs, batch_size, device=device)  # r of every sample, as it was trained on
        self.log_ratios = torch.empty_like(self.ratios)
        self.logged = torch.empty(epochs * (batch_size // minibatch_size), len(LOGGED), device=device)
        self.minibatch_size, self.minibatches = minibatch_size, 0

    def add(self, epoch: int, part: slice, ratio, log_ratio, logged: dict) -> None:
        self.ratios[epoch, part], self.log_ratios[epoch, part] = ratio.detach(), log_ratio.detach()
        self.logged[self.minibatches] = torch.stack([logged[name] for name in LOGGED])
        self.minibatches += 1

    def summary(self, clip_range: float, continuous: bool) -> dict:
        """TensorBoard tags and values: the losses' means over the minibatches (of M samples each); movavg's feed, mean
        |r − 1| before clipping, over the last epoch and minibatch; policy/action_std: the action noise's mean std."""
        mean, ratios = dict(zip(LOGGED, self.logged.mean(0).tolist(), strict=True)), self.ratios
        return {
            **{f"losses/{name}": mean[name] for name in ("policy_loss", "value_loss", "entropy")},
            "losses/approx_kl": ((ratios - 1.0) - self.log_ratios).mean().item(),  # KL(old‖new), estimator k3
            "losses/clipfrac": ((ratios - 1.0).abs() > clip_range).float().mean().item(),
            "losses/ratio_deviation": (ratios[-1] - 1.0).abs().mean().item(),
            "losses/ratio_deviation_last_minibatch": (ratios[-1, -self.minibatch_size:] - 1.0).abs().mean().item(),
            **({"policy/action_std": mean["action_std"]} if continuous else {}),
        }


class Minibatches:
    """A rollout as one batch of samples (obs, actions, old log-probs, advantages, returns), one per env step, cut
    into minibatches of size M after each epoch's shuffle. Frames stay uint8 through the shuffle (a quarter of the
    bytes to move) and each minibatch's are scaled into the same floats, so the update allocates no frames.
    (population.py's MemberMinibatches: a member axis before the batch, a shuffle each.)"""

    def __init__(self, buffer: RolloutBuffer, advantages, returns, minibatch_size: int):
        obs = buffer.obs.flatten(0, 1)
        self.samples = (obs, buffer.actions.flatten(0, 1), buffer.logprobs.flatten(0, 1), advantages.flatten(),
                        returns.flatten())
        self.values, self.returns = buffer.values.flatten(), self.samples[4]  # for the critic's explained variance
        self.batch_size, self.minibatch_size = len(obs), minibatch_size
        self.shuffled = [torch.empty_like(tensor) for tensor in self.samples]
        self.frames = (torch.empty((minibatch_size, *obs.shape[1:]), device=obs.device,
                                   memory_format=torch.channels_last) if obs.dtype == torch.uint8 else None)

    def shuffle(self) -> None:
        """A new random order, into the same memory every epoch: the minibatches are then slices, not gathers."""
        permutation = torch.randperm(self.batch_size, device=self.values.device)
        for tensor, shuffled in zip(self.samples, self.shuffled, strict=True):
            torch.index_select(tensor, 0, permutation, out=shuffled)

    def parts(self):
        """Each minibatch's slice of the shuffled batch."""
        for minibatch in range(self.batch_size // self.minibatch_size):
            yield slice(minibatch * self.minibatch_size, (minibatch + 1) * self.minibatch_size)

    def __iter__(self):
        """(part, minibatch) of each minibatch: its slice, and its tensors."""
        for part in self.parts():
            obs, *rest = (tensor[part] for tensor in self.shuffled)
            yield part, [obs if self.frames is None else NatureCNN.scale(obs, out=self.frames), *rest]

    def statistics(self, epochs: int) -> UpdateStatistics:
        return UpdateStatistics(epochs, self.batch_size, self.minibatch_size, self.values.device)

    def explained_variance(self) -> float:
        return runs.explained_variance(self.values, self.returns)


def clip_grad_norm(agent: ActorCritic, max_norm: float) -> None:
    """The global gradient-norm clip: all gradients scaled by min(1, max_norm / ‖g‖)."""
    nn.utils.clip_grad_norm_(agent.parameters(), max_norm)


def ppo_update(agent, optimizer, buffer: RolloutBuffer, advantages, returns, clip_range, args: Args,
               loss_function=minibatch_loss, make_minibatches=Minibatches, clip_gradients=clip_grad_norm) -> dict:
    """K epochs over shuffled minibatches of size M, one gradient step on `loss_function` each (minibatch_loss, or
    its runs.compiled version). Returns the update's statistics (UpdateStatistics.summary) and the critic's
    explained variance. population.py passes its own minibatches (a member axis, a permutation per member), loss
    (minibatch_loss vmapped over the members) and gradient clip (one norm per member)."""
    minibatches = make_minibatches(buffer, advantages, returns, args.minibatch_size)
    statistics = minibatches.statistics(args.update_epochs)
    settings = {"clip_range": clip_range, "vf_coef": args.vf_coef, "ent_coef": args.ent_coef}
    for epoch in range(args.update_epochs):
        minibatches.shuffle()
        for part, minibatch in minibatches:
            loss, ratio, log_ratio, logged = loss_function(agent, *minibatch, **settings)
            agent.zero_grad()  # all the gradients Adam steps
            loss.backward()
            clip_gradients(agent, args.max_grad_norm)
            optimizer.step()
            statistics.add(epoch, part, ratio, log_ratio, logged)
    stats = statistics.summary(clip_range, continuous=isinstance(agent.action_head, (DiagGaussianHead, GSDEHead)))
    return {**stats, "losses/explained_variance": minibatches.explained_variance()}


# ==== 7. Training loop =========================================================================================


def train(args: Args, run: runs.Run) -> dict:
    """PPO-Clip with ε_t on `args.env_id`, logged, checkpointed and resumable through `run`. Returns the final
    checkpoint (runs.Run.finish)."""
    device = runs.resolve_device(args.device)
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    vec_env = envs.make_vec_env(args, args.num_envs, args.vector_env, run.sub_envs)
    agent = make_agent(args, vec_env.single_observation_space, vec_env.single_action_space, device)
    optimizer = make_optimizer(agent, args)
    schedule = make_clip_schedule(args)
    loss_function = runs.compiled(minibatch_loss) if args.compile else minibatch_loss
    buffer = RolloutBuffer(args.num_steps, args.num_envs, vec_env.single_observation_space,
                           vec_env.single_action_space, device)

    # A new run resets the envs; a resumed one continues from its checkpoint. Either way `with` closes the envs and
    # the logs, and Ctrl-C (or SIGTERM) ends the loop after the iteration under way.
    total_steps = num_iterations(args) * args.num_envs * args.num_steps
    with run.start(vec_env, agent, optimizer, schedule, device, total_steps) as start:
        return training_loop(args, run, vec_env, agent, optimizer, schedule, buffer, start, loss_function)


def num_iterations(args: Args) -> int:
    """Rollouts of num_envs × num_steps until at least T steps (as Stable-Baselines3)."""
    return -(-args.total_timesteps // (args.num_envs * args.num_steps))


def training_loop(args: Args, run, vec_env, agent, optimizer, schedule, buffer: RolloutBuffer, start: tuple,
                  loss_function=minibatch_loss, update=ppo_update) -> dict:
    """The iterations from `start` (global_step, iteration, next_obs) to the budget, or to Ctrl-C. population.py
    runs its members through this loop too, with its own envs, agent, schedules, runs, loss and update hooks."""
    global_step, iteration, next_obs = start
    batch_size, iterations = args.num_envs * args.num_steps, num_iterations(args)
    while iteration < iterations:
        iteration += 1
        # Rollout: n_envs × n_steps transitions with the current policy, which is π_θold for this update.
        next_obs, episodes = collect_rollout(vec_env, agent, buffer, next_obs, global_step, buffer.rewards.device,
                                             args.sde_sample_freq, args.truncation_bootstrap)
        global_step += batch_size

        # ε_t for this update, from the progress t/T; t includes the rollout just collected.
        clip_range = schedule.value(global_step, args.total_timesteps)

        # The learning rate: constant, or decayed linearly to 0 with the same progress.
        learning_rate = learning_rate_at(args, global_step)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate

        # Advantages and value targets, then K epochs of minibatch steps on the clipped objective with ε_t.
        advantages, returns = compute_gae(buffer.rewards, buffer.values, bootstrap_values(buffer), buffer.dones,
                                          args.gamma, args.gae_lambda)
        stats = update(agent, optimizer, buffer, advantages, returns, clip_range, args, loss_function)

        # movavg: the size of this update's policy change goes into its window (the others ignore it).
        schedule.observe(stats[CLIP_FEEDS[args.clip_feed]])
        run.log(global_step, episodes, clip_range, learning_rate, stats)
        if run.stop_requested:
            break
        if iteration < iterations:
            run.checkpoint_if_due(global_step, iteration, next_obs)
    return run.finish(global_step, iteration, next_obs, finished=iteration >= iterations)


def main(argv: list[str] | None = None) -> int:
    """python ppo_clip.py [flags] (runs.main: flags, run directory, resume, evaluation)."""
    return runs.main(Args, train, make_agent, argv)


if __name__ == "__main__":
    sys.exit(main())
