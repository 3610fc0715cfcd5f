import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# A CartPole run small enough for a test: 8 envs × 32 steps = 256 per iteration, 4 iterations.
TINY = ["--env-id", "CartPole-v1", "--total-timesteps", "1024", "--eval-episodes", "0"]


@pytest.fixture
def cli(capsys):
    """Run ppo_clip.main in this process; returns (exit code, stdout, stderr)."""
    import ppo_clip

    def run(*args):
        code = ppo_clip.main([str(arg) for arg in args])
        out = capsys.readouterr()
        return code, out.out, out.err

    return run


def read_episodes(run_dir) -> list[dict]:
    """The rows of a run's episodes.csv, as dicts of strings."""
    with open(Path(run_dir) / "episodes.csv", newline="") as file:
        return list(csv.DictReader(file))


def scalars(run_dir, tag: str) -> list:
    """The TensorBoard events of one scalar tag in a run directory (event.step, event.value)."""
    return events(run_dir).Scalars(tag)


def events(run_dir) -> EventAccumulator:
    """All of a run directory's TensorBoard events, loaded."""
    accumulator = EventAccumulator(str(run_dir))
    accumulator.Reload()
    return accumulator


def resolve(*argv):
    """The run settings that `python ppo_clip.py ARGV` trains with, as saved in config.json."""
    import configuration
    import ppo_clip

    return configuration.saved_settings(configuration.resolve_flags(ppo_clip.Args, argv))


@pytest.fixture
def figures(monkeypatch):
    """What report.py's figures show, by file name: each axes' title, legend labels and y tick labels."""
    from reporting import figures as drawing

    shown, save = {}, drawing.save_figure

    def record(figure, path):
        shown[path.name] = [{"title": ax.get_title(), "y": [label.get_text() for label in ax.get_yticklabels()],
                             "legend": [text.get_text() for text in ax.get_legend().get_texts()]
                             if ax.get_legend() else []} for ax in figure.axes]
        return save(figure, path)

    monkeypatch.setattr(drawing, "save_figure", record)
    return shown


def python(*args, **kwargs):
    """ppo_clip.py in a subprocess (for signals and exit codes), from the repository root."""
    return subprocess.run([sys.executable, str(ROOT / "ppo_clip.py"), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, **kwargs)


def make_run(root, env_id, schedule, seed, returns, finished=True, total=10_000, truncation_bootstrap=True,
             clip_ranges=(0.2, 0.15, 0.1, 0.12), summary=False, config=None):
    """A run directory as ppo_clip.py writes it, for report.py; `summary`: finished as in results/ (summary.json, no
    checkpoint); `config`: more settings for config.json."""
    from runs import CHECKPOINT_FORMAT, NO_BOOTSTRAP_SUFFIX

    run_dir = root / f"{env_id}__{schedule}__{seed}{'' if truncation_bootstrap else NO_BOOTSTRAP_SUFFIX}"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(
        {"env_id": env_id, "clip_schedule": schedule, "seed": seed, "total_timesteps": total,
         "truncation_bootstrap": truncation_bootstrap, **(config or {})}))
    with open(run_dir / "episodes.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["global_step", "return", "length"])
        steps = np.linspace(total / len(returns), total, len(returns)).astype(int)
        writer.writerows([step, ret, 10] for step, ret in zip(steps, returns, strict=True))
    with open(run_dir / "updates.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["global_step", "clip_range"])
        steps = np.linspace(total / len(clip_ranges), total, len(clip_ranges)).astype(int)
        writer.writerows(zip(steps, clip_ranges, strict=True))
    if summary:
        (run_dir / "summary.json").write_text(json.dumps({"finished": True, "train_seconds": 90.0}))
    else:
        torch.save({"format": CHECKPOINT_FORMAT, "finished": finished}, run_dir / "checkpoint.pt")
    return run_dir


def finish(process, timeout=300):
    """A started process's exit code, stdout and stderr, once it ends."""
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out, err


def wait_until(condition, process, timeout=120):
    """Poll `condition` while `process` runs: it must not end first."""
    deadline = time.time() + timeout
    while not condition():
        assert process.poll() is None, "the run ended before it could be interrupted"
        assert time.time() < deadline
        time.sleep(0.02)


def episode_rows(run_dir):
    """The episodes that a run has logged so far."""
    path = run_dir / "episodes.csv"
    return path.read_text().count("\n") - 1 if path.exists() else 0


def checkpoint_step(run_dir):
    """The step of a run's last checkpoint; 0 while it has none (or one is being written)."""
    try:
        return torch.load(run_dir / "checkpoint.pt", weights_only=True)["global_step"]
    except Exception:
        return 0


def start(*args):
    """ppo_clip.py started in a subprocess (without evaluation), to be signalled or waited for with `finish`."""
    return subprocess.Popen([sys.executable, str(ROOT / "ppo_clip.py"), "--eval-episodes", "0", *map(str, args)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def assert_same_run(resumed_dir, reference_dir):
    """Two finished runs ended alike: the same weights, normalisation statistics, schedule state and episodes."""
    resumed = torch.load(resumed_dir / "checkpoint.pt", weights_only=True)
    reference = torch.load(reference_dir / "checkpoint.pt", weights_only=True)
    assert resumed["finished"] and reference["finished"]
    assert resumed["global_step"] == reference["global_step"]
    assert resumed["agent"].keys() == reference["agent"].keys()
    for name, tensor in reference["agent"].items():
        assert torch.equal(resumed["agent"][name], tensor), name
    assert resumed["normalization"] == reference["normalization"]
    assert resumed["schedule"] == reference["schedule"]
    assert (resumed_dir / "episodes.csv").read_text() == (reference_dir / "episodes.csv").read_text()
