"""Whole training runs of this commit against an earlier commit's, alternating, on one core.

    python benchmarks/train_against.py --against aa15264 --repeats 3 --json benchmarks/measurements/train_against/m.json

Two cases, each a fresh process per run, with one torch thread and OMP_NUM_THREADS=1:
- CartPole-v1 single: `python ppo_clip.py` at the study's settings (100,000 steps, 8 envs × 32 steps, 20 epochs);
- Pendulum-v1 population of 25: `python population.py --env-id Pendulum-v1` with 25 constant members, seeds 1-25, at
  the study's settings for `--pendulum-iterations` iterations (16,384 steps each per member).
The earlier commit runs from a temporary git worktree of it. Each repeat runs every case with both commits, one after
the other, so that whatever the machine does meanwhile falls on both alike; the time is the run's own
`train_seconds` (summary.json: from its start to its end, without the interpreter's and the imports' start-up). The
ratio of the medians is what the refactor of issue 50 is held to (within 10%).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

import machine  # noqa: E402

CASES = {
    "CartPole-v1 single run": ["ppo_clip.py", "--env-id", "CartPole-v1", "--eval-episodes", "0"],
    "Pendulum-v1 population of 25": ["population.py", "--env-id", "Pendulum-v1", "--eval-episodes", "0",
                                     "--members", ",".join(f"constant:{seed}" for seed in range(1, 26))],
}


def command(case: str, out: Path, pendulum_iterations: int) -> list[str]:
    flags = CASES[case]
    if flags[0] == "population.py":
        return [*flags, "--total-timesteps", str(16_384 * pendulum_iterations), "--out", str(out)]
    return [*flags, "--run-dir", str(out)]


def train_seconds(tree: Path, case: str, pendulum_iterations: int) -> float:
    """One run of `case` with the code in `tree`: its train_seconds (the first member's, for a population)."""
    with tempfile.TemporaryDirectory() as out:
        result = subprocess.run([sys.executable, *command(case, Path(out) / "run", pendulum_iterations)], cwd=tree,
                                capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        if result.returncode:
            raise SystemExit(f"{case} at {tree}: exit {result.returncode}: {result.stderr.strip()[-500:]}")
        summary = next(Path(out).glob("**/summary.json"))
        return json.loads(summary.read_text())["train_seconds"]


def measure(against: Path, repeats: int, pendulum_iterations: int) -> dict:
    seconds = {case: {"against": [], "this": []} for case in CASES}
    for repeat in range(repeats):
        for case in CASES:
            for name, tree in (("against", against), ("this", ROOT)):
                seconds[case][name].append(train_seconds(tree, case, pendulum_iterations))
                print(f"repeat {repeat + 1}: {case}, {name}: {seconds[case][name][-1]:.1f} s", flush=True)
    return {"repeats": repeats, "pendulum_iterations": pendulum_iterations,
            "cases": [{"case": case, "command": " ".join(["python", *command(case, Path("OUT"), pendulum_iterations)]),
                       "train_seconds": seconds[case]} for case in CASES]}


def report(result: dict, commit: str) -> str:
    lines = []
    for case in result["cases"]:
        median = {name: statistics.median(values) for name, values in case["train_seconds"].items()}
        lines.append(f"{case['case']}: {commit} {median['against']:.1f} s, this commit {median['this']:.1f} s "
                     f"(medians of {result['repeats']}): {median['this'] / median['against']:.3f}×")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--against", required=True, metavar="COMMIT", help="the earlier commit")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each case with each commit (default: 3)")
    parser.add_argument("--pendulum-iterations", type=int, default=1,
                        help="iterations of the Pendulum-v1 population (default: 1)")
    parser.add_argument("--json", type=Path, help="also write the measurement here")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.pendulum_iterations < 1:
        parser.error("--repeats and --pendulum-iterations must be at least 1")
    with machine.worktree(args.against) as tree:
        result = measure(tree, args.repeats, args.pendulum_iterations)
    print(report(result, args.against))
    if args.json:
        machine.write(args.json, {**result, "against": args.against})
    return 0


if __name__ == "__main__":
    sys.exit(main())
