"""Many runs of one task in one process: seeds and strategies trained together, each as it would train alone.

    python population.py --env-id Pendulum-v1 --schedules constant,zshape --seeds 1,2,3 --out runs/population
    python population.py --env-id CartPole-v1 --seeds 1-5 --out runs/pop --resume      # continue it after Ctrl-C
    python population.py --env-id Acrobot-v1 --members constant:4,zshape:1 --out runs  # any runs of one task

On the MLP tasks a single run spends most of its time in per-operation overhead, not arithmetic: a Pendulum
gradient step on the 64×64 networks costs about a millisecond, its matrix products a few microseconds of that. A
population stacks its members' parameters (stacked.py) and runs the lecture's own functions on them with
torch.func.vmap: ppo_clip.ActorCritic through functional_call for the rollout's inference, and
ppo_clip.minibatch_loss for the update, so that one batched operation does the work of N.

It trains through the lecture's own loop, ppo_clip.training_loop, with its rollout, GAE, update and Adam: what it
passes differs from a single run's only where a population must. Its members' envs are one vector env
(MemberEnvs, which keeps each member's episodes), its stacked agent is the agent (stacked.StackedPolicy), the
members' strategies one schedule (MemberSchedules) and their runs one run (MemberRuns, which checkpoints all at
once); the update's hooks are its minibatches (MemberMinibatches: a member axis, a permutation per member from the
member's own stream), its loss (stacked.MemberLoss: minibatch_loss vmapped) and its gradient clip (one norm per
member). Members share --clip-feed, as the loop reads one statistic for movavg's window.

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
from pathlib import Path

import numpy as np
import torch

import configuration
import envs
import ppo_clip
import runs
import schedules
import stacked
import tasks
from configuration import UsageError

# The settings in which members may differ: the seed and the strategy, with each strategy's own parameters.
MEMBER_SETTINGS = ("seed", "clip_schedule", "clip_init", "clip_end", "clip_alpha", "clip_window", "clip_lower",
                   "clip_upper")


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

    def summary(self, clip_range: list, continuous: bool) -> dict:
        """Each tag's values, one per member: member i's UpdateStatistics.summary over its row of each tensor (with
        its ε_t as the loss saw it, in float32)."""
        clip_ranges, summaries = torch.tensor(clip_range), []
        for i in range(len(self.ratios)):
            member = copy.copy(self)
            member.ratios, member.log_ratios, member.logged = self.ratios[i], self.log_ratios[i], self.logged[i]
            summaries.append(ppo_clip.UpdateStatistics.summary(member, float(clip_ranges[i]), continuous))
        return {tag: [summary[tag] for summary in summaries] for tag in summaries[0]}


def member_columns(tensor: torch.Tensor, members: int) -> torch.Tensor:
    """(num_steps, N·num_envs, ...) → (N, num_steps·num_envs, ...): each member's samples in its single run's order."""
    steps, columns = tensor.shape[:2]
    return tensor.view(steps, members, columns // members, *tensor.shape[2:]).movedim(1, 0).flatten(1, 2)


class MemberMinibatches(ppo_clip.Minibatches):
    """ppo_clip.Minibatches of N members: each sample tensor (N, batch, ...), each member's samples in its single
    run's order (member_columns, not the single run's flattened batch: an __init__ of its own), shuffled by a
    permutation of its own (drawn from its own stream) and cut as its single run's."""

    def __init__(self, buffer, advantages, returns, minibatch_size: int, generators: list[torch.Generator]):
        n = self.members = len(generators)
        self.generators = generators
        self.samples = [member_columns(tensor, n) for tensor in (buffer.obs, buffer.actions, buffer.logprobs,
                                                                 advantages, returns)]
        self.values, self.returns = member_columns(buffer.values, n), self.samples[4]
        self.batch_size, self.minibatch_size = self.samples[0].shape[1], minibatch_size
        self.rows = torch.arange(n, device=self.values.device).unsqueeze(1)

    def shuffle(self) -> None:
        permutations = torch.stack([torch.randperm(self.batch_size, generator=generator, device=self.values.device)
                                    for generator in self.generators])
        self.shuffled = [tensor[self.rows, permutations] for tensor in self.samples]

    def __iter__(self):
        for part in self.parts():
            yield part, [tensor[:, part] for tensor in self.shuffled]

    def statistics(self, epochs: int) -> StackedStatistics:
        return StackedStatistics(self.members, epochs, self.batch_size, self.minibatch_size, self.values.device)

    def explained_variance(self) -> list[float]:
        return [runs.explained_variance(values, returns) for values, returns in zip(self.values, self.returns,
                                                                                    strict=True)]


