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


def throughput(task, iterations, ours, sb3, compiled=None, machine=None):
    def results(rates):
        return [{"steps": 1000, "sps": rate, "peak_rss_mb": 300.0 + i, "rss_first_half_end_mb": 290.0,
                 "rss_second_half_end_mb": 291.0} for i, rate in enumerate(rates)]
    measured = {"task": task, "iterations": iterations, "repeats": len(ours), "ours": results(ours),
                "sb3": results(sb3), "ceiling": results([5000.0]), "machine": machine}
    if compiled:
        measured["ours-compile"] = results(compiled)
    return measured


def test_ratios_are_per_repeat_side_by_side_and_the_floor_divides_sb3s_time():
    short = throughput("Pendulum-v1", 2, ours=[200.0, 300.0, 240.0], sb3=[100.0, 200.0, 120.0],
                       compiled=[100.0, 150.0, 120.0])
    long = throughput("Pendulum-v1", 8, ours=[400.0], sb3=[100.0])
    rows = tables.throughput_table([long, short]).splitlines()[2:]
    # per-repeat ratios 2.0, 1.5, 2.0: median 2.0, not the ratio of medians (240 / 120 = 2.0 by chance) or of means
    assert rows[0] == ("| Pendulum-v1 | 1,000 (2 iterations) | 3 | 240 (200–300) | 120 (100–150) | 120 (100–200) | "
                       "**2.00× (1.50–2.00)** | 1.00× (0.75–1.00) | 5,000 |")
    assert rows[1].startswith("| Pendulum-v1 | 1,000 (8 iterations) | 1 | 400 | — | 100 | **4.00×** | — |")
    breakdown = {"task": "Pendulum-v1", "batch_size": 1000, "floor": 0.002, "gradient_steps": 10}
    # the measurement with the most repeats: SB3 at 120 steps/s is 8,333 ms per 1,000 steps, the floor 2,000 ms
    assert tables.floor_table([long, short], [breakdown]).splitlines()[2] == (
        "| Pendulum-v1 | 8,333 ms | 4,167 ms | 2 ms | **4166.67×** |")
    assert tables.memory_table([short, long]).splitlines()[2] == (
        "| Pendulum-v1 | 300 MiB | — | 300 MiB | 290 MiB, 291 MiB |")


def test_the_machines_list_names_each_machine_and_commit_once():
    here = {"cpu": "AMD EPYC", "cpu_count": 2, "versions": {"python": "3.11.7", "torch": "2.13.0"}, "commit": "abc1234",
            "dirty": False}
    lines = tables.machines_list({"ours and SB3": [throughput("CartPole-v1", 2, [1.0], [1.0], machine=here)] * 2,
                                  "where the time goes": [{"machine": {**here, "dirty": True}}],
                                  "many runs in one process": [{}],
                                  "the update": [{"machine": {**here, "cpu_capability": "AVX512"}}]}).splitlines()
    assert lines == ["- AMD EPYC, 2 cores, Python 3.11.7, torch 2.13.0, commit abc1234: ours and SB3",
                     "- AMD EPYC, 2 cores, Python 3.11.7, torch 2.13.0, commit abc1234 with local changes: where the "
                     "time goes", "- not recorded: many runs in one process",
                     "- AMD EPYC (AVX512 kernels), 2 cores, Python 3.11.7, torch 2.13.0, commit abc1234: the update"]
