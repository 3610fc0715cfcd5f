"""results/: the committed runs of the study's grid, and the report that report.py builds from them."""

import csv
import json
import shutil
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

import report
import runs
from conftest import ROOT

RESULTS = ROOT / "results"
# What a clone of results/ costs: git stores and sends every file zlib-compressed, and the runs' CSVs compress about
# 2.5× (41.7 MB of 228 runs are 17 MB in git), so the budget is on that size, not on the checkout's. 45 MB holds
# the five-seeds grid (100 runs, about 5 MB compressed) and the MuJoCo ε_t study (75 runs, about 14 MB). Gzipping the
# CSVs in the tree would not make a clone smaller (git does not compress them twice), and gzipping the committed runs
# would put each of them in the history a second time.
CLONE_BUDGET = 45e6
# The command that made results/report (results/README.md), with the report written elsewhere.
REFERENCES = ["--reference", str(ROOT / "references" / "article_tables.tsv"),
              "--reference", str(ROOT / "references" / "authors_runs.tsv")]


def committed_runs(tmp_path):
    """A copy of the run directories that git tracks under results/ (a local tree may hold runs still going)."""
    listed = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    copy = tmp_path / "results"
    for name in listed.stdout.split():
        relative = (ROOT / name).relative_to(RESULTS)
        if relative.parts[0] != "report":
            (copy / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(ROOT / name, copy / relative)
    return copy


def test_every_committed_run_finished_and_was_evaluated(tmp_path):
    copy = committed_runs(tmp_path)
    run_dirs = sorted(path.parent for path in copy.rglob("config.json"))
    assert len(run_dirs) >= 25
    for run_dir in run_dirs:
        assert runs.run_status(run_dir) == "finished", run_dir.name
        assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 10, run_dir.name
        assert (run_dir / "updates.csv").exists(), run_dir.name
    assert sum(len(zlib.compress(path.read_bytes())) for path in copy.rglob("*") if path.is_file()) < CLONE_BUDGET


@pytest.mark.slow  # rebuilds the whole report from every committed run
def test_report_rebuilds_the_committed_tables_exactly(tmp_path):
    copy = committed_runs(tmp_path)
    out = tmp_path / "report"
    assert report.main([str(copy), "--out", str(out), *REFERENCES]) == 0
    listed = subprocess.run(["git", "ls-files", "results/report"], cwd=ROOT, capture_output=True, text=True)
    committed = [Path(name) for name in listed.stdout.split()]
    tables = sorted(path.name for path in committed if path.suffix in (".md", ".csv"))
    assert "metric_II_vs_article.md" in tables and "report.md" in tables
    assert sorted(path.name for path in out.iterdir() if path.suffix in (".md", ".csv")) == tables
    for name in tables:  # as git holds them (a local grid may have rewritten results/report since)
        held = subprocess.run(["git", "show", f":results/report/{name}"], cwd=ROOT, capture_output=True, text=True)
        assert (out / name).read_text() == held.stdout, name
    figures = sorted(path.name for path in committed if path.suffix == ".png")
    assert figures == sorted(path.name for path in out.glob("*.png"))


@pytest.mark.slow  # reads the check's runs and the committed single runs
def test_the_population_check_rebuilds_its_comparison_exactly(tmp_path):
    # checks/population: populations of the study's tasks beside the committed single runs of the same keys
    check = ROOT / "checks" / "population"
    listed = subprocess.run(["git", "ls-files", str(check)], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0 or not listed.stdout:
        pytest.skip("not a git checkout")
    out = tmp_path / "report"
    assert report.main([str(check), "--against", str(committed_runs(tmp_path)), "--out", str(out)]) == 0
    held = subprocess.run(["git", "show", ":checks/population/report/comparison.md"], cwd=ROOT, capture_output=True,
                          text=True)
    assert (out / "comparison.md").read_text() == held.stdout


def test_metric_two_of_every_committed_cell_is_its_runs_last_100_episodes():
    """Each cell of the committed metric_II tables (every variant) against a recomputation of its own from the runs'
    episodes.csv: the mean of each run's last 100 returns, then mean ± std (ddof 1) over the cell's seeds."""
    cells = {}
    for episodes in sorted(RESULTS.glob("*/episodes.csv")):
        env_id, schedule, _, *variant = episodes.parent.name.split("__")
        with open(episodes, newline="") as file:
            returns = [float(row["return"]) for row in csv.DictReader(file)]
        cells.setdefault(("".join(f"__{part}" for part in variant), env_id, schedule), []).append(
            np.mean(returns[-100:]))
    assert len(cells) >= 80
    tables = {}
    for (suffix, env_id, schedule), metrics in cells.items():
        if suffix not in tables:
            lines = [line for line in (RESULTS / "report" / f"metric_II{suffix}.md").read_text().splitlines()
                     if line.startswith("|")]
            header, *rows = ([cell.strip() for cell in line.strip("|").split(" | ")] for line in lines[:1] + lines[2:])
            tables[suffix] = {row[0]: dict(zip(header, row, strict=True)) for row in rows}
        printed = tables[suffix][env_id][schedule].split(" (n=")[0]
        mean = f"{np.mean(metrics):.1f}"
        assert printed == (f"{mean} ± {np.std(metrics, ddof=1):.1f}" if len(metrics) > 1 else mean), (
            suffix, env_id, schedule)