class MemberEnvs:
    """The members' vector envs as one of N·num_envs envs, for collect_rollout: member i's actions go to its own
    envs (one member after another, or all at once with --vector-env async: each member's envs in worker processes
    of their own, stepped from threads that wait on the workers' pipes without holding the GIL). Each member counts
    its own steps, so that its episodes are kept here with its own global step (collect_rollout gets none)."""

    def __init__(self, members: list[Member], global_step: int):
        self.members, self.global_step = members, global_step
        self.envs_per_member = members[0].args.num_envs
        self.single_action_space = members[0].vec_env.single_action_space
        self.threads = (concurrent.futures.ThreadPoolExecutor(len(members))
                        if members[0].args.vector_env == "async" else None)
        self.episodes, self.truncated = [[] for _ in members], np.array([], dtype=int)

    def step(self, actions: np.ndarray):
        e = self.envs_per_member
        steps = [functools.partial(member.vec_env.step, actions[i * e:(i + 1) * e])
                 for i, member in enumerate(self.members)]
        stepped = [step() for step in steps] if self.threads is None else list(self.threads.map(lambda f: f(), steps))
        self.global_step += e
        final_obs = np.empty(len(actions), dtype=object)
        for i, (_, _, _, _, infos) in enumerate(stepped):
            if "final_obs" in infos:
                final_obs[i * e:(i + 1) * e] = infos["final_obs"]
            self.episodes[i] += [(self.global_step, ret, length) for _, ret, length in envs.finished_episodes(infos)]
        obs, rewards, terminations, truncations = (np.concatenate([each[k] for each in stepped]) for k in range(4))
        self.truncated = np.flatnonzero(truncations & ~terminations)  # the rows of StackedPolicy.value's final obs
        return obs, rewards, terminations, truncations, {"final_obs": final_obs}

    def take_episodes(self) -> list[list]:
        episodes, self.episodes = self.episodes, [[] for _ in self.members]
        return episodes

    def close(self) -> None:
        if self.threads is not None:
            self.threads.shutdown(wait=False, cancel_futures=True)


class MemberSchedules:
    """The members' ε_t strategies as one for training_loop: a list of ε_t, one per member, and movavg's feed of
    each. (The members share --clip-feed: the loop reads the one statistic it names for all.)"""

    def __init__(self, members: list[Member]):
        self.schedules = [member.schedule for member in members]

    def value(self, global_step: int, total_timesteps: int) -> list[float]:
        return [schedule.value(global_step, total_timesteps) for schedule in self.schedules]

    def observe(self, values: list[float]) -> None:
        for schedule, value in zip(self.schedules, values, strict=True):
            schedule.observe(value)


