"""CartPole-v1 with the study's settings (100k steps) reaches a last-100 mean return of at least 475.

Seeds 1 to 5 all end at 500.0 with this code (measured when the test was written); the test runs two of them, side
by side in two processes. On CPU a seed gives the same episodes every time, so the result is not a lucky draw.
"""

import pytest

from conftest import finish, read_episodes, start

pytestmark = pytest.mark.slow


def last_100_mean(run_dir):
    returns = [float(row["return"]) for row in read_episodes(run_dir)]
    return sum(returns[-100:]) / len(returns[-100:])


def test_cartpole_reaches_475(tmp_path):
    runs = {seed: start("--seed", seed, "--run-dir", tmp_path / f"seed{seed}") for seed in (1, 2)}
    for seed, process in runs.items():
        code, _, err = finish(process, timeout=600)
        assert code == 0, err
        assert last_100_mean(tmp_path / f"seed{seed}") >= 475, seed
