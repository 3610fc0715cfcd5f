"""benchmarks/README.md's measured tables are what benchmarks/tables.py makes from the saved measurements."""

import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))

import tables  # noqa: E402


def measurement(task, backend, singles, populations, single_env):
    return {"task": task, "env_backend": backend, "compile": True, "iterations": 2, "singles": singles,
            "single_env_seconds": single_env, "populations": [
                {"size": size, "steps": 1000, "seconds": seconds,
                 "pieces": {"env steps": env, "rollout inference": 1.0, "loss and backward": 2.0, "Adam": 0.5,
                            "the rest": seconds - env - 3.5}}
                for size, seconds, env in populations]}


def test_population_ratios_are_runs_per_core_hour_against_single_runs():
    gym = measurement("Pendulum-v1", "gymnasium", [10.0, 12.0], [(1, 11.0, 2.0), (5, 20.0, 8.0)], single_env=1.0)
    pool = measurement("Pendulum-v1", "envpool", [20.0], [(5, 10.0, 2.0)], single_env=4.0)
    rows = tables.population_rows([pool, gym])
    assert [row["backend"] for row in rows] == ["gymnasium", "envpool"]  # gymnasium first, whatever the order
    assert rows[0]["ratios"] == {1: pytest.approx(1.0), 5: pytest.approx(5 * 11.0 / 20.0)}
    assert rows[0]["outside"] == pytest.approx((11.0 - 1.0) * 5 / (20.0 - 8.0))
    assert rows[0]["against_gymnasium"] is None
    assert rows[1]["against_gymnasium"] == pytest.approx(5 * 11.0 / 10.0)  # gymnasium's mean single run
    assert rows[0]["shares"]["env steps"] == pytest.approx(0.4)
    table = tables.population_table([gym, pool]).splitlines()
    assert table[2] == "| Pendulum-v1 | gymnasium | 1,000 | 11.0 s | 1.00× | 2.75× | 4.17× | — |"
    assert table[3] == "| Pendulum-v1 | envpool | 1,000 | 20.0 s | — | 10.00× | 10.00× | 5.50× |"
    shares = tables.population_time_table([gym, pool]).splitlines()
    assert shares[0] == "| task | envs | N | env steps | rollout inference | loss and backward | Adam | the rest |"
    assert shares[2] == "| Pendulum-v1 | gymnasium | 5 | 40% | 5% | 10% | 2% | 42% |"


def test_a_block_without_its_measurement_is_an_error_and_others_are_filled():
    page = "a\n<!-- tables.py: population -->\nold\n<!-- /tables.py -->\nb\n"
    assert tables.filled(page, {"population": "| new |"}) == (
        "a\n<!-- tables.py: population -->\n| new |\n<!-- /tables.py -->\nb\n")
    with pytest.raises(SystemExit, match="'population'"):
        tables.filled(page, {})


def test_the_readme_tables_are_the_measurements():
    assert tables.main(["--check"]) == 0, "run python benchmarks/tables.py"
