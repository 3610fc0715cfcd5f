"""Many runs of one task in one process: seeds and strategies trained together, each as it would train alone.

    python population.py --env-id Pendulum-v1 --schedules constant,zshape --seeds 1,2,3 --out runs/population
    python population.py --env-id CartPole-v1 --seeds 1-5 --out runs/pop --resume      # continue it after Ctrl-C
    python population.py --env-id Acrobot-v1 --members constant:4,zshape:1 --out runs  # any runs of one task

On the MLP tasks a single run spends most of its time in per-operation overhead, not arithmetic: a Pendulum
gradient step on the 64×64 networks costs about a millisecond, its matrix products a few microseconds of that. A
population stacks its members' parameters (torch.func.stack_module_state) and runs the lecture's own functions on
them with torch.func.vmap: ppo_clip.ActorCritic through functional_call for the rollout's inference, and
ppo_clip.minibatch_loss for the update, so that one batched operation does the work of N.

Each member is a run (runs.Run): its own directory with config.json, episodes.csv, updates.csv, summary.json,
eval.json, TensorBoard logs and a checkpoint.pt that --eval-only reads as any run's. Each member's randomness is its
own: its seed seeds its initialisation (as its single run's), its environments, and a torch.Generator of its own for
its action sampling, gSDE noise and minibatch permutations, so that its results do not depend on which runs share
the process, or on how many. Each member updates as its single run would: its own ε_t (and movavg window), its own
advantage normalisation (minibatch_loss, vmapped), its own gradient-norm clip, and its own Adam state: one Adam over
the stacked parameters is N Adams, as Adam works element by element and the members share the learning rate and
the step count.

What differs from a single run is rounding: batched products round differently from single ones, so a member's
numbers agree with its single run's to float precision, not to the bit, and then drift apart as two runs on two CPU
models do (docs/runs.md). With --compile, the vmapped loss goes through torch.compile (benchmarks/README.md measures
populations so), and a member's numbers then depend on its population's size at float rounding too (the kernels are
made for the population's shapes), as a --compile single run's differ from an uncompiled one's. A population trains
vector observations (no --pixels). With --vector-env async each member's envs run in worker processes of their own,
as its single run's would, and all members' step at once.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import copy
import dataclasses
import functools
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.func import functional_call, stack_module_state, vmap

import configuration
import envs
import ppo_clip
import runs
import schedules
import tasks
from configuration import UsageError

# The gradients' views (StackedAgent) have the strides of the parameters they belong to, which is what the update
# wants; autograd warns that a non-dense parameter's gradient "may impair performance" all the same.
warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")

# The settings in which members may differ: the seed and the strategy, with each strategy's own parameters.
MEMBER_SETTINGS = ("seed", "clip_schedule", "clip_init", "clip_end", "clip_alpha", "clip_window", "clip_lower",
                   "clip_upper", "clip_feed")


@dataclasses.dataclass
class Member:
    """One run of the population: its settings, directory, run machinery and the pieces its single run would own."""

    args: ppo_clip.Args
    run_dir: Path
    run: runs.Run
    agent: ppo_clip.ActorCritic  # holds the member's weights only for checkpoints and evaluation
    optimizer: torch.optim.Adam  # likewise Adam's state
    schedule: schedules.ClipSchedule
    generator: torch.Generator
    vec_env: object = None
    global_step: int = 0
    next_obs: torch.Tensor | None = None


# Each member's parameters are one row of a flat (N, L) tensor, L a multiple of FLAT_ALIGN. CPU kernels run
# vectors of 8-16 floats, unrolled, and the elements of a short remainder another way (fused Adam rounds them
# differently): with rows of such a length, a member's elements sit at the same vector lanes whatever N is, and none
# is ever in a remainder, so its arithmetic is the same in any population.
FLAT_ALIGN = 256


class PolicyStep(nn.Module):
    """What the rollout needs of one member's ActorCritic at a step, as tensors (what vmap returns): π(·|s) as the
    tensors of its distribution, gSDE's noise z·W (drawn inside the call, where the member's noise matrices are
    the module's), and V(s)."""

    def __init__(self, agent: ppo_clip.ActorCritic):
        super().__init__()
        self.agent = agent

    def forward(self, obs):
        dist, values = self.agent(obs)
        tensors = {name: value for name, value in vars(dist).items() if isinstance(value, torch.Tensor)}
        noise = dist.noise() if getattr(dist, "noise", None) is not None else torch.zeros(())
        return tensors, noise, values


