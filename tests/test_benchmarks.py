"""The benchmark scripts run and report what they measured (their figures are in benchmarks/README.md)."""

import json
import subprocess
import sys

import pytest
import torch

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))

import breakdown  # noqa: E402

pytestmark = pytest.mark.slow  # trains, starts processes or runs the grid


def test_kernel_time_counts_the_arithmetic_and_nothing_else():
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    assert breakdown.kernel_seconds(lambda: a + b) == 0.0  # bookkeeping-sized elementwise work is not counted
    assert breakdown.kernel_seconds(lambda: [a @ b for _ in range(20)]) > 0.0  # matrix products are


def test_breakdown_of_a_cartpole_iteration():
    # Only that each piece was timed: how they compare depends on the machine and its load, and breakdown.py reports it.
    result = breakdown.breakdown("CartPole-v1", repeats=1, with_compile=False)
    assert result["batch_size"] == 256 and result["gradient_steps"] == 20  # the study's settings
    for piece in ("rollout", "gae", "update", "env_in_rollout", "rollout_kernels", "update_kernels"):
        assert result[piece] > 0, piece
    assert result["floor"] == result["env_in_rollout"] + result["rollout_kernels"] + result["update_kernels"]

    text = breakdown.report(result, sb3_sps=1000.0)
    total_ms = (result["rollout"] + result["gae"] + result["update"]) / 256 * 1e6
    assert f"total     {total_ms:8.1f} ms" in text
    assert f"at most {1e3 / (result['floor'] / 256 * 1e6):.2f}×" in text


def test_throughput_runs_both_implementations_on_the_same_work(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("sb3_contrib")
    out = tmp_path / "throughput.json"
    process = subprocess.run([sys.executable, "benchmarks/throughput.py", "--task", "CartPole-v1", "--iterations",
                              "1", "--repeats", "1", "--json", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert process.returncode == 0, process.stderr[-3000:]
    results = json.loads(out.read_text())
    assert {"ours", "sb3", "ceiling"} <= results.keys()
    for kind in ("ours", "sb3", "ceiling"):
        (measurement,) = results[kind]
        assert measurement["steps"] == 256 and measurement["sps"] > 0, kind
        assert measurement["peak_rss_mb"] > 50, kind
    ratio = results["ours"][0]["sps"] / results["sb3"][0]["sps"]
    assert f"ratio ours/SB3         {ratio:.2f}×" in process.stdout
    assert "ceiling" in process.stdout and "peak RSS" in process.stdout


@pytest.mark.parametrize("script, args, words", [
    ("breakdown.py", ["--task", "Foo-v0"], ["--task 'Foo-v0'", "CartPole-v1"]),
    ("breakdown.py", ["--repeats", "0"], ["--repeats", "at least 1"]),
    ("throughput.py", ["--task", "Foo-v0"], ["--task 'Foo-v0'", "CarRacing-v3"]),
    ("throughput.py", ["--iterations", "0"], ["--iterations", "at least 1"]),
    ("population.py", ["--task", "Foo-v0"], ["--task 'Foo-v0'", "CartPole-v1"]),
    ("population.py", ["--sizes", "1,x"], ["--sizes", "'1,x'"]),
    ("env_backends.py", ["--tasks", "HopperBulletEnv-v0"], ["--tasks", "'HopperBulletEnv-v0'", "Hopper-v5"]),
])
def test_bad_options_name_the_flag(script, args, words):
    process = subprocess.run([sys.executable, f"benchmarks/{script}", *args], cwd=ROOT, capture_output=True,
                             text=True)
    assert process.returncode != 0
    last_line = process.stderr.strip().splitlines()[-1]
    assert "Traceback" not in process.stderr and all(word in last_line for word in words), process.stderr


def test_sb3_learning_writes_its_episodes_as_ppo_clip_does(tmp_path):
    pytest.importorskip("stable_baselines3")
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "sb3_learning.py"), "--task", "CartPole-v1",
                             "--total-timesteps", "2048", "--out", str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "episodes.csv") as file:
        header, *rows = [line.split(",") for line in file.read().splitlines()]
    assert header == ["global_step", "return", "length"] and rows
    assert all(float(ret) == float(length) for _, ret, length in rows)  # CartPole's raw return: +1 a step
    steps = [int(step) for step, _, _ in rows]
    assert steps == sorted(steps) and steps[-1] <= 2048
    assert result.stdout.startswith(f"SB3 PPO on CartPole-v1, seed 1: {len(rows)} episodes, Metric I ")


def test_population_benchmark_times_populations_and_single_runs(tmp_path):
    out = tmp_path / "population.json"
    process = subprocess.run([sys.executable, "benchmarks/population.py", "--task", "CartPole-v1", "--iterations", "1",
                              "--sizes", "2", "--singles", "1", "--json", str(out)], cwd=ROOT, capture_output=True,
                             text=True)
    assert process.returncode == 0, process.stderr[-3000:]
    results = json.loads(out.read_text())
    assert [population["size"] for population in results["populations"]] == [2]
    largest = results["populations"][-1]
    assert largest["steps"] == 256 and all(seconds > 0 for seconds in largest["pieces"].values())
    assert sum(largest["pieces"].values()) == pytest.approx(largest["seconds"])
    single = results["singles"][0]
    ratio = 3600 * 2 / largest["seconds"] * single / 3600
    assert f"{ratio:.2f}×" in process.stdout and "where the time of N = 2 goes" in process.stdout


def test_env_backends_benchmark_steps_both_backends(tmp_path):
    pytest.importorskip("envpool")
    process = subprocess.run([sys.executable, "benchmarks/env_backends.py", "--tasks", "CartPole-v1", "--steps", "50",
                              "--repeats", "1"], cwd=ROOT, capture_output=True, text=True)
    assert process.returncode == 0, process.stderr[-3000:]
    rows = [line.split() for line in process.stdout.splitlines()[1:]]
    assert [row[:2] for row in rows] == [["CartPole-v1", "1"], ["CartPole-v1", "200"]]  # 1 env, 25 × n_envs
    assert all(float(row[2].replace(",", "")) > 0 and row[4].endswith("×") for row in rows)


def test_carracing_frames_figure_shows_both_backends(tmp_path):
    pytest.importorskip("envpool")
    out = tmp_path / "frames.png"
    process = subprocess.run([sys.executable, "benchmarks/carracing_frames.py", "--steps", "5", "--repeats", "2",
                              "--out", str(out), "--json", str(tmp_path / "rates.json")],
                             cwd=ROOT, capture_output=True, text=True)
    assert process.returncode == 0, process.stderr[-3000:]
    assert out.read_bytes().startswith(b"\x89PNG")
    assert [line.split(":")[0] for line in process.stdout.splitlines()[:2]] == ["gymnasium 1.4.0", "EnvPool 1.2.5"]
    saved = json.loads((tmp_path / "rates.json").read_text())
    assert [len(saved["steps_per_second"][backend]) for backend in ("gymnasium", "envpool")] == [2, 2]
    assert saved["machine"]["cpu_count"] >= 1 and saved["machine"]["commit"]
