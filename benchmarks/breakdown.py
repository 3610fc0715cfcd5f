"""Where the time of one PPO iteration goes, at a task's study settings, and the floor under it.

    python benchmarks/breakdown.py --task CartPole-v1
    python benchmarks/breakdown.py --task HopperBulletEnv-v0 --sb3-sps 520

One torch thread, sync vector env, the pieces of ppo_clip.py called in a loop: `collect_rollout` (and the part of
it spent inside the vector env's step), `compute_gae` and `ppo_update` (eager, and with --compile also with its
`compiled` loss).

The floor is what an iteration would cost if everything but the env and the arithmetic were free: the env's share
of the rollout, plus the time the profiler finds in the kernels of the networks (matrix products, convolutions,
activations and their gradients) and of Adam during a rollout and an update. Any implementation that runs the same
networks through the same libraries on the same machine pays at least that. Given SB3's steps/s (from
throughput.py) it also prints the largest ratio ours/SB3 that the floor leaves possible.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from throughput import config_for  # noqa: E402

import envs  # noqa: E402
import ppo_clip  # noqa: E402
import runs  # noqa: E402

# The networks' arithmetic and Adam's, as ATen names their kernels on CPU: what is left of a step once every
# Python, dispatch, autograd and bookkeeping cost between kernels is gone. (A kernel's time includes its own call
# overhead, a few µs, which is most of it for the rollout's 8-row matrices.)
ARITHMETIC_KERNELS = {
    "aten::mm", "aten::addmm", "aten::bmm", "aten::tanh", "aten::tanh_backward", "aten::relu", "aten::clamp_min",
    "aten::threshold_backward", "aten::mkldnn_convolution", "aten::convolution_backward", "aten::_fused_adam_",
}


def kernel_seconds(function) -> float:
    """Seconds spent in ARITHMETIC_KERNELS during one call of `function`, under the profiler."""
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        function()
    kernels = sum(event.self_cpu_time_total for event in profiler.key_averages() if event.key in ARITHMETIC_KERNELS)
    return kernels / 1e6


class TimedSteps:
    """A vector env whose step() adds up the time spent in it."""

    def __init__(self, vec_env):
        self.vec_env, self.seconds = vec_env, 0.0

    def step(self, actions):
        start = time.perf_counter()
        result = self.vec_env.step(actions)
        self.seconds += time.perf_counter() - start
        return result

    def __getattr__(self, name):
        return getattr(self.vec_env, name)


def timed(function, repeats: int) -> float:
    """Seconds per call, after one untimed call."""
    function()
    start = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - start) / repeats


def breakdown(task: str, repeats: int | None, with_compile: bool) -> dict:
    """Seconds per iteration of each piece (see the module docstring), each timed over `repeats` calls (None:
    enough for ~8k env steps, at least 1)."""
    torch.set_num_threads(1)
    config = config_for(task, 1)
    batch_size = config.num_envs * config.num_steps
    repeats = repeats or max(1, 8192 // batch_size)
    device = torch.device("cpu")
    vec_env = TimedSteps(envs.make_vec_env(config, config.num_envs, "sync"))
    agent = ppo_clip.make_agent(config, vec_env.single_observation_space, vec_env.single_action_space, device)
    optimizer = ppo_clip.make_optimizer(agent, config)
    buffer = ppo_clip.RolloutBuffer(config.num_steps, config.num_envs, vec_env.single_observation_space,
                                    vec_env.single_action_space, device)
    obs, _ = vec_env.reset(seed=config.seed)
    state = {"next_obs": envs.obs_to_tensor(obs, device)}

    def rollout():
        state["next_obs"], _ = ppo_clip.collect_rollout(vec_env, agent, buffer, state["next_obs"], 0, device,
                                                        config.sde_sample_freq)

    def gae():
        state["advantages"], state["returns"] = ppo_clip.compute_gae(
            buffer.rewards, buffer.values, ppo_clip.bootstrap_values(buffer), buffer.dones, config.gamma,
            config.gae_lambda)

    def update(loss_function=ppo_clip.minibatch_loss, update_config=config):
        ppo_clip.ppo_update(agent, optimizer, buffer, state["advantages"], state["returns"], config.clip_init,
                            update_config, loss_function)

    seconds = {"rollout": timed(rollout, repeats)}
    seconds["env_in_rollout"] = vec_env.seconds / (repeats + 1)  # timed() made one call more than it timed
    seconds.update(gae=timed(gae, repeats), update=timed(update, repeats))
    if with_compile:
        loss_function = runs.compiled(ppo_clip.minibatch_loss)
        seconds["update_compiled"] = timed(lambda: update(loss_function), repeats)
    seconds["rollout_kernels"] = kernel_seconds(rollout)
    # Every epoch runs the same kernels on the same shapes: one is profiled (a profile of all of them can take GBs).
    one_epoch = dataclasses.replace(config, update_epochs=1)
    seconds["update_kernels"] = kernel_seconds(lambda: update(update_config=one_epoch)) * config.update_epochs
    vec_env.close()
    seconds["floor"] = seconds["env_in_rollout"] + seconds["rollout_kernels"] + seconds["update_kernels"]
    return {"config": config, "batch_size": batch_size,
            "gradient_steps": config.update_epochs * (batch_size // config.minibatch_size), **seconds}


def report(result: dict, sb3_sps: float | None) -> str:
    config, batch_size, steps = result["config"], result["batch_size"], result["gradient_steps"]
    per_1000 = {key: value / batch_size * 1e6 for key, value in result.items() if isinstance(value, float)}
    total = per_1000["rollout"] + per_1000["gae"] + per_1000["update"]
    lines = [
        f"{config.env_id}: {config.num_envs} envs × {config.num_steps} steps, {config.update_epochs} "
        f"epochs of minibatch {config.minibatch_size} ({steps} gradient steps per iteration), 1 torch thread, "
        f"{platform.processor() or platform.machine()}",
        "  per 1,000 env steps:",
        f"    rollout   {per_1000['rollout']:8.1f} ms   in the env {per_1000['env_in_rollout']:.1f} ms, "
        f"kernels {per_1000['rollout_kernels']:.1f} ms",
        f"    GAE       {per_1000['gae']:8.1f} ms",
        f"    update    {per_1000['update']:8.1f} ms   {result['update'] / steps * 1e3:.2f} ms a gradient step, "
        f"kernels {per_1000['update_kernels']:.1f} ms ({result['update_kernels'] / steps * 1e3:.2f} a step)",
    ]
    if "update_compiled" in per_1000:
        lines.append(f"    update, --compile {per_1000['update_compiled']:.1f} ms   "
                     f"{result['update_compiled'] / steps * 1e3:.2f} ms a gradient step (compiled, warm)")
    lines += [f"    total     {total:8.1f} ms   {1e3 / total * 1e3:,.0f} steps/s",
              f"    floor     {per_1000['floor']:8.1f} ms   env + kernels: {1e6 / per_1000['floor']:,.0f} "
              "steps/s at most"]
    if sb3_sps:
        sb3_ms = 1e6 / sb3_sps
        lines.append(f"  SB3 at {sb3_sps:,.0f} steps/s takes {sb3_ms:.1f} ms: the floor leaves ours/SB3 at most "
                     f"{sb3_ms / per_1000['floor']:.2f}×, against {sb3_ms / total:.2f}× now")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="CartPole-v1", help="a task of the study (default: CartPole-v1)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed calls of each piece (default: enough for ~8k env steps, at least 1)")
    parser.add_argument("--compile", action="store_true", help="also time the update with the compiled loss")
    parser.add_argument("--sb3-sps", type=float, help="SB3's steps/s on this task (throughput.py), to compare")
    parser.add_argument("--json", type=Path, help="also write the measurement here (seconds per iteration)")
    args = parser.parse_args(argv)
    if args.repeats is not None and args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    result = breakdown(args.task, args.repeats, args.compile)
    print(report(result, args.sb3_sps))
    if args.json:
        import machine

        config = result["config"]
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "task": config.env_id, "num_envs": config.num_envs, "num_steps": config.num_steps,
            "update_epochs": config.update_epochs, "minibatch_size": config.minibatch_size,
            **{key: value for key, value in result.items() if key != "config"}, "machine": machine.context()},
            indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
