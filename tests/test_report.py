"""report.py on synthetic run directories whose returns are known."""

import csv
import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

import report
import tasks
from conftest import ROOT, make_run
from reporting import figures as drawing
from reporting import finished, published, statistics, tables
from reporting.finished import ReportError
from runs import NO_BOOTSTRAP_SUFFIX
from schedules import SCHEDULES

SEEDS = (1, 2, 3, 4, 5)
# Metric II per seed is exactly LEVEL + offset; the offsets have mean 0, std 1.58 (ddof 1).
OFFSETS = (-2.0, -1.0, 0.0, 1.0, 2.0)
LEVELS = {
    ("CartPole-v1", "constant"): 100.0, ("CartPole-v1", "linear"): 120.0, ("CartPole-v1", "zshape"): 100.0,
    ("HopperBulletEnv-v0", "constant"): 50.0, ("HopperBulletEnv-v0", "linear"): 40.0,
    ("HopperBulletEnv-v0", "zshape"): 80.0,
}


def synthetic_returns(level, offset):
    """150 episodes: 50 early ones at 0, then 100 whose mean is level + offset, all different, so that only a
    window of exactly the last 100 gives Metric II = level + offset. Metric I = (level + offset)·2/3."""
    return [0.0] * 50 + list(level + offset + np.linspace(-4.95, 4.95, 100))


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for (env_id, schedule), level in LEVELS.items():
        for seed, offset in zip(SEEDS, OFFSETS, strict=True):
            if (env_id, schedule, seed) == ("HopperBulletEnv-v0", "zshape", 5):
                continue  # missing
            finished = (env_id, schedule, seed) != ("HopperBulletEnv-v0", "linear", 3)  # interrupted
            make_run(root, env_id, schedule, seed, synthetic_returns(level, offset), finished, summary=seed == 2)
    for schedule, level in (("constant", 10.0), ("linear", 30.0)):  # the study's time limits: a separate table
        for seed in (1, 2):
            make_run(root, "CartPole-v1", schedule, seed, synthetic_returns(level, seed), truncation_bootstrap=False,
                     clip_ranges=(0.2, 0.3))
    (root / "reference.tsv").write_text(REFERENCE)
    out = root / "report"
    assert report.main([str(root), "--out", str(out), "--reference", str(root / "reference.tsv")]) == 0
    return root, out


REFERENCE_HEADER = "reference\tmetric\tenv\tarticle_env\tstrategy\tmean\tstd\tseeds\tstd_over\n"
# CartPole: constant agrees (Welch p = 0.6); linear does not (ours 120, theirs 100); zshape: 103 ± 10 over
# episodes, so our seeds' prediction interval for a 5-seed mean, 100 ± 2.78·1.58·sqrt(2/5) = 100 ± 2.78, decides:
# outside. Hopper zshape: 4 seeds, 80 ± 1.29 against 80.5 ± 0.5 over 5 seeds: agrees.
REFERENCE = "# a test reference\n" + REFERENCE_HEADER + "".join(
    f"test\t{metric}\t{env}\t{env}\t{strategy}\t{mean}\t{std}\t5\t{over}\n"
    for metric in ("I", "II")
    for env, strategy, mean, std, over in (
        ("CartPole-v1", "constant", 100.5, 1.0, "seeds"), ("CartPole-v1", "linear", 100.0, 1.0, "seeds"),
        ("CartPole-v1", "zshape", 103.0, 10.0, "episodes"), ("HopperBulletEnv-v0", "constant", 50.0, 1.0, "seeds"),
        ("HopperBulletEnv-v0", "linear", 40.0, 1.0, "seeds"), ("HopperBulletEnv-v0", "zshape", 80.5, 0.5, "seeds")))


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


def test_welch_ci_contains_the_true_difference(report_dir):
    _, out = report_dir
    rows = {(row[0], row[1]): row[2:] for row in read_csv(out / "welch_ci.csv")[1:]}
    difference, low, high, reading = rows[("CartPole-v1", "linear")]
    # 5 seeds each side, both std 1.58: 20 ± t(0.975, 8) · 1.58 · sqrt(2/5) = 20 ± 2.31
    assert float(difference) == 20.0 and (float(low), float(high)) == (17.7, 22.3) and reading == "better"
    difference, low, high, reading = rows[("CartPole-v1", "zshape")]
    assert float(low) < 0.0 < float(high) and reading == "no clear difference"
    assert rows[("HopperBulletEnv-v0", "zshape")][3] == "better"
    assert ("CartPole-v1", "constant") not in rows
    # two seeds a side (the study's variant): no interval
    rows = read_csv(out / f"welch_ci{NO_BOOTSTRAP_SUFFIX}.csv")
    assert rows[1] == ["CartPole-v1", "linear", "20.0", "—", "—", "needs 3 seeds or more on each side"]


def test_welch_interval_is_scipys_welch_t_interval():
    x, y = np.array([3.0, 5.0, 4.0, 8.0]), np.array([1.0, 2.0, 1.5, 0.5, 2.5])
    # Welch by hand: standard error from each side's variance, Welch–Satterthwaite degrees of freedom
    vx, vy = x.var(ddof=1) / 4, y.var(ddof=1) / 5
    dof = (vx + vy) ** 2 / (vx ** 2 / 3 + vy ** 2 / 4)
    half = stats.t.ppf(0.975, dof) * np.sqrt(vx + vy)
    low, high = statistics.welch_interval(x, y)
    assert (low, high) == pytest.approx((x.mean() - y.mean() - half, x.mean() - y.mean() + half), rel=1e-12)
    interval = stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    assert (low, high) == (interval.low, interval.high)
    assert statistics.welch_interval(np.full(5, 500.0), np.full(5, 490.0)) == (10.0, 10.0)  # no spread on either side


def test_an_interval_against_constant_needs_min_seeds_a_side_and_reads_better_only_where_it_leaves_out_0():
    baseline = np.array([100.0, 101.0, 99.0, 100.5, 99.5])
    assert tables.welch_against_baseline(baseline[:2] + 50, baseline) is None  # 2 seeds: no interval
    assert tables.welch_against_baseline(baseline + 50, baseline[:2]) is None
    for shift, reading in ((50.0, "better"), (-50.0, "worse"), (0.25, "no clear difference")):
        low, high, verdict = tables.welch_against_baseline(baseline[::-1] + shift, baseline)
        assert (low, high) == statistics.welch_interval(baseline[::-1] + shift, baseline) and verdict == reading


def test_missing_and_incomplete_runs_are_named(report_dir, capsys):
    root, out = report_dir
    text = (out / "report.md").read_text()
    assert "missing: HopperBulletEnv-v0 zshape seed 5" in text
    assert "incomplete (interrupted)" in text and "HopperBulletEnv-v0__linear__3" in text


