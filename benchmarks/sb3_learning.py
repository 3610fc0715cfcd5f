"""Stable-Baselines3's PPO trained on a task with this project's settings for it, as a control for a run of ours:
did a run learn less than the published numbers because of our implementation, or because of the task and settings?

    pip install -r benchmarks/requirements.txt
    python benchmarks/sb3_learning.py --task Hopper-v5 --seed 1 --out runs/sb3/Hopper-v5__1

It trains for the task's full budget (or --total-timesteps) with one torch thread, and writes OUT/episodes.csv as
ppo_clip.py does (global_step, raw return, length of every training episode), so that report.py's Metric I and II
read the same way, and prints them with the steps per second.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

from throughput import config_for, sb3_model


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, help="a task of tasks.STUDY_SETTINGS (its settings are used)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--total-timesteps", type=int, help="default: the task's budget")
    parser.add_argument("--out", type=Path, required=True, help="where episodes.csv goes")
    args = parser.parse_args()

    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    import tasks

    torch.set_num_threads(1)
    config = config_for(args.task, 1)
    config.seed = args.seed
    config.total_timesteps = args.total_timesteps or tasks.task_settings(args.task)["total_timesteps"]
    episodes = []

    class Episodes(BaseCallback):
        def _on_step(self) -> bool:
            episodes.extend((self.num_timesteps, info["episode"]["r"], info["episode"]["l"])
                            for info in self.locals["infos"] if "episode" in info)
            return True

    start = time.time()
    sb3_model(config).learn(total_timesteps=config.total_timesteps, callback=Episodes())
    seconds = time.time() - start
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "episodes.csv", "w", newline="") as file:
        csv.writer(file).writerows([("global_step", "return", "length"), *episodes])
    returns = [ret for _, ret, _ in episodes]
    print(f"SB3 PPO on {args.task}, seed {args.seed}: {len(returns)} episodes, Metric I "
          f"{sum(returns) / len(returns):.1f}, Metric II {sum(returns[-100:]) / len(returns[-100:]):.1f}, "
          f"{config.total_timesteps / seconds:.0f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
