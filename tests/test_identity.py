"""Training is byte-identical to aa15264's: episodes.csv and updates.csv of runs and a population made by aa15264's
code (tests/fixtures/aa15264/training/README.md) against the same runs made now, on a CPU like the one that made
them (elsewhere float32 rounding may differ: docs/runs.md)."""

import os
import subprocess
import sys

import pytest

import runs
from conftest import ROOT

FIXTURES = ROOT / "tests" / "fixtures" / "aa15264" / "training"
MADE_ON = {"cpu": "AMD EPYC", "cpu_capability": "AVX512"}  # the machine that ran aa15264's code for them
CASES = {
    "cartpole": ["ppo_clip.py", "--env-id", "CartPole-v1", "--total-timesteps", "12288"],
    "pendulum": ["ppo_clip.py", "--env-id", "Pendulum-v1", "--clip-schedule", "zshape", "--total-timesteps", "32768"],
    "acrobot": ["ppo_clip.py", "--env-id", "Acrobot-v1", "--clip-schedule", "movavg", "--total-timesteps", "16384"],
    "acrobot_envpool": ["ppo_clip.py", "--env-id", "Acrobot-v1", "--env-backend", "envpool", "--total-timesteps",
                        "16384"],
    "pop": ["population.py", "--env-id", "CartPole-v1", "--seeds", "1,2", "--total-timesteps", "12288"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", CASES)
def test_training_is_byte_identical_to_aa15264(name, tmp_path):
    here = {key: value for key, value in runs.processor().items() if key in MADE_ON}
    if here != MADE_ON:
        pytest.skip(f"made on {MADE_ON}, not {here}: float32 rounding may differ")
    out = tmp_path / name
    where = ["--out", str(out)] if CASES[name][0] == "population.py" else ["--run-dir", str(out)]
    result = subprocess.run([sys.executable, *CASES[name], "--eval-episodes", "0", *where], cwd=ROOT,
                            capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr
    expected = sorted(path.relative_to(FIXTURES / name) for path in (FIXTURES / name).rglob("*.csv"))
    assert expected and sorted(path.relative_to(out) for path in out.rglob("*.csv")) == expected
    for path in expected:
        assert (out / path).read_bytes() == (FIXTURES / name / path).read_bytes(), path