class StackedAgent:
    """N ActorCritics as one flat parameter tensor, called through the lecture's ActorCritic (vmapped
    functional_call over views of it shaped as each parameter, stacked)."""

    def __init__(self, agents: list[ppo_clip.ActorCritic]):
        self.template = copy.deepcopy(agents[0]).to("meta")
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
        self.leaves = {}
        for name in self.layout:
            self.leaves[name] = self.param_view(self.flat, name).requires_grad_()
            self.leaves[name].grad = self.param_view(self.flat.grad, name)
        self.gsde = isinstance(agents[0].action_head, ppo_clip.GSDEHead)
        self.policy_step = PolicyStep(self.template)
        self.forward = vmap(self.member_forward)

    def param_view(self, flat: torch.Tensor, name: str) -> torch.Tensor:
        """Parameter `name` of every member (or of one, for a 1-d row), a view into `flat` (parameters, gradients
        or Adam's moments)."""
        first, shape = self.layout[name]
        return flat[..., first:first + shape.numel()].view(*flat.shape[:-1], *shape)

    @property
    def params(self) -> dict[str, torch.Tensor]:
        return self.leaves

    def member_forward(self, params, buffers, obs):
        """One member's π(·|s) as its tensors (vmap returns tensors), its gSDE noise z·W, and V(s)."""
        return functional_call(self.policy_step, (params, buffers), (obs,))

    def __call__(self, obs: torch.Tensor, distribution_class):
        """The members' distributions (one object over stacked tensors) and values, obs of shape (N, envs, ...)."""
        params = {f"agent.{name}": value for name, value in self.params.items()}
        buffers = {f"agent.{name}": value for name, value in self.buffers.items()}
        tensors, noise, values = self.forward(params, buffers, obs)
        dist = distribution_class.__new__(distribution_class)
        vars(dist).update(tensors)
        if issubclass(distribution_class, ppo_clip.DiagGaussian):
            dist.noise = (lambda: noise) if self.gsde else None
        return dist, values

    @staticmethod
    def member_distribution(dist, i: int):
        """Member i's distribution (the lecture's object, over its slice of the stacked tensors)."""
        member = type(dist).__new__(type(dist))
        vars(member).update({name: value[i] if isinstance(value, torch.Tensor) else value
                             for name, value in vars(dist).items()})
        return member

    def member_loss(self, params, buffers, obs, actions, old_logprobs, advantages, returns, clip_range, vf_coef,
                    ent_coef):
        """ppo_clip.minibatch_loss of one member (vmapped over the population by Population.loss)."""
        def agent(member_obs):
            return functional_call(self.template, (params, buffers), (member_obs,))

        return ppo_clip.minibatch_loss(agent, obs, actions, old_logprobs, advantages, returns, clip_range, vf_coef,
                                       ent_coef)

    def copy_to(self, agents: list[ppo_clip.ActorCritic]) -> None:
        with torch.no_grad():
            for i, agent in enumerate(agents):
                for name, tensor in agent.named_parameters():
                    tensor.copy_(self.param_view(self.flat[i], name))


def clip_grad_norms_(flat: torch.Tensor, max_norm: float) -> torch.Tensor:
    """nn.utils.clip_grad_norm_ of each member apart (a row of the flat parameters): its gradients scaled by
    min(1, max_norm / (‖g‖ + 1e-6)), ‖g‖ the 2-norm of the member's gradients. Returns the members' norms."""
    norms = flat.grad.norm(dim=1)
    flat.grad.mul_((max_norm / (norms + 1e-6)).clamp(max=1.0).unsqueeze(1))
    return norms


class StackedStatistics(ppo_clip.UpdateStatistics):
    """ppo_clip.UpdateStatistics of N members at once: its tensors with a leading member axis, so that a minibatch's
    statistics are stored in a few operations for the population, not a few for each member."""

    def __init__(self, members: int, epochs: int, batch_size: int, minibatch_size: int, device):
        super().__init__(epochs, batch_size, minibatch_size, device)
        self.ratios = torch.empty(members, *self.ratios.shape, device=device)
        self.log_ratios = torch.empty_like(self.ratios)
        self.logged = torch.empty(members, *self.logged.shape, device=device)

    def add(self, epoch: int, part: slice, ratio, log_ratio, logged: dict) -> None:
        self.ratios[:, epoch, part], self.log_ratios[:, epoch, part] = ratio.detach(), log_ratio.detach()
        self.logged[:, self.minibatches] = torch.stack([logged[name] for name in ppo_clip.LOGGED], dim=1)
        self.minibatches += 1

    def member_summary(self, i: int, clip_range: float, continuous: bool) -> dict:
        """Member i's UpdateStatistics.summary, over its row of each tensor."""
        member = copy.copy(self)
        member.ratios, member.log_ratios, member.logged = self.ratios[i], self.log_ratios[i], self.logged[i]
        return ppo_clip.UpdateStatistics.summary(member, clip_range, continuous)