class MemberRuns:
    """The members' runs.Run as one for training_loop: each logs its own episodes and statistics; all are
    checkpointed together, every --checkpoint-interval seconds, at the same step, with their weights and their rows
    of the stacked Adam's state copied back to each member's own agent and Adam (the checkpoints hold those)."""

    def __init__(self, members: list[Member], policy: stacked.StackedPolicy, optimizer, member_envs: MemberEnvs):
        self.members, self.policy, self.optimizer, self.envs = members, policy, optimizer, member_envs
        self.last_save = time.time()
        self.load_optimizer_states()

    def load_optimizer_states(self) -> None:
        """The stacked Adam's state from the members' Adams (a resumed run's, from its checkpoint)."""
        states = [dict(zip(self.policy.layout, member.optimizer.state_dict()["state"].values(), strict=True))
                  for member in self.members if member.optimizer.state]
        if not states:
            return
        flat = self.policy.flat
        stacked = {"step": next(iter(states[0].values()))["step"].clone()}
        for key in ("exp_avg", "exp_avg_sq"):
            stacked[key] = torch.zeros_like(flat)
            for name in self.policy.layout:
                self.policy.param_view(stacked[key], name).copy_(torch.stack([state[name][key] for state in states]))
        self.optimizer.state[flat] = stacked

    def store_optimizer_states(self) -> None:
        """Each member's agent given its weights, and its Adam its row of the stacked Adam's state."""
        self.policy.copy_to([member.agent for member in self.members])
        state = self.optimizer.state.get(self.policy.flat)
        if not state:
            return
        for i, member in enumerate(self.members):
            for name, param in member.agent.named_parameters():
                member.optimizer.state[param] = {
                    "step": state["step"].clone(),
                    **{key: self.policy.param_view(state[key][i], name).clone() for key in ("exp_avg", "exp_avg_sq")}}

    def log(self, global_step: int, episodes: list, clip_range: list, learning_rate: float, stats: dict) -> None:
        for i, (member, member_episodes) in enumerate(zip(self.members, self.envs.take_episodes(), strict=True)):
            member.run.log(global_step, member_episodes, clip_range[i], learning_rate,
                           {tag: values[i] for tag, values in stats.items()})

    @property
    def stop_requested(self) -> bool:  # Ctrl-C or SIGTERM: every member stops, checkpointed
        return any(member.run.stop_requested for member in self.members)

    def checkpoint_if_due(self, global_step: int, iteration: int, next_obs: torch.Tensor) -> None:
        if time.time() - self.last_save >= self.members[0].args.checkpoint_interval:
            self.save(global_step, iteration, next_obs, finished=False)
            self.last_save = time.time()

    def save(self, global_step: int, iteration: int, next_obs: torch.Tensor, finished: bool,
             final: bool = False) -> list[dict]:
        """Every member's checkpoint (its final one with summary.json when `final`), all at the same step."""
        self.store_optimizer_states()
        next_obs = next_obs.view(len(self.members), -1, *next_obs.shape[1:])
        return [getattr(member.run, "finish" if final else "save")(global_step, iteration, next_obs[i].clone(),
                                                                   finished=finished)
                for i, member in enumerate(self.members)]

    def finish(self, global_step: int, iteration: int, next_obs: torch.Tensor, finished: bool) -> list[dict]:
        return self.save(global_step, iteration, next_obs, finished, final=True)


class Population:
    """The members of one population while they train, as the pieces of ppo_clip.training_loop: one stacked agent,
    one Adam (ppo_clip.make_optimizer's, over the flat parameters), one rollout buffer whose env columns are the
    members' envs side by side, and the members' envs, schedules and runs, each seen as one."""

    def __init__(self, members: list[Member], device: torch.device):
        self.members, self.args = members, members[0].args
        self.policy = stacked.StackedPolicy([member.agent for member in members],
                                            [member.generator for member in members], self.args.num_envs)
        self.envs = self.policy.envs = MemberEnvs(members, members[0].global_step)
        self.optimizer = ppo_clip.make_optimizer(self.policy, self.args)
        self.runs = MemberRuns(members, self.policy, self.optimizer, self.envs)
        space = members[0].vec_env
        self.buffer = ppo_clip.RolloutBuffer(self.args.num_steps, len(members) * self.args.num_envs,
                                             space.single_observation_space, space.single_action_space, device)
        self.loss = stacked.MemberLoss(self.policy, self.args.compile)
        self.update = functools.partial(ppo_clip.ppo_update, clip_gradients=stacked.clip_member_grad_norms,
                                        make_minibatches=functools.partial(MemberMinibatches,
                                                                           generators=self.policy.generators))

    def train(self) -> list[dict]:
        """ppo_clip.training_loop for every member at once; returns each member's final checkpoint."""
        start = (self.members[0].global_step, self.members[0].run.iteration,
                 torch.cat([member.next_obs for member in self.members]))
        return ppo_clip.training_loop(self.args, self.runs, self.envs, self.policy, self.optimizer,
                                      MemberSchedules(self.members), self.buffer, start, self.loss, self.update)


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
    total_steps = ppo_clip.num_iterations(args) * args.num_envs * args.num_steps
    with contextlib.ExitStack() as stack:
        for member in members:
            run = stack.enter_context(member.run.start(member.vec_env, member.agent, member.optimizer,
                                                       member.schedule, device, total_steps))
            member.global_step, _, member.next_obs = run
        for member in members:  # the session record says how the run was made, and with which others
            member.run.sessions[-1].update(population=len(members),
                                           population_members=[other.run_dir.name for other in members])
        population = Population(members, device)
        stack.callback(population.envs.close)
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