def test_every_figure_is_written(tmp_path, figures):
    for env_id, schedule, seed in itertools.product(("CartPole-v1", "Acrobot-v1", "HopperBulletEnv-v0"),
                                                    ("constant", "linear", "movavg"), (1, 2, 3)):
        make_run(tmp_path, env_id, schedule, seed, synthetic_returns(10.0, seed), summary=True,
                 config={"clip_init": 0.4 if "Bullet" in env_id else 0.2})
    make_run(tmp_path, "CartPole-v1", "constant", 1, [1.0] * 5, truncation_bootstrap=False)
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    assert sorted(figures) == sorted([
        "curves_classic.png", "curves_pybullet.png", "schedules.png", "improvement.png", "improvement_classic.png",
        "improvement_pybullet.png", "improvement_forest.png", "clipped_objective.png",
        f"curves_classic{NO_BOOTSTRAP_SUFFIX}.png", f"schedules{NO_BOOTSTRAP_SUFFIX}.png"])
    for name in figures:
        assert (tmp_path / "out" / name).read_bytes().startswith(b"\x89PNG")
    classic = figures["curves_classic.png"]
    assert [ax["title"] for ax in classic] == ["CartPole-v1", "Pendulum-v1", "Acrobot-v1"]
    assert classic[0]["legend"] == ["constant (3 seeds)", "linear (3 seeds)", "movavg (3 seeds)"]
    assert classic[1]["legend"] == []  # no Pendulum runs
    # one panel per ε0; the fixed strategies from their class, movavg as its runs' logged ε, per task
    left, right = figures["schedules.png"]
    assert left["title"] == "ε0 = 0.2: CartPole-v1, Acrobot-v1" and right["title"] == "ε0 = 0.4: HopperBulletEnv-v0"
    assert left["legend"] == ["constant", "linear", "exponential", "zshape", "movavg, CartPole-v1 (3 seeds)",
                              "movavg, Acrobot-v1 (3 seeds)"]
    assert figures["improvement.png"][0]["y"] == ["linear", "movavg"]
    # the forest: each group's strategies, then all the tasks' (the rows of improvement_GROUP.md and improvement.md)
    assert figures["improvement_forest.png"][0]["y"] == ["linear", "movavg"] * 3
    assert "CartPole-v1, Acrobot-v1, HopperBulletEnv-v0" in figures["improvement.png"][0]["title"]
    assert figures["schedules__no-truncation-bootstrap.png"][0]["legend"][-1] == "zshape"  # no movavg run there
    assert not (tmp_path / "out" / "curves_box2d.png").exists()  # no Box2D runs


def test_learning_curve_points():
    run = finished.FinishedRun("CartPole-v1", "constant", 1, 100, np.array([10, 20, 30, 40]),
                             np.array([1.0, 2.0, 3.0, 5.0]), None)
    values = drawing.curve(run, np.array([0, 10, 25, 40, 100]), smooth=2)
    assert np.isnan(values[0])
    assert values[1:].tolist() == [1.0, 1.5, 4.0, 4.0]


def test_no_runs_is_an_error(tmp_path):
    assert report.main([str(tmp_path)]) == 1
    assert report.main([str(tmp_path / "absent")]) == 2


def test_metric_two_is_exactly_the_last_100_episodes(report_dir):
    _, out = report_dir
    rows = {row[0]: row[1:] for row in read_csv(out / "metric_II.csv")}
    assert rows["CartPole-v1"][0] == "100.0 ± 1.6"  # the last 10 alone would give 104.5
    run = finished.FinishedRun("CartPole-v1", "constant", 1, 100, np.arange(150),
                             np.array(synthetic_returns(100.0, 0.0)), None)
    assert run.metric_two == pytest.approx(100.0) and np.mean(run.returns[-10:]) == pytest.approx(104.5)


def test_reference_beside_ours_with_agreement(report_dir):
    _, out = report_dir
    rows = {(row[0], row[1]): row for row in read_csv(out / "metric_II_vs_test.csv")[1:]}
    assert rows[("CartPole-v1", "constant")][5:] == ["100.500", "1.000", "5", "seeds", "≈"]
    assert rows[("CartPole-v1", "linear")][-1] == "↑"
    assert rows[("CartPole-v1", "zshape")][-1] == "↓"
    assert rows[("HopperBulletEnv-v0", "zshape")][-1] == "≈"
    markdown = (out / "metric_II_vs_test.md").read_text()
    assert "| CartPole-v1 | 100.0 ± 1.6 · 100.5 ± 1.0 ≈ | 120.0 ± 1.6 · 100.0 ± 1.0 ↑ |" in markdown
    # the study's variant has two seeds a cell: their n, and no mark
    rows = read_csv(out / f"metric_II_vs_test{NO_BOOTSTRAP_SUFFIX}.csv")[1:]
    assert [(row[4], row[-1]) for row in rows] == [("2", ""), ("2", "")]
    markdown = (out / f"metric_II_vs_test{NO_BOOTSTRAP_SUFFIX}.md").read_text()
    assert "| CartPole-v1 | 11.5 ± 0.7 (n=2) · 100.5 ± 1.0 | 31.5 ± 0.7 (n=2) · 100.0 ± 1.0 |" in markdown
    assert "2 without a mark (too few seeds)" in markdown


def test_headline_table(report_dir):
    _, out = report_dir
    lines = (out / "headline.md").read_text().splitlines()
    assert lines[0] == "### Metric II, ours (mean ± std) · test (mean)"
    assert lines[2] == "Marked as in the full tables: time limits bootstrapped, and as the study ran where it was run."
    assert lines[4] == "| task | constant | linear | zshape |"
    assert lines[6] == "| CartPole-v1 | 100.0 ± 1.6 · 100.5 ≈ | 120.0 ± 1.6 · 100.0 ↑ | 100.0 ± 1.6 · 103.0 ↓ |"
    assert lines[8] == "| CartPole-v1 (as the study ran, n=2) | 11.5 ± 0.7 · 100.5 | 31.5 ± 0.7 · 100.0 | — |"
    text = (out / "report.md").read_text()
    assert "32 finished runs.\n\n" + "\n".join(lines) + "\n\n## Time limits bootstrapped" in text  # first


def test_the_headline_leaves_out_the_tasks_the_reference_lacks(tmp_path):
    for env_id in ("CartPole-v1", "Hopper-v5"):
        make_run(tmp_path, env_id, "constant", 1, [100.0] * 5, summary=True)
    (tmp_path / "ref.tsv").write_text(REFERENCE)
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out"), "--reference", str(tmp_path / "ref.tsv")]) == 0
    headline = (tmp_path / "out" / "headline.md").read_text()
    assert "| CartPole-v1 (n=1) | 100.0 · 100.5 (≈) |" in headline and "Hopper-v5" not in headline
    assert "| Hopper-v5 | 100.0 (n=1) · — |" in (tmp_path / "out" / "metric_II_vs_test.md").read_text()


@pytest.mark.parametrize("values, reference, mark", [
    ([100.0], (100.0, 1.0, 5, "seeds"), "(≈)"),  # one seed: within 2 of the reference's stds, the weak check
    ([97.0], (100.0, 1.0, 5, "seeds"), "(↓)"),
    ([103.0], (100.0, 1.0, 5, "seeds"), "(↑)"),
    ([97.0], (100.0, 50.0, 1, "episodes"), ""),  # one seed against an episode spread: nothing to tell it with
    ([90.0, 91.0], (100.0, 1.0, 5, "seeds"), ""),  # two seeds: no mark, however far
    ([90.0, 91.0], (100.0, 1.0, 1, "episodes"), ""),
    ([90.0, 91.0, 90.5], (100.0, 1.0, 5, "seeds"), "↓"),
    ([500.0] * 5, (500.0, 0.0, 5, "seeds"), "≈"),
    ([500.0] * 5, (499.9, 0.4, 5, "seeds"), "≈"),
    ([500.0] * 5, (423.4, 1.0, 5, "seeds"), "↑"),
    ([1.0, 2.0, 3.0], (2.0 + 4.303 * np.sqrt(1 / 3 + 1) - 0.01, 99.0, 1, "episodes"), "≈"),  # inside the
    ([1.0, 2.0, 3.0], (2.0 + 4.303 * np.sqrt(1 / 3 + 1) + 0.01, 99.0, 1, "episodes"), "↓"),  # prediction interval
])
def test_agreement_rules(values, reference, mark):
    assert statistics.agreement(np.array(values), reference) == mark


