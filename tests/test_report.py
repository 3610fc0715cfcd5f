"""report.py on synthetic run directories whose returns are known."""

import csv
import json

import numpy as np
import pytest
import torch

import report
from ppo_clip import CHECKPOINT_FORMAT

SEEDS = (1, 2, 3, 4, 5)
# Metric II per seed is exactly LEVEL + offset; the offsets have mean 0, std 1.58 (ddof 1).
OFFSETS = (-2.0, -1.0, 0.0, 1.0, 2.0)
LEVELS = {
    ("CartPole-v1", "constant"): 100.0, ("CartPole-v1", "linear"): 120.0, ("CartPole-v1", "zshape"): 100.0,
    ("HopperBulletEnv-v0", "constant"): 50.0, ("HopperBulletEnv-v0", "linear"): 40.0,
    ("HopperBulletEnv-v0", "zshape"): 80.0,
}


def make_run(root, env_id, schedule, seed, returns, finished=True, total=10_000):
    run_dir = root / f"{env_id}__{schedule}__{seed}"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(
        {"env_id": env_id, "clip_schedule": schedule, "seed": seed, "total_timesteps": total}))
    with open(run_dir / "episodes.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["global_step", "return", "length"])
        steps = np.linspace(total / len(returns), total, len(returns)).astype(int)
        writer.writerows([step, ret, 10] for step, ret in zip(steps, returns, strict=True))
    torch.save({"format": CHECKPOINT_FORMAT, "finished": finished}, run_dir / "checkpoint.pt")
    return run_dir


def synthetic_returns(level, offset):
    """150 episodes: 50 early ones at 0, then 100 at level + offset. Metric I = (level + offset)·2/3."""
    return [0.0] * 50 + [level + offset] * 100


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for (env_id, schedule), level in LEVELS.items():
        for seed, offset in zip(SEEDS, OFFSETS, strict=True):
            if (env_id, schedule, seed) == ("HopperBulletEnv-v0", "zshape", 5):
                continue  # missing
            finished = (env_id, schedule, seed) != ("HopperBulletEnv-v0", "linear", 3)  # interrupted
            make_run(root, env_id, schedule, seed, synthetic_returns(level, offset), finished)
    out = root / "report"
    assert report.main([str(root), "--out", str(out)]) == 0
    return root, out


def read_csv(path):
    with open(path, newline="") as file:
        return list(csv.reader(file))


def test_metric_tables(report_dir):
    _, out = report_dir
    rows = {row[0]: row[1:] for row in read_csv(out / "metric_II.csv")}
    assert read_csv(out / "metric_II.csv")[0] == ["task", "constant", "linear", "zshape"]
    assert rows["CartPole-v1"] == ["100.0 ± 1.6", "120.0 ± 1.6", "100.0 ± 1.6"]
    # HopperBulletEnv linear lost seed 3 (interrupted), zshape seed 5 (missing): 4 seeds each.
    linear = np.array([40 + o for s, o in zip(SEEDS, OFFSETS, strict=True) if s != 3])
    assert rows["HopperBulletEnv-v0"][1] == f"{linear.mean():.1f} ± {linear.std(ddof=1):.1f} (n=4)"
    rows_one = {row[0]: row[1:] for row in read_csv(out / "metric_I.csv")}
    assert rows_one["CartPole-v1"][1] == f"{120 * 2 / 3:.1f} ± {np.std(np.array(OFFSETS) * 2 / 3, ddof=1):.1f}"


def test_best_counts(report_dir):
    _, out = report_dir
    counts = {row[0]: row[1:] for row in read_csv(out / "best_counts.csv")[1:]}
    assert counts == {"constant": ["0", "0"], "linear": ["1", "1"], "zshape": ["1", "1"]}


def test_bootstrap_ci_contains_the_true_difference(report_dir):
    _, out = report_dir
    rows = {(row[0], row[1]): row[2:] for row in read_csv(out / "bootstrap_ci.csv")[1:]}
    difference, low, high, reading = rows[("CartPole-v1", "linear")]
    assert float(difference) == 20.0 and float(low) < 20.0 < float(high) and reading == "better"
    difference, low, high, reading = rows[("CartPole-v1", "zshape")]
    assert float(low) < 0.0 < float(high) and reading == "no clear difference"
    assert rows[("HopperBulletEnv-v0", "zshape")][3] == "better"
    assert ("CartPole-v1", "constant") not in rows


def test_bootstrap_interval_width_is_plausible():
    rng = np.random.default_rng(3)
    x, y = rng.normal(10, 1, 30), rng.normal(0, 1, 30)
    low, high = report.bootstrap_difference(x, y)
    standard_error = np.sqrt(x.var(ddof=1) / 30 + y.var(ddof=1) / 30)
    assert low < x.mean() - y.mean() < high
    assert (high - low) == pytest.approx(2 * 1.96 * standard_error, rel=0.2)


def test_missing_and_incomplete_runs_are_named(report_dir, capsys):
    root, out = report_dir
    text = (out / "report.md").read_text()
    assert "missing: HopperBulletEnv-v0 zshape seed 5" in text
    assert "incomplete (interrupted)" in text and "HopperBulletEnv-v0__linear__3" in text


def test_every_figure_is_written(report_dir):
    _, out = report_dir
    for name in ("curves_classic", "curves_box2d", "curves_pybullet", "schedules", "clipped_objective"):
        data = (out / f"{name}.png").read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000


def test_learning_curve_points():
    run = report.Run("CartPole-v1", "constant", 1, 100, np.array([10, 20, 30, 40]), np.array([1.0, 2.0, 3.0, 5.0]),
                     None)
    values = report.curve(run, np.array([0, 10, 25, 40, 100]), smooth=2)
    assert np.isnan(values[0])
    assert values[1:].tolist() == [1.0, 1.5, 4.0, 4.0]


def test_no_runs_is_an_error(tmp_path):
    assert report.main([str(tmp_path)]) == 1
    assert report.main([str(tmp_path / "absent")]) == 2
