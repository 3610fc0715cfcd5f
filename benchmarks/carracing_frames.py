"""CarRacing-v3 from gymnasium (the project's env) and from EnvPool: their processed frames side by side, and steps/s.

    python benchmarks/carracing_frames.py --out benchmarks/carracing_frames.png

EnvPool runs CarRacing-v3 in C++ (its own Box2D and renderer), but `--env-backend envpool` does not offer it: Box2D
state cannot be set, so it cannot be checked step by step against gymnasium's, and a learning check of it costs hours
a run. This script shows what a run would see from each: the first frame after a reset and the frame after --steps
steps of the same actions (gas, a little left), each as the pixel pipeline makes it (envs.pixel_pipeline: 64×64 by
area interpolation, BT.601 grayscale; for EnvPool's 96×96 RGB frames the same two OpenCV calls). The two draw
different tracks from one seed (their generators differ), so the frames show the look (scale, colours, the
dashboard), not the same place. Steps per second are of one env each with those actions, frame processing included.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402

ACTION = np.array([-0.1, 0.5, 0.0], np.float32)  # steer a little left, half gas, no brake


def gymnasium_frames(seed: int, steps: int) -> tuple[list[np.ndarray], float]:
    """The pipeline's newest frame after the reset and after `steps` steps, and steps per second."""
    env = envs.make_env("CarRacing-v3", pixels=True)()
    observation, _ = env.reset(seed=seed)
    frames = [observation[-1]]
    start = time.perf_counter()
    for _ in range(steps):
        observation, *_ = env.step(ACTION)
    elapsed = time.perf_counter() - start
    env.close()
    return frames + [observation[-1]], steps / elapsed


def envpool_frames(seed: int, steps: int) -> tuple[list[np.ndarray], float]:
    import cv2
    import envpool

    def processed(observation: np.ndarray) -> np.ndarray:
        small = cv2.resize(observation[0], (envs.FRAME_SIZE, envs.FRAME_SIZE), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)

    env = envpool.make_gymnasium("CarRacing-v3", num_envs=1, seed=seed)
    observation, _ = env.reset()
    frames = [processed(observation)]
    start = time.perf_counter()
    for _ in range(steps):
        observation, *_ = env.step(ACTION[None])
        frame = processed(observation)
    elapsed = time.perf_counter() - start
    env.close()
    return frames + [frame], steps / elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "carracing_frames.png")
    parser.add_argument("--steps", type=int, default=300, help="steps before the second frame (default 300)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="measurements of steps/s of each, alternating "
                        "(default 3; the frames are the first's)")
    parser.add_argument("--json", type=Path, help="also write the steps/s measured here")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be at least 1")
    try:
        import envpool  # noqa: F401
    except ImportError as error:
        raise SystemExit(f"carracing_frames.py: error: it needs the envpool package ({error})") from None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    measure = {"gymnasium": gymnasium_frames, "envpool": envpool_frames}
    frames, rates = {}, {backend: [] for backend in measure}
    for repeat in range(args.repeats):
        for backend in measure if repeat % 2 == 0 else list(measure)[::-1]:
            backend_frames, rate = measure[backend](args.seed, args.steps)
            frames.setdefault(backend, backend_frames)
            rates[backend].append(rate)
    shown = {f"{name} {metadata.version(backend)}": (frames[backend], statistics.median(rates[backend]))
             for backend, name in (("gymnasium", "gymnasium"), ("envpool", "EnvPool"))}
    figure, axes = plt.subplots(2, 2, figsize=(5.2, 5.6))
    for row, (name, (frames_shown, rate)) in enumerate(shown.items()):
        whens = ("after reset", f"after {args.steps} steps")
        for column, (frame, when) in enumerate(zip(frames_shown, whens, strict=True)):
            axes[row, column].imshow(frame, cmap="gray", vmin=0, vmax=255)
            axes[row, column].set_title(f"{name}, {when}", fontsize=8)
            axes[row, column].axis("off")
        print(f"{name}: {rate:,.0f} steps/s (one env, frames processed)")
    figure.suptitle("CarRacing-v3 as the pixel pipeline makes it (64×64 grayscale)", fontsize=9)
    figure.tight_layout()
    figure.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    if args.json:
        import machine

        args.json.write_text(json.dumps({"steps": args.steps, "repeats": args.repeats, "steps_per_second": rates,
                                         "machine": machine.context()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