def test_variants_are_kept_apart(report_dir):
    _, out = report_dir
    rows = {row[0]: row[1:] for row in read_csv(out / f"metric_II{NO_BOOTSTRAP_SUFFIX}.csv")}
    assert rows == {"task": ["constant", "linear"], "CartPole-v1": ["11.5 ± 0.7 (n=2)", "31.5 ± 0.7 (n=2)"]}
    assert read_csv(out / "metric_II.csv")[1][1] == "100.0 ± 1.6"  # not averaged with the study's variant
    assert (out / f"curves_classic{NO_BOOTSTRAP_SUFFIX}.png").exists()
    assert not (out / f"curves_pybullet{NO_BOOTSTRAP_SUFFIX}.png").exists()
    text = (out / "report.md").read_text()
    assert "time limits as terminations" in text and "missing: CartPole-v1 zshape" not in text


def test_probability_of_improvement(report_dir):
    _, out = report_dir
    rows = {row[0]: row[1:] for row in read_csv(out / "improvement.csv")[1:]}
    assert rows["linear"] == ["1.00", "1.00", "1.00"]  # every linear seed beats every constant seed (CartPole)
    point, low, high = map(float, rows["zshape"])  # the same returns as constant
    assert point == 0.5 and low < 0.5 < high
    assert "CartPole-v1" in (out / "improvement.md").read_text()
    assert "HopperBulletEnv-v0" not in (out / "improvement.md").read_text()  # 4 seeds there
    assert not (out / f"improvement{NO_BOOTSTRAP_SUFFIX}.csv").exists()  # 2 seeds: too few
    assert not list(out.glob("improvement_*"))  # the one full task is the classic group's only one


def test_probability_of_improvement_per_task_group(tmp_path):
    for env_id, schedule, seed in itertools.product(("CartPole-v1", "HopperBulletEnv-v0"), ("constant", "linear"),
                                                    (1, 2, 3)):
        better = schedule == "linear" and env_id == "CartPole-v1"
        make_run(tmp_path, env_id, schedule, seed, [float(seed + 10 * better)] * 5, summary=True)
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    improvement = {name: read_csv(tmp_path / "out" / f"{name}.csv")[1] for name in
                   ("improvement", "improvement_classic", "improvement_pybullet")}
    assert {name: row[:2] for name, row in improvement.items()} == {
        "improvement": ["linear", "0.75"], "improvement_classic": ["linear", "1.00"],
        "improvement_pybullet": ["linear", "0.50"]}
    assert improvement["improvement_classic"][2:] == ["1.00", "1.00"]  # every resample: linear wins every pair
    for _, point, low, high in improvement.values():
        assert float(low) <= float(point) <= float(high)
    assert "HopperBulletEnv-v0" in (tmp_path / "out" / "improvement_pybullet.md").read_text()
    assert (tmp_path / "out" / "improvement_pybullet.png").exists()


def test_improvement_probability_is_rliables():
    from rliable import metrics

    rng = np.random.default_rng(0)
    scores, baseline = rng.integers(0, 4, (5, 3)).astype(float), rng.integers(0, 4, (5, 3)).astype(float)  # ties
    assert statistics.improvement_probability(scores, baseline) == pytest.approx(
        metrics.probability_of_improvement(scores, baseline), abs=1e-12)


def test_compute_table(report_dir):
    _, out = report_dir
    rows = {row[0]: row[1:] for row in read_csv(out / "compute.csv")[1:]}
    assert read_csv(out / "compute.csv")[0] == ["task", "runs", "core-hours", "minutes per run", "steps/s", "CPU",
                                                "compiled", "runs a process"]
    assert rows["CartPole-v1"][0] == "15"
    # runs that finished before summary.json existed have no time, and none says how it was made
    assert rows["CartPole-v1"][1:] == ["—", "—", "—", "not recorded", "not recorded", "not recorded"]
    rows = {row[0]: row[1:] for row in read_csv(out / f"compute{NO_BOOTSTRAP_SUFFIX}.csv")[1:]}
    assert rows["CartPole-v1"] == ["4", "—", "—", "—", "not recorded", "not recorded", "not recorded"]


def test_compute_table_shows_the_machine_and_compilation(tmp_path):
    session = {"from_step": 0, "to_step": 10_000, "cpu": "CPU A", "compile": True}
    for seed, sessions in ((1, [session]), (2, [session, {**session, "cpu": "CPU B", "compile": False}]),
                           (3, [{"from_step": 0, "to_step": 5000, "recorded": False}, session])):
        run_dir = make_run(tmp_path, "Acrobot-v1", "constant", seed, [1.0] * 5, summary=True)
        (run_dir / "summary.json").write_text(json.dumps({"finished": True, "train_seconds": 100.0,
                                                          "sessions": sessions}))
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    assert read_csv(tmp_path / "out" / "compute.csv")[1] == [
        "Acrobot-v1", "3", "0.08", "1.7", "100", "CPU A (1); CPU A + CPU B (1); CPU A + not recorded (1)",
        "yes (1); mixed (1); not recorded (1)", "1"]


def test_a_population_shares_its_time_among_its_runs(tmp_path):
    """Every member's summary.json has the population's time: the compute table counts each run's share of it."""
    session = {"from_step": 0, "to_step": 10_000, "train_seconds": 500.0, "cpu": "Intel(R) Xeon(R) Processor",
               "compile": True, "population": 5}
    for seed in range(1, 6):
        run_dir = make_run(tmp_path, "Acrobot-v1", "constant", seed, [1.0] * 5, summary=True)
        (run_dir / "summary.json").write_text(json.dumps({"finished": True, "train_seconds": 500.0,
                                                          "sessions": [session]}))
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    # 5 runs of 100 core-seconds each: 0.14 core-hours, 1.7 minutes a run
    assert read_csv(tmp_path / "out" / "compute.csv")[1] == ["Acrobot-v1", "5", "0.14", "1.7", "100", "Intel Xeon",
                                                             "yes", "5"]


def test_step_labels():
    assert [drawing.steps_label(v) for v in (0, 500, 50_000, 200_000, 1_000_000, 1_500_000)] == [
        "0", "500", "50k", "200k", "1M", "1.5M"]