def member_columns(tensor: torch.Tensor, members: int) -> torch.Tensor:
    """(num_steps, N·num_envs, ...) → (N, num_steps·num_envs, ...): each member's samples in its single run's order."""
    steps, columns = tensor.shape[:2]
    return tensor.view(steps, members, columns // members, *tensor.shape[2:]).movedim(1, 0).flatten(1, 2)


class Population:
    """The members of one population while they train: one stacked agent, one Adam, one rollout buffer whose env
    columns are the members' envs side by side (member i: columns i·num_envs to (i+1)·num_envs − 1)."""

    def __init__(self, members: list[Member], device: torch.device):
        self.members, self.device = members, device
        self.args = args = members[0].args
        self.stacked = StackedAgent([member.agent for member in members])
        self.optimizer = torch.optim.Adam([self.stacked.flat], lr=args.learning_rate, eps=1e-5, fused=True)
        self.load_optimizer_states()
        space = members[0].vec_env
        self.buffer = ppo_clip.RolloutBuffer(args.num_steps, len(members) * args.num_envs,
                                             space.single_observation_space, space.single_action_space, device)
        with torch.no_grad():
            probe = members[0].agent(envs.obs_to_tensor(space.single_observation_space.sample()[None], device))[0]
        self.distribution_class = type(probe)
        # --vector-env async: each member's envs in worker processes of their own (its single run's AsyncVectorEnv),
        # all members' stepped at once from threads, which wait on the workers' pipes without holding the GIL
        self.step_threads = (concurrent.futures.ThreadPoolExecutor(len(members)) if args.vector_env == "async"
                             else None)
        self.loss = vmap(self.stacked.member_loss, in_dims=(0,) * 8 + (None, None))
        if args.compile:  # the vmapped loss compiled for its fixed shapes; ε_t is a tensor input, not a constant
            self.loss = torch.compile(self.loss, dynamic=False)

    # ---- Adam's state, stacked from and copied to each member's own Adam (the checkpoints hold those) ----

    def load_optimizer_states(self) -> None:
        """The stacked Adam's state from the members' Adams (a resumed run's, from its checkpoint)."""
        states = [dict(zip(self.stacked.layout, member.optimizer.state_dict()["state"].values(), strict=True))
                  for member in self.members if member.optimizer.state]
        if not states:
            return
        flat = self.stacked.flat
        stacked = {"step": next(iter(states[0].values()))["step"].clone()}
        for key in ("exp_avg", "exp_avg_sq"):
            stacked[key] = torch.zeros_like(flat)
            for name in self.stacked.layout:
                self.stacked.param_view(stacked[key], name).copy_(torch.stack([state[name][key] for state in states]))
        self.optimizer.state[flat] = stacked

    def store_optimizer_states(self) -> None:
        """Each member's agent given its weights, and its Adam its row of the stacked Adam's state."""
        self.stacked.copy_to([member.agent for member in self.members])
        state = self.optimizer.state.get(self.stacked.flat)
        if not state:
            return
        for i, member in enumerate(self.members):
            for name, param in member.agent.named_parameters():
                member.optimizer.state[param] = {
                    "step": state["step"].clone(),
                    **{key: self.stacked.param_view(state[key][i], name).clone() for key in ("exp_avg", "exp_avg_sq")}}

    # ---- rollout ----

    def reset_noise(self) -> None:
        """gSDE: new exploration matrices, each member's from its own generator."""
        log_std, envs_per_member = self.stacked.params["action_head.log_std"], self.args.num_envs
        self.stacked.buffers["action_head.exploration_matrices"] = torch.stack([
            ppo_clip.GSDEHead.draw_exploration_matrices(log_std[i], envs_per_member, member.generator)
            for i, member in enumerate(self.members)])

    def collect_rollout(self) -> list[list]:
        """collect_rollout of every member at once (ppo_clip.collect_rollout, section 3, over N vector envs): fills
        self.buffer and returns each member's finished episodes."""
        args, buffer, members = self.args, self.buffer, self.members
        episodes = [[] for _ in members]
        buffer.final_values.zero_()
        next_obs = torch.stack([member.next_obs for member in members])
        for step in range(args.num_steps):
            if self.stacked.gsde and (step == 0 or (args.sde_sample_freq > 0 and step % args.sde_sample_freq == 0)):
                self.reset_noise()
            with torch.inference_mode():
                dist, values = self.stacked(next_obs, self.distribution_class)
                if self.stacked.gsde:  # a = μ(s) + z·W, W drawn at reset_noise: nothing more to draw
                    actions = dist.sample()
                else:  # each member's draw from its own stream
                    actions = torch.stack([self.stacked.member_distribution(dist, i).sample(member.generator)
                                           for i, member in enumerate(members)])
                buffer.obs[step] = next_obs.flatten(0, 1)
                buffer.actions[step] = actions.flatten(0, 1)
                buffer.logprobs[step] = dist.log_prob(actions).flatten()
                buffer.values[step] = values.flatten()
            final_obs, truncated_columns = next_obs.clone(), []
            member_actions = envs.env_actions(actions, members[0].vec_env.single_action_space)
            observations, rewards, dones = [], [], []  # each member's, made tensors once for the population
            for i, (member, stepped) in enumerate(zip(members, self.step_envs(member_actions), strict=True)):
                member.global_step += args.num_envs
                obs, member_rewards, terminations, truncations, infos = stepped
                observations.append(obs)
                rewards.append(member_rewards)
                dones.append(terminations | truncations)
                truncated = np.flatnonzero(truncations & ~terminations)  # a termination wins when both are set
                if args.truncation_bootstrap and len(truncated):
                    final_obs[i, truncated] = envs.obs_to_tensor(np.stack(infos["final_obs"][truncated]), self.device)
                    truncated_columns += list(i * args.num_envs + truncated)
                episodes[i] += [(member.global_step, ret, length) for _, ret, length in envs.finished_episodes(infos)]
            buffer.rewards[step] = torch.as_tensor(np.concatenate(rewards), dtype=torch.float32, device=self.device)
            buffer.dones[step] = torch.as_tensor(np.concatenate(dones), dtype=torch.float32, device=self.device)
            next_obs = envs.obs_to_tensor(np.stack(observations), self.device)
            if truncated_columns:  # V(final obs) of the truncated episodes, for their bootstrap
                with torch.inference_mode():
                    final_values = self.stacked(final_obs, self.distribution_class)[1].flatten()
                buffer.final_values[step, truncated_columns] = final_values[truncated_columns]
        with torch.inference_mode():
            buffer.last_values[:] = self.stacked(next_obs, self.distribution_class)[1].flatten()
        for i, member in enumerate(members):
            member.next_obs = next_obs[i]
        return episodes

    def step_envs(self, member_actions) -> list[tuple]:
        """Each member's vector env stepped with its actions: one after another, or at once (--vector-env async)."""
        steps = [functools.partial(member.vec_env.step, member_actions[i]) for i, member in enumerate(self.members)]
        if self.step_threads is None:
            return [step() for step in steps]
        return list(self.step_threads.map(lambda step: step(), steps))

    # ---- update ----

    def update(self, advantages, returns, clip_ranges: torch.Tensor) -> list[dict]:
        """ppo_clip.ppo_update of every member at once: K epochs over each member's own shuffled minibatches of size
        M, one step of the vmapped minibatch_loss each, each member's gradients clipped to its own norm. Returns each
        member's statistics (ppo_clip.UpdateStatistics.summary)."""
        args, buffer, n = self.args, self.buffer, len(self.members)
        samples = [member_columns(tensor, n) for tensor in (buffer.obs, buffer.actions, buffer.logprobs,
                                                            advantages, returns)]
        batch_size, minibatch_size = samples[0].shape[1], args.minibatch_size
        statistics = StackedStatistics(n, args.update_epochs, batch_size, minibatch_size, self.device)
        rows = torch.arange(n, device=self.device).unsqueeze(1)
        for epoch in range(args.update_epochs):
            permutations = torch.stack([torch.randperm(batch_size, generator=member.generator, device=self.device)
                                        for member in self.members])
            shuffled = [tensor[rows, permutations] for tensor in samples]
            for minibatch in range(batch_size // minibatch_size):
                part = slice(minibatch * minibatch_size, (minibatch + 1) * minibatch_size)
                loss, ratio, log_ratio, logged = self.loss(self.stacked.params, self.stacked.buffers,
                                                           *(tensor[:, part] for tensor in shuffled), clip_ranges,
                                                           args.vf_coef, args.ent_coef)
                self.optimizer.zero_grad(set_to_none=False)  # flat.grad stays the buffer the leaves' views share
                loss.sum().backward()  # member i's loss depends on its own parameters only: its own gradients
                clip_grad_norms_(self.stacked.flat, args.max_grad_norm)
                self.optimizer.step()
                statistics.add(epoch, part, ratio, log_ratio, logged)
        continuous = self.distribution_class is ppo_clip.DiagGaussian
        return [statistics.member_summary(i, float(clip_ranges[i]), continuous) for i in range(n)]

    # ---- the training loop ----

    def train(self) -> list[dict]:
        """ppo_clip.train for every member at once; returns each member's final checkpoint."""
        args, members, n = self.args, self.members, len(self.members)
        batch_size = args.num_envs * args.num_steps
        num_iterations = -(-args.total_timesteps // batch_size)
        iteration = members[0].run.iteration
        last_save = time.time()
        while iteration < num_iterations:
            iteration += 1
            episodes = self.collect_rollout()
            global_step = members[0].global_step
            clip_ranges = [member.schedule.value(global_step, args.total_timesteps) for member in members]
            learning_rate = ppo_clip.learning_rate_at(args, global_step)
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate
            advantages, returns = ppo_clip.compute_gae(self.buffer.rewards, self.buffer.values,
                                                       ppo_clip.bootstrap_values(self.buffer), self.buffer.dones,
                                                       args.gamma, args.gae_lambda)
            stats = self.update(advantages, returns, torch.tensor(clip_ranges, device=self.device))
            values = member_columns(self.buffer.values, n)
            targets = member_columns(returns, n)
            for i, member in enumerate(members):
                member.schedule.observe(stats[i][ppo_clip.CLIP_FEEDS[member.args.clip_feed]])
                stats[i]["losses/explained_variance"] = runs.explained_variance(values[i], targets[i])
                member.run.log(global_step, episodes[i], clip_ranges[i], learning_rate, stats[i])
            if any(member.run.stop_requested for member in members):  # Ctrl-C or SIGTERM: stop, checkpointed
                break
            if iteration < num_iterations and time.time() - last_save >= args.checkpoint_interval:
                self.save(iteration, finished=False)
                last_save = time.time()
        return self.save(iteration, finished=iteration >= num_iterations, final=True)

    def save(self, iteration: int, finished: bool, final: bool = False) -> list[dict]:
        """Every member's checkpoint (its final one with summary.json when `final`), all at the same step."""
        self.store_optimizer_states()
        return [getattr(member.run, "finish" if final else "save")(member.global_step, iteration, member.next_obs,
                                                                   finished=finished) for member in self.members]


# ==============================================================================================================
# The command line: members from --schedules × --seeds, the rest of the flags shared (ppo_clip.py's)
# ==============================================================================================================


def parse_seeds(text: str) -> list[int]:
    """'1,2,5' or '1-5' (or both, '1-3,7'): the seeds, in order, each once."""
    seeds = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        if not (low.isdigit() and (not high or high.isdigit())):
            raise UsageError(f"--seeds: {part!r} is not a seed (an integer >= 0) or a range like 1-5")
        seeds += range(int(low), int(high or low) + 1)
    if len(set(seeds)) < len(seeds):
        raise UsageError(f"--seeds {text}: a seed is given twice (each member is a different run)")
    return seeds


def population_parser() -> argparse.ArgumentParser:
    parser = configuration.Parser(prog="population.py", description=__doc__.split("\n\n")[0], add_help=False,
                         allow_abbrev=False)
    parser.add_argument("--schedules", default="constant",
                        help=f"comma list of strategies (default: constant): {', '.join(schedules.SCHEDULES)}")
    parser.add_argument("--seeds", default="1", help="seeds: a comma list or ranges, as 1,2,3 or 1-5 (default: 1)")
    parser.add_argument("--members", help="instead of --schedules × --seeds: the runs as STRATEGY:SEED,...")
    parser.add_argument("--out", type=Path, default=Path("runs"), help="the members' run directories go here, "
                        "as OUT/ENV__SCHEDULE__SEED (default: runs)")
    return parser


def member_settings(argv: list[str]) -> tuple[argparse.Namespace, list[ppo_clip.Args], list[Path]]:
    """Each member's settings, as ppo_clip.py would resolve them for its strategy and seed, and its run directory;
    UsageError for a population that cannot be made."""
    if any(word.split("=")[0] == "--clip-schedules" for word in argv):  # the spelling of earlier versions
        raise UsageError("--clip-schedules is now --schedules, as run_all.sh spells it: --schedules constant")
    population, rest = population_parser().parse_known_args(argv)
    options = configuration.build_parser(ppo_clip.Args).parse_args(rest)
    for flag in ("clip_schedule", "seed", "run_dir", "checkpoint", "eval_only"):
        if getattr(options, flag) not in (None, False):
            raise UsageError(f"{tasks.flag(flag)} is not for a population: its members come from --schedules "
                                  "and --seeds (or --members), their directories from --out")
    settings, run_dirs = [], []
    for strategy, seed in members_of(population):
        member = argparse.Namespace(**{**vars(options), "clip_schedule": strategy, "seed": seed})
        args = configuration.resolve_args(ppo_clip.Args, member)
        settings.append(args)
        run_dirs.append(population.out / runs.default_run_dir(args.env_id, strategy, seed,
                                                              runs.variant_suffix(configuration.saved_settings(args))).name)
    check_members(settings)
    return options, settings, run_dirs


def members_of(population: argparse.Namespace) -> list[tuple[str, int]]:
    """(strategy, seed) of each member: --members, or every strategy of --schedules with every seed of --seeds."""
    if population.members is not None:
        members = []
        for part in population.members.split(","):
            strategy, _, seed = part.partition(":")
            if strategy not in schedules.SCHEDULES or not seed.isdigit():
                raise UsageError(f"--members: {part!r} is not STRATEGY:SEED with a strategy of "
                                      f"{', '.join(schedules.SCHEDULES)} and a seed >= 0")
            members.append((strategy, int(seed)))
        if len(set(members)) < len(members):
            raise UsageError(f"--members {population.members}: a run is given twice")
        return members
    strategies = population.schedules.split(",")
    if unknown := [name for name in strategies if name not in schedules.SCHEDULES]:
        raise UsageError(f"--schedules: unknown strategy {unknown[0]!r}; choose from "
                              f"{', '.join(schedules.SCHEDULES)}")
    if len(set(strategies)) < len(strategies):
        raise UsageError(f"--schedules {population.schedules}: a strategy is given twice")
    return [(strategy, seed) for strategy in strategies for seed in parse_seeds(population.seeds)]


def check_members(settings: list[ppo_clip.Args]) -> None:
    """Members train together only if they differ in nothing but MEMBER_SETTINGS, on a task a population runs."""
    first = configuration.saved_settings(settings[0])
    for args in settings[1:]:
        if differ := [key for key, value in configuration.saved_settings(args).items()
                      if key not in MEMBER_SETTINGS and value != first[key]]:
            raise UsageError("the members' settings must differ only in seed and strategy; these differ: "
                                  + ", ".join(tasks.flag(key) for key in differ))
    args = settings[0]
    if args.pixels:
        raise UsageError(f"--env-id {args.env_id}: a population trains vector observations; pixel tasks "
                              "(--pixels, CarRacing) run as single runs")


def make_member(args: ppo_clip.Args, run_dir: Path, checkpoint: dict | None, device: torch.device) -> Member:
    """A member as its single run would start: its run directory (new, or resumed from `checkpoint`), its envs, its
    initial weights seeded by its seed (as ppo_clip.train does), and its own random stream after that."""
    if checkpoint is not None:
        saved = runs.saved_config(checkpoint, f"--resume: checkpoint {run_dir / 'checkpoint.pt'}")
        if saved != configuration.saved_settings(args):
            raise UsageError(f"--resume: {run_dir} holds a run with other settings than this member's")
    torch.manual_seed(args.seed)
    generator = torch.Generator(device).manual_seed(args.seed)  # on the device that draws the samples
    run = runs.Run(args, run_dir, checkpoint, generator)
    vec_env = envs.make_vec_env(args, args.num_envs, args.vector_env, run.sub_envs)
    agent = ppo_clip.make_agent(args, vec_env.single_observation_space, vec_env.single_action_space, device)
    if device.type == "cpu":  # the member's stream goes on from where its single run's would
        generator.set_state(torch.get_rng_state())
    return Member(args, run_dir, run, agent, ppo_clip.make_optimizer(agent, args),
                  schedules.make_clip_schedule(args), generator, vec_env)


def prepare(settings, run_dirs, resume: bool, overwrite: bool) -> list[dict | None]:
    """Each member's checkpoint to resume from (None: a new run). New runs: their directories made (refused if they
    hold a run, unless `overwrite`, which starts members over that stopped before the population's first
    checkpoint); a resumed population: every member interrupted at the same step."""
    if resume:
        status = {run_dir: runs.run_status(run_dir) for run_dir in run_dirs}
        if not_interrupted := [f"{run_dir} ({found})" for run_dir, found in status.items() if found != "interrupted"]:
            raise UsageError(f"--resume continues an interrupted population; not interrupted: "
                                  f"{', '.join(not_interrupted)}")
        checkpoints = [runs.load_checkpoint(run_dir / "checkpoint.pt", "--resume: checkpoint") for run_dir in run_dirs]
        if len(steps := {checkpoint["global_step"] for checkpoint in checkpoints}) > 1:
            raise UsageError(f"--resume: the members' checkpoints are at different steps ({sorted(steps)}): "
                                  "they were not one population; resume each as a single run")
        return checkpoints
    if held := [run_dir for run_dir in run_dirs if runs.run_files(run_dir)
                and (not overwrite or runs.run_status(run_dir) != "started")]:
        raise UsageError(f"{held[0]} already holds a run: a population packs only runs that have not started "
                              "(continue an interrupted population with --resume, a single run with ppo_clip.py "
                              "--resume; --overwrite starts over only members that have no checkpoint)")
    for args, run_dir in zip(settings, run_dirs, strict=True):
        runs.prepare_run_dir(run_dir, overwrite)
        (run_dir / "config.json").write_text(runs.config_json(args))
    return [None] * len(run_dirs)


def main(argv: list[str] | None = None) -> int:
    """python population.py: the members' settings checked, their directories made (or resumed), trained together,
    then each evaluated. Exit codes as ppo_clip.py's: 0 done, 2 a bad input (nothing written), 130 interrupted."""
    argv = sys.argv[1:] if argv is None else argv
    if {"-h", "--help"} & set(argv):
        population_parser().print_help()
        print("\nEvery other flag is ppo_clip.py's (python ppo_clip.py --help), shared by all members.")
        return 0
    try:
        options, settings, run_dirs = member_settings(argv)
        device = runs.resolve_device(options.device)
        if len(set(run_dirs)) < len(run_dirs):
            raise UsageError("two members would share a run directory")
        if options.resume and options.overwrite:
            raise UsageError("--resume and --overwrite exclude each other")
        checkpoints = prepare(settings, run_dirs, options.resume, options.overwrite)
        torch.set_num_threads(settings[0].torch_threads)
        members = [make_member(*member, device) for member in zip(settings, run_dirs, checkpoints, strict=True)]
    except (UsageError, ValueError, tasks.MissingPackage) as error:
        print(f"population.py: error: {error}", file=sys.stderr)
        return 2
    args = settings[0]
    batch_size = args.num_envs * args.num_steps
    with contextlib.ExitStack() as stack:
        for member in members:
            run = stack.enter_context(member.run.start(member.vec_env, member.agent, member.optimizer,
                                                       member.schedule, device,
                                                       -(-args.total_timesteps // batch_size) * batch_size))
            member.global_step, _, member.next_obs = run
        for member in members:  # the session record says how the run was made, and with which others
            member.run.sessions[-1].update(population=len(members),
                                           population_members=[other.run_dir.name for other in members])
        population = Population(members, device)
        if population.step_threads is not None:
            stack.callback(population.step_threads.shutdown)
        try:
            states = population.train()
        except KeyboardInterrupt:
            print("\nStopped at once; the last checkpoints are intact: continue with --resume", file=sys.stderr)
            return 130
    if not states[0]["finished"]:
        return 130
    if options.eval_episodes > 0:
        for state, member in zip(states, members, strict=True):
            runs.write_evaluation(state, member.run_dir, options, ppo_clip.Args, ppo_clip.make_agent, device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
