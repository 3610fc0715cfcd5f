"""Throughput of ppo_clip.py against Stable-Baselines3's PPO at the study's settings, side by side.

    pip install -r benchmarks/requirements.txt
    python benchmarks/throughput.py --task CartPole-v1
    python benchmarks/throughput.py --task HopperBulletEnv-v0 --iterations 2 --repeats 3

For one task, both implementations train with the same settings (envs, n_steps, minibatch, epochs, network,
normalisation, time feature, gSDE) for the same number of iterations, so they do the same work: the same env steps
and the same gradient steps on the same number of samples. Each measurement runs in a fresh process with one torch
thread; the two implementations alternate (and swap who goes first every repeat) so that a machine that is busier
at one moment penalises both. Env steps per second count construction, rollout and update; imports are left out.

Printed: each implementation's env-steps/s (median and range over repeats), the ratio ours/SB3 (median and range
of the per-repeat ratios), and with --compile the same for ours with --compile; the ceiling (the same vector env
stepped with random actions, no learning; for CarRacing also with gymnasium's own env class, which SB3 steps, where
ours draws the same frames faster); and the peak RSS of each process with its RSS at the end of the first and
second half of the run (memory that keeps growing shows up as a second half well above the first).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def config_for(task: str, iterations: int):
    """The study's settings for `task` (ppo_clip.Args), for a run of `iterations` iterations. A task that is not one
    exits with the trainer's message."""
    import configuration
    import ppo_clip

    try:
        config = configuration.resolve_flags(ppo_clip.Args, ["--env-id", task])
    except configuration.UsageError as error:
        raise SystemExit(f"{Path(sys.argv[0]).name}: error: {str(error).replace('--env-id', '--task')}") from None
    config.total_timesteps = iterations * config.num_envs * config.num_steps
    return config


class RssSampler(threading.Thread):
    """Resident set size of this process, sampled every 0.2 s."""

    def __init__(self):
        super().__init__(daemon=True)
        self.samples = []
        self.running = True

    def run(self):
        page = resource.getpagesize()
        while self.running:
            with open("/proc/self/statm") as file:
                self.samples.append((time.perf_counter(), int(file.read().split()[1]) * page / 2**20))
            time.sleep(0.2)

    def summary(self, start: float, end: float) -> dict:
        self.running = False
        middle = (start + end) / 2
        first = [rss for t, rss in self.samples if t <= middle] or [0.0]
        second = [rss for t, rss in self.samples if t > middle] or first
        return {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "rss_first_half_end_mb": first[-1], "rss_second_half_end_mb": second[-1]}


def measure_ours(config, vector_env: str, flags: tuple = ()) -> None:
    import dataclasses

    import ppo_clip
    import runs

    config = dataclasses.replace(config, progress=False, checkpoint_interval=1e9, vector_env=vector_env,
                                 compile="--compile" in flags)
    with tempfile.TemporaryDirectory() as run_dir:
        ppo_clip.train(config, runs.Run(config, Path(run_dir)))


def measure_sb3(config, vector_env: str) -> None:
    sb3_model(config, vector_env).learn(total_timesteps=config.total_timesteps)