@pytest.mark.parametrize("content, words", [
    ("not a table\n", ["--reference", "header"]),
    (REFERENCE_HEADER + "test\tII\tCartPole-v1\tx\tconstant\tmany\t1\t5\tseeds\n", ["line 2", "number"]),
    (REFERENCE_HEADER + "test\tIII\tCartPole-v1\tx\tconstant\t1\t1\t5\tseeds\n", ["line 2", "I or II"]),
    (REFERENCE_HEADER + "test\tII\tCartPole-v1\tconstant\n", ["line 2", "4 fields"]),
])
def test_bad_reference(content, words, report_dir, tmp_path, capsys):
    root, _ = report_dir
    (tmp_path / "ref.tsv").write_text(content)
    assert report.main([str(root), "--out", str(tmp_path / "out"), "--reference", str(tmp_path / "ref.tsv")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and all(word in err for word in words), err
    assert not (tmp_path / "out").exists()
    assert report.main([str(root), "--reference", str(tmp_path / "absent.tsv")]) == 2


def test_movavg_clip_ranges_in_the_schedule_figure(tmp_path):
    for seed, clip_ranges in ((1, (0.2, 0.1)), (2, (0.2, 0.3))):
        make_run(tmp_path, "Acrobot-v1", "movavg", seed, [1.0] * 5, clip_ranges=clip_ranges, total=100)
    make_run(tmp_path, "Acrobot-v1", "linear", 1, [1.0] * 5, total=100)  # its ε follows from its class
    runs, _ = finished.load_runs(tmp_path)
    used = drawing.used_clip_ranges(runs, np.array([0.5, 0.75, 1.0]))
    assert list(used) == [("movavg", "Acrobot-v1")]
    assert np.allclose(used[("movavg", "Acrobot-v1")], [[0.2, 0.15, 0.1], [0.2, 0.25, 0.3]])
    assert [drawing.follows_the_run(name) for name in ("constant", "linear", "exponential", "zshape", "movavg")] == [
        False, False, False, False, True]


def test_the_schedule_figure_draws_each_mujoco_task_at_its_own_clip_init(tmp_path, monkeypatch):
    # Walker2d-v5 and HalfCheetah-v5 start at ε0 = 0.1, a panel of their own, where zshape falls to its floor of 0.05.
    for env_id in tasks.TASK_GROUPS["mujoco"]:
        for schedule in SCHEDULES:
            make_run(tmp_path, env_id, schedule, 1, [1.0] * 5, summary=True,
                     config={"clip_init": tasks.STUDY_SETTINGS[env_id]["clip_init"]})
    drawn = {}
    monkeypatch.setattr(drawing, "save_figure", lambda figure, path: drawn.setdefault(path.name, figure))
    drawing.schedule_figure(tmp_path / "schedules.png", finished.load_runs(tmp_path)[0], "MuJoCo")
    low, high = drawn["schedules.png"].axes
    assert low.get_title() == "ε0 = 0.1: Walker2d-v5, HalfCheetah-v5" and high.get_title() == "ε0 = 0.2: Hopper-v5"
    curves = {line.get_label(): line.get_ydata() for line in low.get_lines()}
    assert list(curves) == ["constant", "linear", "exponential", "zshape", "movavg, Walker2d-v5 (1 seed)",
                            "movavg, HalfCheetah-v5 (1 seed)"]
    assert [curves["zshape"][0], curves["zshape"][-1]] == pytest.approx([0.1, 0.05], abs=1e-4)
    hopper = {line.get_label(): line.get_ydata() for line in high.get_lines()}
    assert [hopper["zshape"][0], hopper["zshape"][-1]] == pytest.approx([0.2, 0.1], abs=1e-4)  # as it was


def test_runs_of_a_strategy_that_is_not_registered_here(tmp_path):
    for schedule, seed in itertools.product(("constant", "cosine"), (1, 2, 3)):  # cosine: registered elsewhere
        make_run(tmp_path, "Acrobot-v1", schedule, seed, [float(seed)] * 5, summary=True)
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    assert read_csv(tmp_path / "out" / "metric_II.csv")[0] == ["task", "constant", "cosine"]


def test_a_reference_without_a_cell_shows_a_dash(report_dir, tmp_path):
    root, _ = report_dir
    (tmp_path / "ref.tsv").write_text("".join(line for line in REFERENCE.splitlines(keepends=True)
                                              if "zshape" not in line and "HopperBulletEnv" not in line))
    assert report.main([str(root), "--out", str(tmp_path / "out"), "--reference", str(tmp_path / "ref.tsv")]) == 0
    assert [row[:2] for row in read_csv(tmp_path / "out" / "metric_II_vs_test.csv")[1:]] == [
        ["CartPole-v1", "constant"], ["CartPole-v1", "linear"]]  # the cells the reference has
    markdown = (tmp_path / "out" / "metric_II_vs_test.md").read_text()
    assert "| CartPole-v1 | 100.0 ± 1.6 · 100.5 ± 1.0 ≈ | 120.0 ± 1.6 · 100.0 ± 1.0 ↑ | 100.0 ± 1.6 · — |" in markdown
    assert "| HopperBulletEnv-v0 | 50.0 ± 1.6 · — |" in markdown


@pytest.mark.slow
def test_probability_of_improvement_is_the_same_in_every_process():
    # rliable draws from numpy's global RNG: a report must not depend on what ran before it in the process.
    script = ("import numpy as np; from reporting import statistics; np.random.seed({}); "
              "cells = {{(e, s): np.arange(5.0) + (s == 'linear') * np.array([3, -1, 2, 0, 1.5]) + i "
              "for i, e in enumerate(['a', 'b']) for s in ('constant', 'linear')}}; "
              "print(statistics.probability_of_improvement(cells, ['a', 'b'], ['constant', 'linear']))")
    outputs = {subprocess.run([sys.executable, "-c", script.format(seed)], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout for seed in (1, 2)}
    assert len(outputs) == 1 and "linear" in outputs.pop()


def test_threshold_table(tmp_path):
    # 300 episodes over 30,000 steps, one every 100: the mean of 100 consecutive episodes first reaches CartPole's
    # registered 475 at the window whose last episode is the 95th at 500 (95·500/100 = 475), episode 245.
    make_run(tmp_path, "CartPole-v1", "constant", 1, [0.0] * 150 + [500.0] * 150, summary=True, total=30_000)
    make_run(tmp_path, "CartPole-v1", "constant", 2, [474.0] * 300, summary=True, total=30_000)  # never
    make_run(tmp_path, "CartPole-v1", "linear", 1, [500.0] * 99, summary=True, total=30_000)  # too few episodes
    # Pendulum-v1 registers no threshold; the report's is -200: reached at the 100th episode, then at the 140th
    # (any window that holds the -10,000 falls short).
    make_run(tmp_path, "Pendulum-v1", "constant", 1, [-150.0] * 200, summary=True, total=20_000)
    make_run(tmp_path, "Pendulum-v1", "constant", 2, [-150.0] * 39 + [-10_000.0] + [-150.0] * 160, summary=True,
             total=20_000)
    make_run(tmp_path, "Pendulum-v1", "linear", 1, [-150.0] * 200, summary=True, total=20_000)
    make_run(tmp_path, "Pendulum-v1", "linear", 2, [-150.0] * 200, summary=True, total=20_000)
    make_run(tmp_path, "NoThreshold-v0", "constant", 1, [1.0] * 200, summary=True)
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    header, *rows = read_csv(tmp_path / "out" / "threshold.csv")
    assert header == ["task", "threshold", "strategy", "seed", "reached_at_step", "fraction_of_T"]
    assert [row[:5] for row in rows] == [
        ["CartPole-v1", "475.0", "constant", "1", "24500"], ["CartPole-v1", "475.0", "constant", "2", ""],
        ["CartPole-v1", "475.0", "linear", "1", ""], ["Pendulum-v1", "-200.0", "constant", "1", "10000"],
        ["Pendulum-v1", "-200.0", "constant", "2", "14000"], ["Pendulum-v1", "-200.0", "linear", "1", "10000"],
        ["Pendulum-v1", "-200.0", "linear", "2", "10000"]]
    assert rows[0][5] == "0.817" and rows[1][5] == ""
    markdown = (tmp_path / "out" / "threshold.md").read_text()
    assert "| CartPole-v1 | 475 | 1/2 at 0.82 | 0/1 |" in markdown
    assert "| Pendulum-v1 | -200 | 2/2 at 0.50–0.70 | 2/2 at 0.50 |" in markdown
    assert "NoThreshold-v0" not in markdown


def test_two_runs_with_the_same_key_are_refused(tmp_path, capsys):
    # a population's run and a single run of the same task, strategy and seed would average into one cell
    make_run(tmp_path / "runs" / "single", "CartPole-v1", "constant", 1, [100.0] * 10, summary=True)
    make_run(tmp_path / "runs" / "population", "CartPole-v1", "constant", 1, [90.0] * 10, summary=True)
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "are the same run (CartPole-v1 constant seed 1)" in err
    assert str(tmp_path / "runs" / "population" / "CartPole-v1__constant__1") in err
    assert str(tmp_path / "runs" / "single" / "CartPole-v1__constant__1") in err
    assert not (tmp_path / "out").exists()


def test_a_directory_of_runs_against_another(tmp_path):
    # each cell beside the same cell made another way: equal cells without spread agree, a shifted one does not
    for seed in range(1, 6):
        for root, shift in (("population", 0.0), ("single", 0.0)):
            make_run(tmp_path / root, "CartPole-v1", "constant", seed, [500.0] * 100, summary=True)
            make_run(tmp_path / root, "Acrobot-v1", "zshape", seed, [-90.0 + seed + shift] * 100, summary=True)
        make_run(tmp_path / "population", "Acrobot-v1", "linear", seed, [-80.0 + 0.1 * seed] * 100, summary=True)
        make_run(tmp_path / "single", "Acrobot-v1", "linear", seed, [-120.0 + 0.1 * seed] * 100, summary=True)
    make_run(tmp_path / "single", "Pendulum-v1", "constant", 1, [-150.0] * 100, summary=True)  # not compared
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "population"), "--against", str(tmp_path / "single"), "--out", str(out)]) == 0
    rows = {tuple(row[:2]): row for row in csv.reader(open(out / "comparison.csv"))}
    # Welch p, then after Holm for the 3 tests: the smallest times 3, the others times 2 and 1, at most 1
    assert rows[("CartPole-v1", "constant")][3:9] == ["500.0 ± 0.0", "500.0 ± 0.0", "1.000", "1.000", "≈", "0.50"]
    assert rows[("Acrobot-v1", "zshape")][5:9] == ["1.000", "1.000", "≈", "0.50"]
    linear_p = stats.ttest_ind([-80.0 + 0.1 * s for s in range(1, 6)], [-120.0 + 0.1 * s for s in range(1, 6)],
                               equal_var=False).pvalue
    assert rows[("Acrobot-v1", "linear")][5:9] == [f"{linear_p:.3f}", f"{3 * linear_p:.3f}", "✗", "1.00"]
    assert rows[("Acrobot-v1", "all")][2] == "10" and rows[("Acrobot-v1", "all")][8].startswith("0.75 (")
    assert not any(row[0] == "Pendulum-v1" for row in rows.values())
    assert "population against single" in (out / "comparison.md").read_text()


