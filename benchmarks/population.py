"""Runs per core-hour of population.py (N runs in one process) against single runs, one after another on one core.

    python benchmarks/population.py --task Pendulum-v1 --iterations 2
    python benchmarks/population.py --task CartPole-v1 --iterations 20 --sizes 1,5,25 --singles 3 --compile
    python benchmarks/population.py --task Hopper-v5 --iterations 2 --env-backend envpool

For one task at its study settings, the same few iterations: a population of each size in --sizes, one process
each, and --singles single runs (ppo_clip.py), one process each, one after another. Every process has one torch
thread; the time is the training time its runs record (summary.json's train_seconds: from the first reset to the
last checkpoint), so imports and evaluation are left out. Runs per core-hour: 3600 · N / the population's seconds,
and 3600 / the mean seconds of a single run. With --compile both sides use --compile (the single runs' loss and the
populations' vmapped loss through torch.compile); the compile time is in the training time, so give the runs
iterations enough for it to be small beside them.

For the largest population the time is split where it goes: the env steps (each member's vector env), the
rollout's inference (the vmapped ActorCritic), the update's loss and backward pass, the Adam step, and the rest
(the members' sampling, GAE, shuffling, logging, per-op overhead of the loop).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PIECES = ("env steps", "rollout inference", "loss and backward", "Adam", "the rest")


def settings(task: str, iterations: int, backend: str = "gymnasium", named: str = "study") -> tuple[list[str], int]:
    """The flags of a run of `iterations` iterations of `task` at its `named` settings (--settings) on `backend`, and
    its steps; a task that is not one exits with the trainer's message."""
    import configuration
    import ppo_clip

    flags = ["--env-id", task, "--env-backend", backend, "--settings", named]
    try:
        args = configuration.resolve_flags(ppo_clip.Args, flags)
    except (configuration.UsageError, ImportError) as error:
        raise SystemExit(f"population.py: error: {str(error).replace('--env-id', '--task')}") from None
    steps = iterations * args.num_envs * args.num_steps
    return [*flags, "--total-timesteps", str(steps), "--eval-episodes", "0", "--checkpoint-interval", "1e9"], steps


def timed(owner, name: str, totals: dict, piece: str) -> None:
    """Wrap owner.name so that its time adds to totals[piece]."""
    function = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            totals[piece] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def measure_population(task: str, iterations: int, size: int, backend: str, compile_loss: bool,
                       named: str = "study") -> dict:
    """One population of `size` members in this process, with the time of each piece (PIECES)."""
    import gymnasium
    import torch

    import population
    import stacked

    totals = dict.fromkeys(PIECES, 0.0)
    import envs

    timed(envs.EnvPoolVectorEnv if backend == "envpool" else gymnasium.vector.SyncVectorEnv, "step", totals,
          "env steps")
    timed(stacked.StackedPolicy, "__call__", totals, "rollout inference")
    timed(torch.Tensor, "backward", totals, "loss and backward")
    original_init = population.Population.__init__

    def init(self, *args):
        original_init(self, *args)
        timed(self, "loss", totals, "loss and backward")
        timed(self.optimizer, "step", totals, "Adam")

    population.Population.__init__ = init
    flags, steps = settings(task, iterations, backend, named)
    with tempfile.TemporaryDirectory() as out:
        code = population.main([*flags, "--members", ",".join(f"constant:{seed}" for seed in range(1, size + 1)),
                                "--out", out, *(["--compile"] if compile_loss else [])])
        if code:
            raise SystemExit(f"population.py exited with {code}")
        seconds = json.loads(next(Path(out).glob("*/summary.json")).read_text())["train_seconds"]
    totals["the rest"] = seconds - sum(totals.values())
    return {"size": size, "steps": steps, "seconds": seconds, "pieces": totals}


def single_seconds(task: str, iterations: int, seed: int, compile_loss: bool, backend: str,
                   named: str = "study") -> float:
    flags, _ = settings(task, iterations, backend, named)
    with tempfile.TemporaryDirectory() as out:
        result = subprocess.run([sys.executable, str(ROOT / "ppo_clip.py"), *flags, "--seed", str(seed),
                                 "--run-dir", out, *(["--compile"] if compile_loss else [])],
                                capture_output=True, text=True)
        if result.returncode:
            raise SystemExit(result.stderr.strip().splitlines()[-1])
        return json.loads((Path(out) / "summary.json").read_text())["train_seconds"]


