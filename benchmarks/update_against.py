"""The update of this commit against an earlier commit's, measured side by side in one process.

    python benchmarks/update_against.py --against aa15264 --task CarRacing-v3 --rounds 3

The earlier commit's ppo_clip.py is loaded from a temporary git worktree of it, as a module of its own beside this
one's, each on its own commit's envs.py, runs.py and the rest. Each builds its own networks and Adam from the same
seed, one rollout of the task's study settings is collected with this commit's code, and the two `ppo_update`s then
alternate on that rollout, `--rounds` times each, so that whatever the machine does meanwhile falls on both alike.
Under torch's profiler, one epoch of each gives its kernels' seconds (as breakdown.py counts them), times the epochs.
One torch thread. A machine's noise moves a single timing by 10% or more here; the ratio of the medians moves far less.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402
from breakdown import kernel_seconds  # noqa: E402
from throughput import config_for  # noqa: E402

import envs  # noqa: E402
import ppo_clip  # noqa: E402


def load_at(commit: str, tree: Path):
    """`commit`'s ppo_clip.py, from its worktree `tree`, as the module ppo_clip_COMMIT, with the modules it imports
    (envs, runs, ...) from `tree` too: this commit's are set aside while it loads and put back after, so that each
    ppo_clip runs on its own commit's code."""
    name = f"ppo_clip_{commit}"
    local = {path.stem for path in tree.glob("*.py")}
    own = {module: sys.modules.pop(module) for module in list(sys.modules) if module in local}
    sys.path.insert(0, str(tree))
    try:
        spec = importlib.util.spec_from_file_location(name, tree / "ppo_clip.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses looks its module up while it builds Args
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(tree))
        for loaded in [loaded for loaded in sys.modules if loaded in local]:
            del sys.modules[loaded]
        sys.modules.update(own)
    return module


def measure(against, task: str, rounds: int) -> dict:
    torch.set_num_threads(1)
    config = config_for(task, 1)
    vec_env = envs.make_vec_env(config, config.num_envs, "sync")
    spaces = vec_env.single_observation_space, vec_env.single_action_space
    trainers = {}
    for name, module in (("against", against), ("this", ppo_clip)):
        torch.manual_seed(config.seed)
        agent = module.make_agent(config, *spaces, "cpu")
        trainers[name] = (module, agent, module.make_optimizer(agent, config))
    buffer = ppo_clip.RolloutBuffer(config.num_steps, config.num_envs, *spaces, "cpu")
    obs, _ = vec_env.reset(seed=config.seed)
    ppo_clip.collect_rollout(vec_env, trainers["this"][1], buffer, envs.obs_to_tensor(obs, "cpu"), 0, "cpu",
                             config.sde_sample_freq)
    vec_env.close()
    advantages, returns = ppo_clip.compute_gae(buffer.rewards, buffer.values, ppo_clip.bootstrap_values(buffer),
                                               buffer.dones, config.gamma, config.gae_lambda)
    for _, agent, _ in trainers.values():
        agent.reset_noise(config.num_envs)

    def update(name: str, update_config=config) -> None:
        module, agent, optimizer = trainers[name]
        module.ppo_update(agent, optimizer, buffer, advantages, returns, config.clip_init, update_config)

    seconds = {name: [] for name in trainers}
    for _ in range(rounds):
        for name in trainers:
            start = time.perf_counter()
            update(name)
            seconds[name].append(time.perf_counter() - start)
    one_epoch = dataclasses.replace(config, update_epochs=1)
    kernels = {name: kernel_seconds(lambda name=name: update(name, one_epoch)) * config.update_epochs
               for name in trainers}
    return {"task": task, "rounds": rounds, "update_epochs": config.update_epochs,
            "gradient_steps": config.update_epochs * (config.num_envs * config.num_steps // config.minibatch_size),
            "update_seconds": seconds, "update_kernels": kernels}


def report(result: dict, commit: str) -> str:
    median = {name: statistics.median(values) for name, values in result["update_seconds"].items()}
    lines = [f"{result['task']}: one update ({result['gradient_steps']} gradient steps), {result['rounds']} rounds "
             f"each, alternating, 1 torch thread"]
    for name, label in (("against", commit), ("this", "this commit")):
        runs = ", ".join(f"{value:.2f}" for value in result["update_seconds"][name])
        kernels = result["update_kernels"][name]
        lines.append(f"  {label:>12}: median {median[name]:.2f} s ({runs}), kernels {kernels:.2f} s, "
                     f"{median[name] / kernels:.2f}× its kernels")
    lines.append(f"  this commit / {commit}: {median['this'] / median['against']:.3f}×")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--against", required=True, metavar="COMMIT", help="the earlier commit")
    parser.add_argument("--task", default="CarRacing-v3", help="a task of the study (default: CarRacing-v3)")
    parser.add_argument("--rounds", type=int, default=3, help="timed updates of each commit (default: 3)")
    parser.add_argument("--json", type=Path, help="also write the measurement here")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    with machine.worktree(args.against) as tree:
        result = measure(load_at(args.against, tree), args.task, args.rounds)
    print(report(result, args.against))
    if args.json:
        machine.write(args.json, {**result, "against": args.against})
    return 0


if __name__ == "__main__":
    sys.exit(main())