def test_a_window_whose_mean_is_exactly_the_threshold_reaches_it(tmp_path):
    # 100 integer returns summing to exactly -10,000, whose mean as a rolling sum of returns / 100 lands a hair below
    rng = np.random.default_rng(0)
    while True:
        returns = rng.integers(-500, -60, 100).astype(float)
        returns[-1] += -10_000 - returns.sum()
        if np.convolve(returns, np.ones(100) / 100, mode="valid")[0] < -100:
            break
    run = finished.FinishedRun("Acrobot-v1", "linear", 4, 10_000, np.arange(1, 101) * 10, returns, tmp_path)
    assert tables.reached_at(run, -100.0) == 1000  # the 100th episode's step


def test_best_counts_leave_out_tasks_where_a_strategy_has_not_run(tmp_path):
    for seed in (1, 2, 3):
        for schedule, level in (("constant", 100.0), ("zshape", 90.0)):
            make_run(tmp_path / "runs", "CartPole-v1", schedule, seed, [level] * 100, summary=True)
        make_run(tmp_path / "runs", "Hopper-v5", "constant", seed, [1000.0] * 100, summary=True)  # only constant
        for schedule in ("constant", "zshape"):
            make_run(tmp_path / "runs", "Acrobot-v1", schedule, seed, [-80.0] * 100, summary=True)  # a tie
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    counts = {row[0]: row[1:] for row in read_csv(out / "best_counts.csv")[1:]}
    assert counts == {"constant": ["2", "2"], "zshape": ["1", "1"]}
    assert "Of the study's tasks, the 2 where every strategy ran; a tie counts for each tied strategy;" in (
        out / "best_counts.md").read_text()
    assert not (out / "best_counts_mujoco.md").exists()  # Hopper-v5 has constant alone


def test_best_counts_count_the_study_tasks_apart_from_those_beyond_it(tmp_path):
    for seed in (1, 2, 3):
        for env_id, levels in (("CartPole-v1", (100.0, 90.0)), ("Hopper-v5", (1000.0, 2000.0)),
                               ("Walker2d-v5", (500.0, 900.0))):
            for schedule, level in zip(("constant", "zshape"), levels, strict=True):
                make_run(tmp_path / "runs", env_id, schedule, seed, [level] * 100, summary=True)
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    study = {row[0]: row[1:] for row in read_csv(out / "best_counts.csv")[1:]}
    mujoco = {row[0]: row[1:] for row in read_csv(out / "best_counts_mujoco.csv")[1:]}
    assert study == {"constant": ["1", "1"], "zshape": ["0", "0"]}  # the study's tasks only, at most its nine
    assert mujoco == {"constant": ["0", "0"], "zshape": ["2", "2"]}
    assert "Of the mujoco tasks, beyond the study, the 2 where every strategy ran" in (
        out / "best_counts_mujoco.md").read_text()


def test_envpool_runs_are_a_variant_of_their_own(tmp_path):
    for seed in (1, 2, 3):
        make_run(tmp_path / "runs", "Pendulum-v1", "constant", seed, [-150.0] * 100, summary=True)
        run_dir = make_run(tmp_path / "runs" / "envpool", "Pendulum-v1", "constant", seed, [-170.0] * 100,
                           summary=True, config={"env_backend": "envpool"})
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert read_csv(out / "metric_II.csv")[1][1] == "-150.0 ± 0.0"
    assert read_csv(out / "metric_II__envpool.csv")[1][1] == "-170.0 ± 0.0"
    assert "EnvPool's envs" in (out / "metric_II__envpool.md").read_text()
    (tmp_path / "ref.tsv").write_text(REFERENCE_HEADER + "test\tII\tPendulum-v1\tPendulum-v1\tconstant\t-160\t5\t5"
                                                         "\tseeds\n")
    assert report.main([str(tmp_path / "runs"), "--out", str(out), "--reference", str(tmp_path / "ref.tsv")]) == 0
    assert "-170.0" not in (out / "headline.md").read_text()  # the headline: the default and the study's variant
    assert run_dir.name == "Pendulum-v1__constant__3"  # the key is the config's, whatever the directory's name