def report(task: str, populations: list[dict], singles: list[float], single_env: float, backend: str) -> str:
    single = sum(singles) / len(singles)
    lines = [f"{task} on {backend}'s envs, {populations[0]['steps']:,} steps a run; single run: {single:.1f} s "
             f"({3600 / single:.0f} runs per core-hour, mean of {len(singles)})",
             "  N   seconds   runs per core-hour   ratio to single runs"]
    for measurement in populations:
        rate = 3600 * measurement["size"] / measurement["seconds"]
        lines.append(f"{measurement['size']:>3} {measurement['seconds']:>9.1f} {rate:>20.0f} "
                     f"{rate * single / 3600:>20.2f}×")
    largest = populations[-1]
    lines.append(f"where the time of N = {largest['size']} goes, per run: " + ", ".join(
        f"{piece} {seconds / largest['size']:.2f} s ({seconds / largest['seconds']:.0%})"
        for piece, seconds in largest["pieces"].items()))
    outside = largest["seconds"] - largest["pieces"]["env steps"]
    single_outside = single - single_env
    lines.append(f"outside env steps: {outside / largest['size']:.2f} s per run against {single_outside:.2f} s for a "
                 f"single run: {single_outside * largest['size'] / outside:.2f}×")
    return "\n".join(lines)


def single_env_seconds(task: str, steps: int, backend: str, named: str = "study") -> float:
    """Seconds a single run's vector env spends stepping `steps` steps with random actions (its env-step time)."""
    import numpy as np

    import configuration
    import envs
    import ppo_clip

    args = configuration.resolve_flags(ppo_clip.Args, ["--env-id", task, "--env-backend", backend, "--settings", named])
    vec_env = envs.base_vector_env(envs.make_vec_env(args, args.num_envs))  # as measure_population times it
    vec_env.reset(seed=0)
    vec_env.action_space.seed(0)
    actions = [vec_env.action_space.sample() for _ in range(steps // args.num_envs)]
    start = time.perf_counter()
    for action in actions:
        vec_env.step(np.asarray(action))
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="CartPole-v1")
    parser.add_argument("--iterations", type=int, default=5, help="iterations of every run (default 5)")
    parser.add_argument("--sizes", default="1,5,25", help="population sizes (default 1,5,25)")
    parser.add_argument("--singles", type=int, default=3, help="single runs timed (default 3)")
    parser.add_argument("--compile", action="store_true", help="single runs and populations with --compile")
    parser.add_argument("--env-backend", default="gymnasium", choices=("gymnasium", "envpool"))
    parser.add_argument("--settings", default="study", help="the task's settings, as ppo_clip.py --settings "
                        "(default: study)")
    parser.add_argument("--json", type=Path, help="also write the measurements here")
    parser.add_argument("--measure", type=int, help=argparse.SUPPRESS)  # one population, in this process
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.singles < 1:
        parser.error("--iterations and --singles must be at least 1")
    try:
        sizes = [int(size) for size in args.sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes: {args.sizes!r} is not a comma list of population sizes")
    if not sizes or min(sizes) < 1:
        parser.error("--sizes: every population size must be at least 1")
    settings(args.task, args.iterations, args.env_backend, args.settings)  # a bad task or settings: one line
    if args.measure:
        print(json.dumps(measure_population(args.task, args.iterations, args.measure, args.env_backend,
                                            args.compile, args.settings)))
        return 0
    populations = []
    for size in sorted(sizes):
        result = subprocess.run([sys.executable, __file__, "--task", args.task, "--iterations", str(args.iterations),
                                 "--env-backend", args.env_backend, "--settings", args.settings,
                                 "--measure", str(size),
                                 *(["--compile"] if args.compile else [])], capture_output=True, text=True)
        if result.returncode:
            raise SystemExit(result.stderr.strip().splitlines()[-1])
        populations.append(json.loads(result.stdout.strip().splitlines()[-1]))
    singles = [single_seconds(args.task, args.iterations, seed, args.compile, args.env_backend, args.settings)
               for seed in range(1, args.singles + 1)]
    single_env = single_env_seconds(args.task, populations[0]["steps"], args.env_backend, args.settings)
    print(report(args.task, populations, singles, single_env, args.env_backend))
    if args.json:
        import machine

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"task": args.task, "settings": args.settings,
                                         "env_backend": args.env_backend, "compile": args.compile,
                                         "iterations": args.iterations, "populations": populations,
                                         "singles": singles, "single_env_seconds": single_env,
                                         "machine": machine.context()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
