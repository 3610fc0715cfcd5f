"""The README's worked examples of "Changing the method" do what the README says they do."""

import dataclasses
import itertools
import re
import subprocess
from pathlib import Path

import pytest

import ppo_clip
import report
import schedules
import tasks
from conftest import ROOT, TINY, make_run, resolve
from reporting import words


def example(name: str) -> str:
    """The Python block that follows <!-- example: NAME --> in the README."""
    match = re.search(rf"<!-- example: {name} -->\n```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert match, f"no example {name!r} in README.md"
    return match.group(1)


@pytest.fixture
def registries():
    """The registries that the examples add to, restored in place afterwards (Args' --clip-schedule choices and
    the modules that imported them hold the same objects)."""
    saved = [(registry, dict(registry)) for registry in (schedules.SCHEDULES, tasks.STUDY_SETTINGS, tasks.TASK_GROUPS)]
    yield
    for registry, content in saved:
        registry.clear()
        registry.update(content)


def test_a_new_strategy(registries, tmp_path, cli):
    exec(example("strategy"), {})
    clip = schedules.make_clip_schedule(ppo_clip.Args(clip_schedule="cosine", clip_init=0.2))
    got = [clip.value(int(f * 1000), 1000) for f in (0, 0.25, 0.5, 0.75, 1)]
    assert got == pytest.approx([0.2, 0.170711, 0.1, 0.029289, 0.0], abs=5e-7)  # the README's test vector
    code, _, err = cli(*TINY, "--clip-schedule", "cosine", "--run-dir", tmp_path / "run")
    assert code == 0, err
    assert resolve("--clip-schedule", "cosine")["clip_end"] == 0.0


def test_a_new_strategy_appears_in_every_table_and_figure(registries, tmp_path, figures):
    exec(example("strategy"), {})
    for schedule, seed in itertools.product(("constant", "linear", "cosine"), (1, 2, 3)):
        make_run(tmp_path / "runs", "CartPole-v1", schedule, seed, [100.0 + seed + (schedule == "cosine")] * 100,
                 summary=True)
    out = tmp_path / "report"
    assert report.main([str(tmp_path / "runs"), "--out", str(out), "--reference",
                        str(ROOT / "references" / "article_tables.tsv")]) == 0  # the README's command
    for name in ("metric_I", "metric_II", "best_counts", "welch_ci", "improvement"):
        assert "cosine" in (out / f"{name}.md").read_text(), name
    header, _, row = (line for line in (out / "metric_II_vs_article.md").read_text().splitlines() if line[:1] == "|")
    assert header == "| task | constant | linear | cosine |"
    assert row.endswith("| 103.0 ± 1.0 · — |")  # the article has no cosine cell
    assert "cosine (3 seeds)" in figures["curves_classic.png"][0]["legend"]
    assert "cosine" in figures["schedules.png"][0]["legend"]
    assert "cosine" in figures["improvement.png"][0]["y"]


def test_a_new_task(registries, tmp_path, cli):
    exec(example("task"), {})
    config = resolve("--env-id", "LunarLander-v3")
    assert config["num_envs"] == 16 and config["gamma"] == 0.999 and config["ent_coef"] == 0.01
    assert config["learning_rate"] == ppo_clip.Args.learning_rate  # what the row leaves out keeps the default
    assert "LunarLander-v3" in tasks.study_tasks()
    code, _, err = cli("--env-id", "LunarLander-v3", "--num-envs", "2", "--num-steps", "64", "--total-timesteps",
                       "128", "--eval-episodes", "0", "--run-dir", tmp_path / "run")
    assert code == 0, err


@pytest.mark.parametrize("page, section, least", [("README.md", ("## Results", "## Changing the method"), 1),
                                                  ("results/README.md", ("## The headline", None), 5),
                                                  ("results/mujoco.md", ("# Beyond", None), 2)])
def test_the_results_tables_are_the_committed_reports(page, section, least, tmp_path):
    """Every table of the README's Results section and of results/README.md is, to the letter, the file of
    results/report it names (as git holds it), and report.py --readme is what puts it there."""
    text = (ROOT / page).read_text()
    text = text[text.index(section[0]):text.index(section[1]) if section[1] else None]
    if subprocess.run(["git", "status"], cwd=ROOT, capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    tables = report.README_TABLE.findall(text)
    assert len(tables) >= least
    starts = re.findall(r"\n\n(?:<!-- .* -->\n)?### .*\n\n(?:[^|\n].*\n\n)?\|", text)  # every table, titled
    assert len(starts) == len(tables)  # no table without its file
    for name in tables:
        held = subprocess.run(["git", "show", f":{name}"], cwd=ROOT, capture_output=True, text=True).stdout
        assert f"<!-- {name} -->\n{held.strip()}\n\n" in text, name  # a blank line ends the table
    # --readme rewrites exactly those tables from a report directory
    (tmp_path / "out").mkdir()
    for name in tables:
        (tmp_path / "out" / Path(name).name).write_text(f"### {Path(name).stem}\n\n| x |\n|---|\n| 1 |\n")
    copy = tmp_path / "README.md"
    copy.write_text(words.WORD.sub("", report.FIGURE.sub("", text)))  # the tables alone
    assert report.update_readme(copy, tmp_path / "out") == len(tables)
    assert copy.read_text().count("| x |") == len(tables) and "\n| task |" not in copy.read_text()
    assert "<!--legend-->" not in text or report.LEGEND in text  # the legend as report.py writes it


def shown(text: str) -> str:
    """The text a reader sees of a page's figures and judgements: their values, without the comments around them."""
    return words.WORD.sub(lambda match: match["words"], report.FIGURE.sub(lambda match: match["value"], text))


def test_a_figure_is_the_cell_its_placeholder_names(tmp_path):
    (tmp_path / "movavg.md").write_text("### t\n\n| task | seeds | floor |\n|---|---|---|\n| A-v1 | 5 | 0.1 |\n"
                                        "| B-v1 | 3 | 0.05 |\n")
    text = "floor <!--fig:movavg|B-v1|floor-->0.2<!--/fig--> of <!--fig:movavg|B-v1|seeds-->?<!--/fig--> seeds"
    assert shown(report.fill_figures(text, tmp_path, "page")) == "floor 0.05 of 3 seeds"
    for bad, message in (("movavg|C-v1|floor", "0 rows"), ("movavg|A-v1|mean", "no column 'mean'"),
                         ("gaits|A-v1|floor", "gaits.md is not among")):
        with pytest.raises(report.ReportError, match=re.escape(message)):
            report.fill_figures(f"<!--fig:{bad}-->1<!--/fig-->", tmp_path, "page")


def typed_numbers(text: str) -> set[str]:
    """The numbers of `text` that no figure placeholder or generated table fills in, leaving out links' targets,
    code, the article's words (in quotes) and T/2."""
    prose = re.sub(r"\]\([^)]*\)|`[^`]*`|\"[^\"]*\"|T/2", "]",
                   report.README_TABLE.sub("", words.WORD.sub("", report.FIGURE.sub("", text))))
    return {number.rstrip(",.") for number in re.findall(r"(?<![\w.-])\d[\d,.]*%?(?![\w])", prose)}


# Numbers that the README's findings may write without a figure: seed counts, the episodes of Metric II, and the
# 95% of an interval.
CONSTANTS = {"1", "3", "5", "100", "95%"}
# And results/README.md's readings: those, 0 (an interval contains it, ε shrinks to it), a t-test's 5% level and the
# 80% power it is asked for, 0.5 (even odds), CartPole's capped return of 500, the PyBullet tasks' ε0 of 0.4 and the
# evaluation of 1,500 above which a Hopper hops.
READING_CONSTANTS = CONSTANTS | {"0", "5%", "80%", "0.5", "500", "0.4", "1,500"}


# The pages of results/ that read the tables (method.md reads none), and the least figures each fills in.
READINGS = {"results/README.md": 6, "results/classic.md": 30, "results/box2d.md": 30, "results/pybullet.md": 50,
            "results/mujoco.md": 30, "results/across.md": 20}


@pytest.mark.parametrize("page, start, end, constants, least", [
    ("README.md", "## Results", "## Changing the method", CONSTANTS, 4),
    *((page, "\n## " if page == "results/README.md" else "<!--/legend-->", None, READING_CONSTANTS, least)
      for page, least in READINGS.items())])
def test_every_number_of_a_reading_is_a_figure_of_the_committed_report(page, start, end, constants, least):
    text = (ROOT / page).read_text()
    assert report.fill_figures(text, ROOT / "results" / "report", page) == text  # every figure as report.py has it
    assert report.fill_words(text, ROOT / "results" / "report", page) == text  # every judgement as the data say
    assert report.fill_legend(text) == text  # and the legend as report.py writes it
    reading = text[text.index(start):text.index(end) if end else None]
    typed = typed_numbers(reading) - constants
    assert not typed, f"numbers typed by hand: {sorted(typed)}"
    assert reading.count("<!--fig:") >= least


def test_results_readme_is_a_summary_a_person_reads():
    page = shown((ROOT / "results" / "README.md").read_text())
    assert len(page.encode()) <= 10 * 1024
    sections = re.findall(r"^## (.+)$", page, re.M)
    assert sections[0] == "The answer" and "The headline" in sections  # the answer first
    assert page.index("report/improvement_forest.png") < page.index("## The headline")
    for table in ("headline", "leave_one_task_out", "leave_one_seed_out", "compute_total", "missing_runs"):
        assert f"<!-- results/report/{table}.md -->" in page, table
    assert "after Holm" in page and "```bash\npip install -r requirements.txt\npython ppo_clip.py" in page
    for group in ("classic.md", "box2d.md", "pybullet.md", "mujoco.md"):
        assert f"]({group})" in page, group


@pytest.mark.parametrize("group", ["classic", "box2d", "pybullet", "mujoco"])
def test_a_task_groups_page_opens_with_its_legend(group):
    page = (ROOT / "results" / f"{group}.md").read_text()
    title, _, rest = page.partition("\n")
    assert title.startswith("# ")
    first = rest[:rest.index("<!--/legend-->")]  # nothing but links before the legend
    assert f"<!--legend-->\n{report.LEGEND}\n" in first and "![" not in first and "<!--fig:" not in first
    for word in ("Metric I ", "Metric II", "≈", "↑", "↓"):
        assert word in report.LEGEND, word


def test_every_figure_report_py_draws_is_shown_on_a_page():
    listed = subprocess.run(["git", "ls-files", "results/report/*.png"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    drawn = {Path(name).name for name in listed.stdout.split()}
    assert len(drawn) > 20
    pages = [ROOT / "README.md", *(ROOT / "results").glob("*.md"), *(ROOT / "docs").glob("*.md")]
    linked = set(re.findall(r"report/([\w.-]+\.png)\)", "".join(page.read_text() for page in pages)))
    assert {"improvement_forest.png", "schedules.png", "curves_classic.png"} <= linked  # shown where they are read
    report_md = (ROOT / "results" / "report" / "report.md").read_text()  # and every one from report.md
    assert set(re.findall(r"\]\(([\w.-]+\.png)\)", report_md)) == drawn


def test_the_readme_is_a_front_door():
    readme = shown((ROOT / "README.md").read_text())
    assert len(readme.encode()) <= 16 * 1024
    results = readme[readme.index("## Results"):readme.index("## Changing the method")]
    assert len(results.encode()) <= 5 * 1024
    assert "results/README.md" in results
    answer, forest, headline = (results.index(mark) for mark in ("**Does ", "improvement_forest.png", "### Metric II"))
    assert answer < forest < headline  # the answer, the forest plot, then the headline table
    for page in re.findall(r"\]\(((?:docs|results|benchmarks)/[\w./-]+?)(?:#[\w-]+)?\)", readme):
        assert (ROOT / page).exists(), page


def test_readme_tables_end_with_a_blank_line(tmp_path):
    """Text right after a table would render as one more row of it; --readme puts a blank line between, and what
    follows, a heading or a paragraph, stays the page's own."""
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results/report/metric_II.md -->\n### old\n\n| task |\n|---|\n| 1 |\nFindings:\n")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "metric_II.md").write_text("### Metric II\n\n| task |\n|---|\n| 2 |\n")
    assert report.update_readme(readme, tmp_path / "out") == 1
    assert readme.read_text().endswith("### Metric II\n\n| task |\n|---|\n| 2 |\n\nFindings:\n")
    assert report.update_readme(readme, tmp_path / "out") == 1  # and leaves it so
    assert readme.read_text().count("| 2 |\n\nFindings:") == 1
    (tmp_path / "out" / "metric_II.md").write_text("### Metric II\n\nA note.\n\n| task |\n|---|\n| 3 |\n")
    assert report.update_readme(readme, tmp_path / "out") == 1  # a table with a line of text under its title
    assert readme.read_text().endswith("### Metric II\n\nA note.\n\n| task |\n|---|\n| 3 |\n\nFindings:\n")
    readme.write_text("<!-- results/report/metric_II.md -->\n### no rows yet\n\n## Next\n\nText.\n")
    report.update_readme(readme, tmp_path / "out")  # a heading after a title is the page's own, not a note
    assert readme.read_text().endswith("\n## Next\n\nText.\n")


def test_readme_marker_without_its_table_is_an_error(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results/report/metric_IX.md -->\n### Metric IX\n\n| task |\n|---|\n")
    (tmp_path / "out").mkdir()
    with pytest.raises(report.ReportError, match="metric_IX.md"):
        report.update_readme(readme, tmp_path / "out")


def test_the_docs_table_of_the_tasks_settings_is_the_registrys():
    # docs/method.md shows tasks.STUDY_SETTINGS as ppo_clip.py --help prints them (tests/test_cli.py keeps the
    # article's values apart, on purpose)
    text = (ROOT / "docs" / "method.md").read_text()
    block = text.split("<!-- tasks.settings_help:", 1)[1].split("```text\n", 1)[1].split("\n```", 1)[0]
    assert block == tasks.settings_help(dataclasses.asdict(ppo_clip.Args())), "paste tasks.settings_help's text"


def test_the_words_of_a_judgement_are_computed_from_the_interval():
    assert [words.against_even_odds(*ci) for ci in ((0.1, 0.49), (0.3, 0.5), (0.5, 0.8), (0.51, 0.9))] == [
        "lies below even odds", "contains even odds", "contains even odds", "lies above even odds"]
    assert [words.effect(*ci) for ci in ((0.1, 0.4), (0.43, 0.83), (0.6, 0.7))] == [
        "hurts", "neither helps nor hurts clearly", "helps"]
    assert [words.told_apart(*ci) for ci in ((-3.0, -0.1), (-1.0, 2.0), (0.0, 4.0), (0.2, 4.0))] == [
        "told apart", "not told apart", "not told apart", "told apart"]
    assert words.agreeing(["≈", "↑", "≈", "↓", "≈"]) == "3 of 5"
    row = {"task": "A-v1", "constant": "1.0 · 2.0 ↓", "linear": "3.0 · 2.0 ↑", "zshape": "2.0 · 2.0 ↓"}
    assert [words.KINDS[kind](row) for kind in ("agree", "higher", "lower")] == ["0 of 3", "1 of 3", "2 of 3"]


def test_a_judgement_is_its_rows_word_and_rows_that_disagree_are_an_error(tmp_path):
    (tmp_path / "improvement.md").write_text("| strategy | P(improves on constant) | CI low | CI high |\n"
                                             "|---|---|---|---|\n| linear | 0.3 | 0.2 | 0.4 |\n"
                                             "| zshape | 0.4 | 0.3 | 0.45 |\n| movavg | 0.6 | 0.45 | 0.7 |\n")
    text = "every interval <!--word:odds|improvement|linear;zshape-->contains even odds<!--/word-->"
    assert shown(report.fill_words(text, tmp_path, "page")) == "every interval lies below even odds"
    for bad, message in (("odds|improvement|linear;movavg", "its rows do not agree"),
                         ("odds|improvement|cosine", "0 rows"), ("colour|improvement|linear", "unknown kind")):
        with pytest.raises(report.ReportError, match=message):
            report.fill_words(f"<!--word:{bad}-->x<!--/word-->", tmp_path, "page")


@pytest.mark.parametrize("page", ["README.md", *READINGS])
def test_a_word_flipped_by_hand_is_not_what_the_data_say(page):
    text = (ROOT / page).read_text()
    judgements = list(words.WORD.finditer(text))
    assert judgements  # the page writes its judgements as words computed from the tables
    for match in judgements:
        other = {"contains even odds": "lies above even odds", "lies below even odds": "contains even odds"}.get(
            match["words"], "not " + match["words"])
        flipped = text[:match.start("words")] + other + text[match.end("words"):]
        assert report.fill_words(flipped, ROOT / "results" / "report", page) != flipped