def test_gaits_say_which_hopper_runs_hop(tmp_path):
    for seed, (evaluation, level) in enumerate([(1028.6, 400.0), (2410.0, 1800.0)], start=1):
        run_dir = make_run(tmp_path / "runs", "Hopper-v5", "constant", seed, [level] * 100, summary=True)
        (run_dir / "eval.json").write_text(json.dumps({"mean_return": evaluation, "episodes": 10}))
    make_run(tmp_path / "runs" / "cleanrl", "Hopper-v5", "constant", 1, [2200.0] * 100, summary=True,
             config={"settings": "cleanrl"})  # not evaluated
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert read_csv(out / "gaits.csv") == [
        ["task", "strategy", "seed", "evaluation", "Metric II", "gait"],
        ["Hopper-v5", "constant", "1", "1028.6", "400.0", "stands"],
        ["Hopper-v5", "constant", "2", "2410.0", "1800.0", "hops"],
        ["Hopper-v5__cleanrl", "constant", "1", "—", "2200.0", ""]]
    assert "Hopper-v5: hops above an evaluation of 1500, else stands" in (out / "gaits.md").read_text()


def test_envpool_runs_are_checked_against_the_same_seeds_on_gymnasium(tmp_path):
    """backends pairs each EnvPool run with the gymnasium run of its task, settings, strategy and seed, and tests the
    cell by Welch once both sides have 3 seeds."""
    cleanrl, envpool = {"settings": "cleanrl"}, {"env_backend": "envpool"}
    for seed in (1, 2, 3):
        make_run(tmp_path / "runs" / "gymnasium", "Pendulum-v1", "constant", seed, [100.0 + seed] * 100)
        make_run(tmp_path / "runs" / "envpool", "Pendulum-v1", "constant", seed, [110.0 + seed] * 100, config=envpool)
        make_run(tmp_path / "runs" / "gymnasium", "Hopper-v5", "constant", seed, [2000.0 + seed] * 100, config=cleanrl)
        make_run(tmp_path / "runs" / "envpool", "Hopper-v5", "constant", seed, [2000.0 + 101 * seed] * 100,
                 config=cleanrl | envpool)
        make_run(tmp_path / "runs" / "envpool", "Walker2d-v5", "constant", seed, [950.0] * 100, config=envpool)
    make_run(tmp_path / "runs" / "gymnasium", "Walker2d-v5", "constant", 1, [900.0] * 100)
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    rows = read_csv(out / "backends.csv")
    assert rows[0] == ["task", "strategy", "seeds", "gymnasium, each seed", "EnvPool, each seed", "gymnasium",
                       "EnvPool", "Welch p", "after Holm", "agrees"]
    assert rows[1] == ["Pendulum-v1", "constant", "1, 2, 3", "101.0, 102.0, 103.0", "111.0, 112.0, 113.0",
                       "102.0 ± 1.0", "112.0 ± 1.0", "0.00", "0.00", "✗"]  # Holm over the 2 tests: ×2, ×1
    hopper = rows[2]
    assert hopper[:5] == ["Hopper-v5__cleanrl", "constant", "1, 2, 3", "2001.0, 2002.0, 2003.0",
                          "2101.0, 2202.0, 2303.0"]
    p_value = stats.ttest_ind([2101, 2202, 2303], [2001, 2002, 2003], equal_var=False).pvalue
    assert hopper[7:] == [f"{p_value:.2f}", f"{p_value:.2f}", "≈" if p_value >= 0.05 else "✗"] and p_value >= 0.05
    assert rows[3] == ["Walker2d-v5", "constant", "1", "900.0", "950.0", "900.0", "950.0", "—", "—", ""]
    assert len(rows) == 4  # the EnvPool seeds without a gymnasium twin are left out


def test_the_mujoco_study_is_compared_across_the_settings_its_robots_run_at(tmp_path, figures):
    """Hopper-v5 runs at CleanRL's settings and the other robots at the Zoo's: the MuJoCo study's probability of
    improvement pools them; the study's own table leaves the robots that extend it out."""
    for (env_id, config), (rank, schedule), seed in itertools.product(
            [("CartPole-v1", {}), ("Hopper-v5", {"settings": "cleanrl"}), ("Walker2d-v5", {}),
             ("HalfCheetah-v5", {})], enumerate(SCHEDULES), (1, 2, 3)):
        make_run(tmp_path / "runs", env_id, schedule, seed, [rank * 10.0 + seed] * 100, config=config)
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert "the mean over CartPole-v1," in (out / "improvement.md").read_text()
    assert not (out / "improvement_mujoco.md").exists() and not (out / "improvement_robots.md").exists()
    study = (out / "improvement_mujoco_study.md").read_text()
    assert "Hopper-v5__cleanrl, Walker2d-v5, HalfCheetah-v5" in study
    # every strategy's runs beat every run of constant (rank 0) on every task
    assert [row[:2] for row in read_csv(out / "improvement_mujoco_study.csv")[1:]] == [
        [schedule, "1.00"] for schedule in SCHEDULES if schedule != "constant"]
    # the forest plot: the study's tasks (CartPole alone here), then the MuJoCo robots' band after it
    strategies = [schedule for schedule in SCHEDULES if schedule != "constant"]
    assert figures["improvement_forest.png"][0]["y"] == strategies * 2


def test_the_mujoco_study_table_sets_each_strategy_beside_constant_at_its_robots_settings(tmp_path):
    """One row a robot at its study's settings (Hopper-v5 at CleanRL's, the others at the Zoo's): each strategy's
    Metric II, mean ± std, and its 95% Welch interval against constant's, marked where it leaves out 0; a cell of too
    few seeds gives no interval, and a robot's runs at other settings stay out of it."""
    levels = {"constant": 100.0, "linear": 130.0, "exponential": 101.0, "zshape": 60.0}
    for (root, env_id, config), (schedule, level), seed in itertools.product(
            [("runs", "Hopper-v5", {"settings": "cleanrl"}), ("runs/zoo", "Hopper-v5", {}),
             ("runs", "HalfCheetah-v5", {})], levels.items(), (1, 2, 3)):
        make_run(tmp_path / root, env_id, schedule, seed, [level + 10.0 * seed] * 100, config=config)
    for seed in (1, 2):
        make_run(tmp_path / "runs", "HalfCheetah-v5", "movavg", seed, [500.0 + seed] * 100)
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    rows = read_csv(out / "mujoco_study.csv")
    assert rows[0] == ["task", *SCHEDULES]
    assert [row[0] for row in rows[1:]] == ["Hopper-v5__cleanrl", "HalfCheetah-v5"]  # Hopper-v5 at the Zoo's: out
    seeds = 10.0 * np.array([1, 2, 3])

    def interval(level):
        low, high = statistics.welch_interval(level + seeds, 100.0 + seeds)
        return f"[{low:.1f}, {high:.1f}]"

    hopper = dict(zip(rows[0], rows[1], strict=True))
    assert hopper["constant"] == "120.0 ± 10.0"
    assert hopper["linear"].startswith("150.0 ± 10.0 [") and hopper["linear"].endswith("] ↑")
    assert hopper["zshape"].endswith("] ↓") and hopper["movavg"] == "—"
    assert hopper["exponential"] == f"121.0 ± 10.0 {interval(101.0)}"
    cheetah = dict(zip(rows[0], rows[2], strict=True))
    assert cheetah["movavg"] == "501.5 ± 0.7 (n=2)"  # two seeds: no interval
    assert (out / "mujoco_study.md").read_text().strip() in (out / "report.md").read_text()


