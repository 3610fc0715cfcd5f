"""Env steps per second of gymnasium's vector env and EnvPool's, side by side, on the tasks EnvPool runs here.

    python benchmarks/env_backends.py                       # every task of envs.ENVPOOL_TASKS, 1 env and 25 × n_envs
    python benchmarks/env_backends.py --tasks Hopper-v5 --steps 2000 --repeats 3

For each task, both backends as a run builds them (envs.make_vec_env: gymnasium's SAME_STEP SyncVectorEnv of make_env's
envs, or envs.EnvPoolVectorEnv, without normalisation), stepped with the same random actions: one env, and 25 × the
task's n_envs in one vector env (what a population of 25 steps at once). Steps per second count every env's steps
and include the episodes' resets; the median over --repeats, alternating the backends. Training speed, gymnasium
against EnvPool, is benchmarks/population.py's --env-backend.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import configuration  # noqa: E402
import envs  # noqa: E402
import ppo_clip  # noqa: E402
import tasks  # noqa: E402


def steps_per_second(env_id: str, backend: str, num_envs: int, steps: int) -> float:
    """Env steps per second of `num_envs` envs of `env_id` on `backend`, over `steps` steps of each."""
    args = configuration.resolve_flags(ppo_clip.Args, ["--env-id", env_id, "--env-backend", backend, "--no-normalize"])
    vec_env = envs.make_vec_env(args, num_envs)
    vec_env.reset(seed=0)
    vec_env.action_space.seed(0)
    actions = [vec_env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        vec_env.step(action)
    elapsed = time.perf_counter() - start
    vec_env.close()
    return num_envs * steps / elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(envs.ENVPOOL_TASKS), help="comma list (default: all of "
                        "envs.ENVPOOL_TASKS)")
    parser.add_argument("--steps", type=int, default=2000, help="steps of each env per measurement (default 2000)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, help="also write the measurements here")
    args = parser.parse_args(argv)
    chosen = args.tasks.split(",")
    if unknown := [task for task in chosen if task not in envs.ENVPOOL_TASKS]:
        parser.error(f"--tasks: {unknown[0]!r} is not one EnvPool runs here; choose from "
                     f"{', '.join(envs.ENVPOOL_TASKS)}")
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be at least 1")
    print(f"{'task':<16} {'envs':>5} {'gymnasium':>12} {'EnvPool':>12} {'ratio':>8}")
    rows = []
    for task in chosen:
        task_envs = tasks.task_settings(task).get("num_envs", ppo_clip.Args.num_envs)
        for count in (1, 25 * task_envs):
            measured = {"gymnasium": [], "envpool": []}
            steps = max(20, args.steps // 25) if count > 1 else args.steps  # about as many env steps
            for repeat in range(args.repeats):
                for backend in (("gymnasium", "envpool") if repeat % 2 == 0 else ("envpool", "gymnasium")):
                    measured[backend].append(steps_per_second(task, backend, count, steps))
            gym_sps, pool_sps = (statistics.median(measured[b]) for b in ("gymnasium", "envpool"))
            print(f"{task:<16} {count:>5} {gym_sps:>12,.0f} {pool_sps:>12,.0f} {pool_sps / gym_sps:>7.2f}×")
            rows.append({"task": task, "num_envs": count, "steps": steps, "gymnasium": gym_sps, "envpool": pool_sps})
    if args.json:
        import machine

        args.json.write_text(json.dumps({"repeats": args.repeats, "rows": rows, "machine": machine.context()},
                                        indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