def sb3_model(config, vector_env: str = "sync"):
    """Stable-Baselines3's PPO with the settings `config` (ppo_clip.Args): the same envs and wrappers (Monitor
    first, so that its episode returns are the raw ones), normalisation, network, gSDE and hyperparameters."""
    import gymnasium as gym
    import torch.nn as nn
    from sb3_contrib.common.wrappers import TimeFeatureWrapper
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    import envs
    import tasks

    def make():
        tasks.register(config.env_id)
        env = Monitor(gym.make(config.env_id))
        if config.time_feature:
            env = TimeFeatureWrapper(env)
        if config.pixels:
            env = envs.pixel_pipeline(env)
        return env

    venv = (DummyVecEnv if vector_env == "sync" else SubprocVecEnv)([make] * config.num_envs)
    if config.normalize:
        venv = VecNormalize(venv, gamma=config.gamma)
    learning_rate = config.learning_rate
    if config.lr_schedule == "linear":
        learning_rate = lambda progress_remaining, lr=config.learning_rate: lr * progress_remaining  # noqa: E731
    policy_kwargs = {
        "net_arch": {"pi": list(config.net_arch), "vf": list(config.net_arch)},
        "activation_fn": {"tanh": nn.Tanh, "relu": nn.ReLU}[config.activation],
        "ortho_init": config.ortho_init,
    }
    if config.use_sde or not config.pixels:
        policy_kwargs["log_std_init"] = config.log_std_init
    return PPO("CnnPolicy" if config.pixels else "MlpPolicy", venv, learning_rate=learning_rate,
               n_steps=config.num_steps, batch_size=config.minibatch_size, n_epochs=config.update_epochs,
               gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_init,
               ent_coef=config.ent_coef, vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm,
               use_sde=config.use_sde, sde_sample_freq=config.sde_sample_freq, policy_kwargs=policy_kwargs,
               seed=config.seed, device="cpu", verbose=0)


def measure_ceiling(config, vector_env: str, gymnasium_classes: bool = False) -> None:
    import envs

    if gymnasium_classes:  # the env as gymnasium has it, as SB3 steps it (no faster replacement class)
        envs.FASTER_ENTRY_POINTS.clear()
    vec_env = envs.make_vec_env(config, config.num_envs, vector_env)
    vec_env.action_space.seed(0)
    vec_env.reset(seed=0)
    for _ in range(config.total_timesteps // config.num_envs):
        vec_env.step(vec_env.action_space.sample())
    vec_env.close()


def worker(kind: str, task: str, iterations: int, vector_env: str) -> None:
    import torch

    torch.set_num_threads(1)
    config = config_for(task, iterations)  # imports ppo_clip
    # Imports are not timed. torch imports its compiler stack (~2.5 s here) the first time any optimizer is built,
    # and SB3 imports itself inside measure_sb3: both happen here, before the clock starts.
    import torch._dynamo  # noqa: F401

    if kind == "sb3":
        import sb3_contrib  # noqa: F401
        import stable_baselines3  # noqa: F401
    measure = {"ours": measure_ours, "ours-compile": lambda *args: measure_ours(*args, ("--compile",)),
               "sb3": measure_sb3, "ceiling": measure_ceiling,
               "ceiling-gymnasium": lambda *args: measure_ceiling(*args, gymnasium_classes=True)}[kind]
    sampler = RssSampler()
    sampler.start()
    start = time.perf_counter()
    measure(config, vector_env)
    end = time.perf_counter()
    result = {"kind": kind, "steps": config.total_timesteps, "seconds": end - start,
              "sps": config.total_timesteps / (end - start), **sampler.summary(start, end)}
    print("RESULT " + json.dumps(result))


def run_worker(kind: str, task: str, iterations: int, vector_env: str) -> dict:
    process = subprocess.run([sys.executable, __file__, "--worker", kind, "--task", task, "--iterations",
                              str(iterations), "--vector-env", vector_env], capture_output=True, text=True, cwd=ROOT)
    lines = [line for line in process.stdout.splitlines() if line.startswith("RESULT ")]
    if process.returncode != 0 or not lines:
        raise SystemExit(f"{kind} worker failed:\n{process.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def gym_spec_replaced(task: str) -> bool:
    """Whether our make_env steps a faster class than gymnasium's own for this task (CarRacing)."""
    import gymnasium as gym

    import envs
    import tasks

    tasks.register(task)
    return envs.env_spec(task).entry_point != gym.spec(task).entry_point


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):,.0f} ({min(values):,.0f}–{max(values):,.0f})"