def test_a_checks_extra_seeds_join_their_cell_and_leave_the_grid_as_it_is(tmp_path):
    """A backend check's seeds 4-5 of Walker2d-v5 constant beside a 3-seed grid: their cell is over 5 seeds and says
    so; the grid's other cells carry no seed note and miss nothing, and the probabilities of improvement are over the
    grid's seeds (the extra seeds, far above every other run, would pull every strategy's below 1)."""
    for (env_id, config), (rank, schedule), seed in itertools.product(
            [("CartPole-v1", {}), ("Hopper-v5", {"settings": "cleanrl"}), ("Walker2d-v5", {}),
             ("HalfCheetah-v5", {})], enumerate(SCHEDULES), (1, 2, 3)):
        make_run(tmp_path / "runs", env_id, schedule, seed, [rank * 10.0 + seed] * 100, config=config)
    for seed in (4, 5):
        make_run(tmp_path / "runs", "Walker2d-v5", "constant", seed, [1000.0 + seed] * 100)
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    rows = {row[0]: row[1:] for row in read_csv(out / "metric_II.csv")}
    assert rows["Walker2d-v5"][0] == f"{np.mean([1, 2, 3, 1004, 1005]):.1f} ± " \
        f"{np.std([1, 2, 3, 1004, 1005], ddof=1):.1f} (n=5)"
    assert rows["Walker2d-v5"][1] == "12.0 ± 1.0" and rows["CartPole-v1"][0] == "2.0 ± 1.0"
    assert "### Missing or incomplete runs\n\n- none" in (out / "report.md").read_text()
    for name in ("improvement", "improvement_mujoco_study"):
        assert [row[:2] for row in read_csv(out / f"{name}.csv")[1:]] == [
            [schedule, "1.00"] for schedule in SCHEDULES if schedule != "constant"]
    welch = {(row[0], row[1]): row[2] for row in read_csv(out / "welch_ci.csv")[1:]}
    assert welch[("Walker2d-v5", "linear")] == f"{12.0 - np.mean([1, 2, 3, 1004, 1005]):.1f}"  # over all 5


def test_published_ppo_sits_beside_our_constant_runs(tmp_path):
    for seed, (evaluation, level) in enumerate([(1028.6, 400.0), (26.9, 60.0)], start=1):
        run_dir = make_run(tmp_path / "runs", "Hopper-v5", "constant", seed, [level] * 100, summary=True)
        (run_dir / "eval.json").write_text(json.dumps({"mean_return": evaluation, "episodes": 10}))
    make_run(tmp_path / "runs", "Hopper-v5", "linear", 1, [9.0] * 100, summary=True)  # not constant: left out
    make_run(tmp_path / "runs", "CartPole-v1", "constant", 1, [9.0] * 100, summary=True)  # not published: left out
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    assert read_csv(tmp_path / "out" / "published.csv") == [
        ["task", "seeds", "ours: Metric II", "ours: evaluation", "CleanRL", "RL Zoo"],
        ["Hopper-v5", "2", "60.0–400.0", "26.9–1028.6", "2382.9 ± 271.7 (Hopper-v4, 3)",
         "2410.4 ± 10.0 (Hopper-v3, 1)"]]


@pytest.mark.parametrize("content, words", [
    ("source\tenv\n", "the header"),
    ("\t".join(published.COLUMNS) + "\ncleanrl\tCleanRL\tHopper-v5\tHopper-v4\tmany\t1.0\t3\n", "row 2"),
    ("\t".join(published.COLUMNS) + "\ncleanrl\tCleanRL\tHopper-v5\n", "3 fields")])
def test_a_bad_published_table_is_named(tmp_path, content, words):
    (tmp_path / "published.tsv").write_text("# a comment\n" + content)
    with pytest.raises(ReportError, match=words):
        published.read_published(tmp_path / "published.tsv")


def test_movavg_table_gives_when_its_epsilon_reaches_the_floor_and_how_long_it_stays(tmp_path):
    make_run(tmp_path, "Pendulum-v1", "movavg", 1, [1.0] * 100, clip_ranges=(0.2, 0.15, 0.1, 0.1, 0.12, 0.1),
             config={"clip_lower": 0.1})
    make_run(tmp_path, "Pendulum-v1", "movavg", 2, [1.0] * 100, clip_ranges=(0.2, 0.18, 0.1, 0.1, 0.1, 0.1),
             config={"clip_lower": 0.1})
    make_run(tmp_path, "Pendulum-v1", "movavg", 3, [1.0] * 100, clip_ranges=(0.2, 0.2, 0.19, 0.2, 0.21, 0.2),
             config={"clip_lower": 0.1})  # never at its floor
    make_run(tmp_path, "Hopper-v5", "movavg", 1, [1.0] * 100, clip_ranges=(0.3, 0.3, 0.25, 0.3),
             config={"clip_init": 0.2, "clip_lower": 0.1, "clip_upper": 0.3})  # --clip-upper above ε0
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    markdown = (tmp_path / "out" / "movavg.md").read_text()
    assert "| Pendulum-v1 | 3 | 0.1 | 2/3 | 3 | 0%–67% | 17%–67% | 0.10–0.20 | 0.10–0.12 |" in markdown
    assert "| Hopper-v5 | 1 | 0.1 | 0/1 | — | 0% | 75% | 0.30 | — |" in markdown
    header, *rows = read_csv(tmp_path / "out" / "movavg.csv")
    assert header[4:7] == ["first update at the floor", "share of updates at the floor",
                           "share of updates at the ceiling"]
    assert [row[4:7] for row in rows] == [["3", "0.500", "0.167"], ["3", "0.667", "0.167"], ["", "0.000", "0.667"],
                                          ["", "0.000", "0.750"]]


def test_t_test_power_is_the_noncentral_t_not_the_normal_approximation():
    # Walker2D's case: the article's gap of 221.7 at a pooled std of 116, 5 seeds a side. The normal approximation
    # says 4.3 seeds give 80%; the t-test's power at 5 is 0.75, and 80% needs 6.
    assert statistics.t_test_power(221.7, 116.0, 5) == pytest.approx(0.754, abs=0.002)
    assert statistics.seeds_for_power(221.7, 116.0) == 6
    rng, hits = np.random.default_rng(0), 0
    for _ in range(4000):  # what the power means: how often the test finds the gap
        hits += stats.ttest_ind(rng.normal(0, 116, 5), rng.normal(221.7, 116, 5)).pvalue < 0.05
    assert hits / 4000 == pytest.approx(0.754, abs=0.025)
    assert statistics.t_test_power(150.0, 7.1, 5) == 1.0 and statistics.t_test_power(0.0, 5.0, 5) == pytest.approx(0.05)


def test_power_table_sets_the_articles_gap_against_our_spread(tmp_path):
    # CartPole: our constant and linear spread with std 1.58 over 5 seeds; the article's linear is 2.0 above its
    # constant. Acrobot: no spread on either side, so no t-test can say anything.
    for seed, offset in zip(SEEDS, OFFSETS, strict=True):
        for schedule, level in (("constant", 100.0), ("linear", 120.0)):
            make_run(tmp_path, "CartPole-v1", schedule, seed, synthetic_returns(level, offset), summary=True)
        for schedule in ("constant", "linear"):
            make_run(tmp_path, "Acrobot-v1", schedule, seed, synthetic_returns(-80.0, 0.0), summary=True)
    (tmp_path / "ref.tsv").write_text(REFERENCE_HEADER + "".join(
        f"article\tII\t{env}\t{env}\t{strategy}\t{mean}\t1.0\t5\tseeds\n" for env, strategy, mean in (
            ("CartPole-v1", "constant", 100.0), ("CartPole-v1", "linear", 102.0),
            ("Acrobot-v1", "constant", -90.0), ("Acrobot-v1", "linear", -85.0))))
    assert report.main([str(tmp_path), "--out", str(tmp_path / "out"), "--reference", str(tmp_path / "ref.tsv")]) == 0
    header, *rows = read_csv(tmp_path / "out" / "power.csv")
    assert header[2:] == ["article's gap to constant", "pooled std", "seeds", "power at these seeds", "seeds for 80%"]
    power, needed = statistics.t_test_power(2.0, np.std(OFFSETS, ddof=1), 5), statistics.seeds_for_power(2.0, 1.581)
    assert 0.2 < power < 0.6 and needed > 5
    assert rows == [["CartPole-v1", "linear", "2.0", "1.6", "5", f"{power:.2f}", str(needed)],
                    ["Acrobot-v1", "linear", "5.0", "0.0", "5", "—", "—"]]


