"""The summary page's tables: P(improves) with a task or a seed left out, the missing runs and the compute."""

import csv
import json
import re
from pathlib import Path

import pytest

import report
from conftest import ROOT, make_run
from reporting import words
from schedules import SCHEDULES
from tasks import study_tasks


def table(path: Path) -> dict[str, list[str]]:
    """A Markdown table's rows by their first cell."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    rows = [[cell.strip() for cell in line.strip("|").split(" | ")] for line in lines[:1] + lines[2:]]
    return {row[0]: row[1:] for row in rows}


def point(cell: str) -> float:
    return float(cell.split(" [")[0])


@pytest.fixture(scope="module")
def leave_out_report(tmp_path_factory):
    """Three tasks, 4 seeds, constant and linear: linear beats constant only on CartPole-v1, and there only with
    seed 1 (every other pair ties)."""
    root = tmp_path_factory.mktemp("leave_out")
    for env_id in ("CartPole-v1", "Pendulum-v1", "Acrobot-v1"):
        for schedule in ("constant", "linear"):
            for seed in (1, 2, 3, 4):
                better = env_id == "CartPole-v1" and schedule == "linear" and seed == 1
                make_run(root / "runs", env_id, schedule, seed, [float(better)] * 5, summary=True)
    assert report.main([str(root / "runs"), "--out", str(root / "out")]) == 0
    return root / "out"


def test_leaving_out_the_task_that_carries_the_answer_moves_it(leave_out_report):
    rows = table(leave_out_report / "leave_one_task_out.md")
    # CartPole: linear's seed 1 beats each of constant's 4 runs, the other 12 pairs tie: 1/4 + 3/4 · 1/2 = 0.625
    assert point(rows["none"][0]) == pytest.approx((0.625 + 0.5 + 0.5) / 3, abs=0.005)
    assert point(rows["CartPole-v1"][0]) == 0.5  # without it, ties only
    assert point(rows["Acrobot-v1"][0]) == pytest.approx((0.625 + 0.5) / 2, abs=0.005)
    assert rows["left out"] == ["linear"] and len(rows) == 1 + 1 + 3  # header, none, each task
    assert rows["none"][0] == table(leave_out_report / "improvement.md")["linear"][0] + " [" + ", ".join(
        table(leave_out_report / "improvement.md")["linear"][1:]) + "]"  # the first row is improvement.md's


def test_leaving_out_a_seed_leaves_it_out_of_every_task(leave_out_report):
    rows = table(leave_out_report / "leave_one_seed_out.md")
    assert list(rows) == ["left out", "none", "seed 1", "seed 2", "seed 3", "seed 4"]
    assert point(rows["seed 1"][0]) == 0.5  # the one winning run is gone
    # seed 2 out: linear's seed 1 beats 3 of constant's 3 runs, of 9 pairs; the others tie: 1/3 + 2/3 · 1/2
    assert point(rows["seed 2"][0]) == pytest.approx((2 / 3 + 0.5 + 0.5) / 3, abs=0.005)


def test_too_few_seeds_to_leave_one_out_writes_no_table(tmp_path):
    for env_id in ("CartPole-v1", "Acrobot-v1"):
        for schedule in ("constant", "linear"):
            for seed in (1, 2, 3):
                make_run(tmp_path / "runs", env_id, schedule, seed, [float(seed)] * 5, summary=True)
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "leave_one_task_out.md").exists()
    assert not (tmp_path / "out" / "leave_one_seed_out.md").exists()  # 2 seeds would be left: no interval


def test_the_missing_runs_list_names_a_task_without_runs(tmp_path):
    for schedule in SCHEDULES:
        for seed in (1, 2, 3, 4, 5):
            if (schedule, seed) != ("linear", 3):
                make_run(tmp_path / "runs", "CartPole-v1", schedule, seed, [1.0] * 5, summary=True)
    make_run(tmp_path / "runs", "Acrobot-v1", "constant", 1, [1.0] * 5, summary=True, truncation_bootstrap=False)
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    rows = table(tmp_path / "out" / "missing_runs.md")
    assert rows["CartPole-v1"] == ["24 of 25", "linear 3"]
    assert rows["Acrobot-v1"] == ["0 of 25", "every strategy, seeds 1–5"]  # the study variant's run is not its grid
    assert rows["CarRacing-v3"] == ["0 of 25", "every strategy, seeds 1–5"]
    assert set(rows) == {"task", *study_tasks()}


def test_the_compute_is_each_runs_share_of_its_process(tmp_path):
    for seed in (1, 2):
        make_run(tmp_path / "runs", "CartPole-v1", "constant", seed, [1.0] * 5, summary=True)
    population = make_run(tmp_path / "runs", "Acrobot-v1", "constant", 1, [1.0] * 5, summary=True)
    (population / "summary.json").write_text(json.dumps({"finished": True, "train_seconds": 3600.0, "sessions": [
        {"train_seconds": 3600.0, "population": 4}]}))  # a member of a population of 4: a quarter of its hour
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    rows = table(tmp_path / "out" / "compute_total.md")
    assert rows["all"] == ["3", "2", f"{(2 * 90 + 900) / 3600:.1f}"]


def test_the_committed_compute_is_the_sum_of_the_runs_summaries():
    """results/report/compute_total.md against a sum of its own of every committed run's summary.json."""
    seconds = 0.0
    for summary in (ROOT / "results").glob("*/summary.json"):
        state = json.loads(summary.read_text())
        sessions = state.get("sessions") or []
        if sessions and all("train_seconds" in session for session in sessions):
            seconds += sum(session["train_seconds"] / session.get("population", 1) for session in sessions)
        else:
            seconds += state["train_seconds"]
    runs, _, hours = table(ROOT / "results" / "report" / "compute_total.md")["all"]
    assert int(runs) == len(list((ROOT / "results").glob("*/summary.json")))
    assert float(hours) == pytest.approx(seconds / 3600, rel=0.05)


def test_what_an_interval_rules_out():
    assert words.ruled_out(0.43, 0.83) == "rules out P(improves) below 0.43 and above 0.83"
    assert words.ruled_out(0.0, 0.62) == "rules out P(improves) above 0.62"
    assert words.ruled_out(0.0, 1.0) == "rules out nothing"


def test_the_leave_out_tables_csv_and_markdown_hold_the_same_rows():
    """Each leave-out table is written twice, for a reader and for a script: the same rows."""
    for name in ("leave_one_task_out", "leave_one_seed_out"):
        with open(ROOT / "results" / "report" / f"{name}.csv", newline="") as file:
            rows = {row[0]: row[1:] for row in csv.reader(file)}
        assert rows == table(ROOT / "results" / "report" / f"{name}.md"), name
        assert re.fullmatch(r"0\.\d\d \[0\.\d\d, 0\.\d\d\]", rows["none"][0])