def summary(results: dict, kinds: tuple, args: argparse.Namespace) -> str:
    """The measurements as main() prints them: steps/s of each, the ratios to SB3, the ceilings and the memory."""
    steps = results["ours"][0]["steps"]
    lines = [f"{args.task}: {args.iterations} iterations = {steps:,} env steps per measurement, {args.repeats} "
             f"repeats, {args.vector_env} envs, 1 torch thread, {platform.processor() or platform.machine()}, "
             f"Python {platform.python_version()}"]
    for kind in kinds:
        lines.append(f"  {kind:<13}{spread([r['sps'] for r in results[kind]])} steps/s")
    for kind in kinds[:-1]:
        ratios = [o["sps"] / s["sps"] for o, s in zip(results[kind], results["sb3"], strict=True)]
        lines.append(f"  ratio {kind + '/SB3':<17}{statistics.median(ratios):.2f}× "
                     f"({min(ratios):.2f}–{max(ratios):.2f})")
    lines.append(f"  ceiling      {results['ceiling'][0]['sps']:,.0f} steps/s (env only, random actions)")
    if "ceiling-gymnasium" in results:
        lines.append(f"  ceiling      {results['ceiling-gymnasium'][0]['sps']:,.0f} steps/s with gymnasium's own env "
                     "class (the one SB3 steps)")
    for kind in kinds:
        last = results[kind][-1]
        lines.append(f"  memory {kind:>12}: peak RSS {last['peak_rss_mb']:.0f} MiB; RSS at the end of the first half "
                     f"{last['rss_first_half_end_mb']:.0f} MiB, of the second {last['rss_second_half_end_mb']:.0f} MiB")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="CartPole-v1", help="a task of the study (default: CartPole-v1)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="PPO iterations per measurement (default: enough for ~20k steps, at least 2)")
    parser.add_argument("--repeats", type=int, default=3, help="measurements of each implementation (default: 3)")
    parser.add_argument("--vector-env", choices=("sync", "async"), default="sync",
                        help="sync: every env in the trainer's process (ours sync, SB3 DummyVecEnv); async: one "
                             "process per env (ours async, SB3 SubprocVecEnv) (default: sync)")
    parser.add_argument("--compile", action="store_true",
                        help="also measure ours with --compile (its compilation time included)")
    parser.add_argument("--json", type=Path, help="also write the measurements here")
    parser.add_argument("--worker", choices=("ours", "ours-compile", "sb3", "ceiling", "ceiling-gymnasium"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    for flag, value in (("--iterations", args.iterations), ("--repeats", args.repeats)):
        if value is not None and value < 1:
            parser.error(f"{flag} must be at least 1, got {value}")
    if args.iterations is None:
        batch = config_for(args.task, 1).total_timesteps
        args.iterations = max(2, round(20_000 / batch))
    if args.worker:
        worker(args.worker, args.task, args.iterations, args.vector_env)
        return 0

    kinds = ("ours", "ours-compile", "sb3") if args.compile else ("ours", "sb3")
    results = {kind: [] for kind in kinds}
    for repeat in range(args.repeats):
        for kind in kinds if repeat % 2 == 0 else kinds[::-1]:
            results[kind].append(run_worker(kind, args.task, args.iterations, args.vector_env))
            print(f"  repeat {repeat + 1} {kind:>12}: {results[kind][-1]['sps']:,.0f} steps/s", file=sys.stderr)
    ceilings = ["ceiling"]
    if gym_spec_replaced(args.task):
        ceilings.append("ceiling-gymnasium")
    for kind in ceilings:
        results[kind] = [run_worker(kind, args.task, args.iterations, args.vector_env)]

    print(summary(results, kinds, args))
    if args.json:
        from importlib import metadata

        import machine

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "task": args.task, "iterations": args.iterations, "repeats": args.repeats, "vector_env": args.vector_env,
            "machine": machine.context(), "stable-baselines3": metadata.version("stable-baselines3"), **results},
            indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