def test_a_tables_title_is_short_and_the_rest_is_a_line_under_it(report_dir, tmp_path):
    _, out = report_dir
    for path in out.glob("*.md"):
        titles = [line for line in path.read_text().splitlines() if line.startswith("### ")]
        assert titles and all(len(title) <= 4 + tables.TITLE_LENGTH for title in titles), path.name
    assert (out / "welch_ci.md").read_text().splitlines()[:3] == [
        "### Metric II minus constant's: 95% Welch t confidence interval over seeds", "",
        "Time limits bootstrapped (the default)."]
    with pytest.raises(ValueError, match="at most 120 characters"):
        tables.write_markdown(tmp_path / "long.md", ["task"], [], "x" * 121)


def test_seed_ranges_give_metric_two_the_mean_at_half_the_steps_the_gain_and_the_time_limits(tmp_path):
    # 200 episodes over 10,000 steps: the first 100 end by T/2 = 5,000, at the seed's value; the last 100 at 10 times
    # it. Every episode is 10 steps long: linear's runs set a time limit of 10, constant's have CartPole's 500.
    for seed, (schedule, sign) in itertools.product((1, 2), (("constant", 1), ("linear", -1))):
        make_run(tmp_path / "runs", "CartPole-v1", schedule, seed, [sign * seed] * 100 + [sign * 10 * seed] * 100,
                 summary=True, config={"max_episode_steps": 10} if schedule == "linear" else None)
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    header, *rows = read_csv(tmp_path / "out" / "seed_ranges.csv")
    assert header[3:6] == ["Metric II", "at T/2", "gain from T/2"]
    assert rows[0] == ["CartPole-v1", "constant", "1", "10.0000", "1.0000", "9.0000", "0.0000", "0.0000"]
    markdown = (tmp_path / "out" / "seed_ranges.md").read_text()
    assert "| CartPole-v1 | constant | 2 | 10.0–20.0 | 1.0–2.0 | 9.0–18.0 | 0% | 0% |" in markdown
    assert "| CartPole-v1 | linear | 2 | -20.0 to -10.0 | -2.0 to -1.0 | -18.0 to -9.0 | 100% | 100% |" in markdown


def test_twins_part_where_their_episodes_first_differ_and_the_study_variant_learns_later(tmp_path):
    # Episode i ends at step 50·(i + 1) of 10,000. Seed 1's twins part at episode 59 (step 3,000): bootstrapped it
    # scores 500 from there, its twin only from episode 100 on. CartPole's threshold, 475 over 100 episodes, is
    # reached at step 7,700 and 9,750 (1.27 times later); their means at T/2 are 205 and 0. Seed 2's twins are equal.
    runs = tmp_path / "runs"
    for bootstrap, returns in ((True, [0.0] * 59 + [500.0] * 141), (False, [0.0] * 100 + [500.0] * 100)):
        make_run(runs, "CartPole-v1", "constant", 1, returns, summary=True, truncation_bootstrap=bootstrap)
        make_run(runs, "CartPole-v1", "constant", 2, [0.0] * 59 + [500.0] * 141, summary=True,
                 truncation_bootstrap=bootstrap)
    assert report.main([str(runs), "--out", str(tmp_path / "out")]) == 0
    header, *rows = read_csv(tmp_path / "out" / "twins.csv")
    assert header[3:8] == ["parting episode", "part at", "threshold reached later", "at T/2", "Metric II"]
    assert rows == [["CartPole-v1", "constant", "1", "59", "0.3000", f"{9750 / 7700:.4f}", "-205.0000", "0.0000",
                     "not recorded"],
                    ["CartPole-v1", "constant", "2", "", "", "1.0000", "0.0000", "0.0000", "not recorded"]]
    assert ("| CartPole-v1 | constant | 2 | 0.30 | 1.0×–1.3× | -205.0 to 0.0 | 0.0 | not recorded |"
            in (tmp_path / "out" / "twins.md").read_text())


def test_order_table_ranks_the_strategies_beside_the_articles_ranking(tmp_path):
    # CartPole: ours constant 100 > linear 90 = zshape 90, the article's constant > linear > zshape.
    # Acrobot: the same order on both sides. Hopper-v5: no article cells. Pendulum: zshape never ran, so no row.
    for seed, offset in zip(SEEDS, OFFSETS, strict=True):
        for env_id, levels in (("CartPole-v1", (100.0, 90.0, 90.0)), ("Acrobot-v1", (-80.0, -90.0, -85.0)),
                               ("Hopper-v5", (1000.0, 1200.0, 900.0)), ("Pendulum-v1", (-150.0, -160.0, None))):
            for schedule, level in zip(("constant", "linear", "zshape"), levels, strict=True):
                if level is not None and (env_id, seed) != ("Hopper-v5", 5):
                    make_run(tmp_path, env_id, schedule, seed, synthetic_returns(level, offset), summary=True)
    (tmp_path / "ref.tsv").write_text(REFERENCE_HEADER + "".join(
        f"article\tII\t{env}\t{env}\t{strategy}\t{mean}\t1.0\t5\tseeds\n" for env, strategy, mean in (
            ("CartPole-v1", "constant", 100.0), ("CartPole-v1", "linear", 95.0), ("CartPole-v1", "zshape", 92.0),
            ("Acrobot-v1", "constant", -81.0), ("Acrobot-v1", "linear", -95.0), ("Acrobot-v1", "zshape", -84.0))))
    out = tmp_path / "out"
    assert report.main([str(tmp_path), "--out", str(out), "--reference", str(tmp_path / "ref.tsv")]) == 0
    header, *rows = read_csv(out / "order.csv")
    assert header == ["task", "seeds", "ours", "the article's", "same order"]
    assert rows == [["CartPole-v1", "5", "constant > linear = zshape", "constant > linear > zshape", "no"],
                    ["Acrobot-v1", "5", "constant > zshape > linear", "constant > zshape > linear", "yes"],
                    ["Hopper-v5", "4", "linear > constant > zshape", "—", "—"]]
    assert report.table_cell(out, "order", "Acrobot-v1", "ours") == "constant > zshape > linear"


def test_holm_adjusts_each_p_value_for_the_tables_tests():
    from reporting.statistics import holm

    # m = 4 tests: 4·0.01, max(0.04, 3·0.02), max(0.06, 2·0.04), max(0.08, 1·0.5); NaN is no test and stays so
    adjusted = holm([0.04, 0.5, float("nan"), 0.01, 0.02])
    assert adjusted[:2] == pytest.approx([0.08, 0.5]) and adjusted[3:] == pytest.approx([0.04, 0.06])
    assert np.isnan(adjusted[2])
    assert holm([0.3, 0.9]) == pytest.approx([0.6, 0.9]) and holm([0.6, 0.7]) == [1.0, 1.0]
