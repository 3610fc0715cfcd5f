"""The study's tables and figures from a directory of finished runs, beside the article's and the authors' numbers.

    python report.py results                                  # writes results/report/
    python report.py runs/paper --out DIR --reference references/article_tables.tsv
    python report.py results --reference references/article_tables.tsv --reference references/authors_runs.tsv \
        --readme README.md results/*.md                       # results/report/, and the pages that show it

--readme also fills in the page's figures: <!--fig:TABLE|ROW|COLUMN-->VALUE<!--/fig--> becomes the cell of TABLE.md in
COLUMN, in the row whose first cells are ROW's comma-separated values, so that a number of the prose is the table's;
and its judgements, <!--word:KIND|TABLE|ROWS-->WORDS<!--/word-->, the words reporting/words.py computes from the rows;
and the legend of a task group's page, <!--legend-->...<!--/legend-->, LEGEND.

Reads every run directory under RUNS_DIR (config.json, episodes.csv, updates.csv, summary.json or checkpoint.pt)
and writes, for each variant of the runs (the way they were made: bootstrapped on gymnasium's envs, the default;
--no-truncation-bootstrap, the study's handling, whose files end in __no-truncation-bootstrap; --env-backend envpool,
__envpool), tables as NAME.md and NAME.csv, and figures:

    metric_I, metric_II       Metric I (mean return of all training episodes) and II (of the last 100): task ×
                              strategy, mean ± std over seeds
    metric_I_vs_REF, ...      with --reference: ours beside the reference's cell ("—" if it has none), and a mark
    best_counts[_GROUP]       per strategy and metric: in how many of the study's tasks it had the best mean (of those
                              where every strategy ran; a tie counts for each tied strategy); best_counts_mujoco:
                              the same over the tasks beyond the study, apart
    order                     per task where every strategy ran: the strategies ranked by their Metric II mean,
                              beside the article's ranking (its Table III) and whether the two are the same
    threshold                 per task × strategy: how many runs the mean of 100 consecutive training episodes takes
                              to the task's threshold (THRESHOLDS, else gymnasium's reward_threshold), and when
    leave_one_task_out, leave_one_seed_out
                              P(improves on constant) over the study's tasks with each task, and each seed, left
                              out: how much the answer leans on one of them
    welch_ci                  95% Welch t interval of Metric II(strategy) − Metric II(constant), per task
    improvement[_GROUP]       (and .png) P(strategy improves on constant), rliable, 95% stratified bootstrap CIs,
                              over the study's tasks where every strategy has the most seeds (≥ 3), and each group's
                              share; improvement_mujoco_study and _robots: over the MuJoCo robots, each at its
                              study's settings (reporting/robots.py), and over those with the PyBullet robots
    movavg                    movavg's ε as its runs used it: the first update at its floor ε_lb, the share of updates
                              there and at its ceiling ε_ub, ε at the end and its highest after the floor (per task
                              over seeds; per run in CSV)
    power                     per task × strategy: the article's Metric II gap to constant (its Table III), our pooled
                              std, a 5%-level t-test's power at our seeds and the seeds a side that 80% needs
    seed_ranges               per task × strategy, the range over seeds of Metric II, of the 100-episode mean at T/2,
                              of the gain from there, and of the share of episodes cut at the time limit
    twins                     per task × strategy whose seeds ran in both time-limit variants: where the twins part,
                              how many times later the study's reaches the threshold, its T/2 mean and Metric II
    compute                   core-hours per task (a population's shared among its runs), its speed, the CPUs,
                              whether the loss was compiled and the runs a process held
    gaits                     per run of a task in GAITS (Hopper-v5), every variant: its deterministic evaluation,
                              Metric II, and its gait (hops above 1,500, else stands)
    backends                  per task, settings and strategy run on both env backends: each seed's Metric II on
                              gymnasium's envs and on EnvPool's, and Welch's p (the learning check of EnvPool)
    mujoco_study              per MuJoCo robot at its study's settings (reporting/robots.py): each strategy's
                              Metric II, mean ± std, and its 95% Welch interval against constant's
    published                 per MuJoCo robot and variant, constant ε: our Metric II and evaluation (the range over
                              seeds) beside published PPO's (references/published_ppo.tsv)
    missing_runs              per study task, the runs of its grid (every strategy, seeds 1–5, bootstrapped) that
                              have not finished, a task with none among them
    compute_total             core-hours of every finished run, per variant and in all
    curves_GROUP.png          learning curves per task group: mean over seeds, light band ± std, dark band ± s.e.
    schedules.png             ε against t/T, a panel per ε0; a strategy whose ε follows the run: the ε its runs used
    clipped_objective.png     the clipped objective against r for Â > 0 and Â < 0 at a few t
    report.md                 all tables, the runs that are missing or incomplete, and a link to each figure

The tasks, strategies and task groups come from tasks.study_tasks(), schedules.SCHEDULES and tasks.TASK_GROUPS:
a strategy or task registered there appears in every table and figure. Returns are the raw environment returns
that the runs logged. Std is the sample std over seeds (ddof 1). A run counts only when it finished; the report
names every run that is missing (another run has its task, strategy and seed values, but it is not there) or
incomplete, instead of quietly averaging fewer seeds.

Agreement with a reference, the mark after each pair of numbers: ≈ they agree; ↑ / ↓ ours is higher / lower
beyond what the spread explains.
    - n ≥ 3 seeds of ours, the reference's std over seeds (the article's Table III): Welch's t-test from the two
      means, stds and seed counts (scipy's ttest_ind_from_stats); ≈ when p ≥ 0.05.
    - n ≥ 3 seeds, the reference's std over episodes (Table II, the authors' runs), which says nothing of how a
      seed's mean varies: ≈ when its mean of m seeds lies in our seeds' 95% prediction interval for such a mean,
      mean ± t(0.975, n − 1) · s · sqrt(1/n + 1/m), s our seeds' std.
    - One seed, the reference's std over seeds: the weak check, in parentheses, (≈) when within 2 of its stds.
    - Two seeds (t(0.975, 1) = 12.7 tells nothing), or one seed against a std over episodes: no mark.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

from reporting import words
from reporting.figures import forest_figure, learning_curves, objective_figure, schedule_figure
from reporting.finished import (
    FinishedRun,
    Reference,
    ReportError,
    load_runs,
    ordered,
    ordered_tasks,
    read_reference,
    variant_title,
)
from reporting.published import published_table
from reporting.robots import mujoco_study_table, robot_improvement_tables
from reporting.summary import compute_total_table, leave_out_tables, missing_runs_table
from reporting.tables import TABLES, Variant, backend_table, comparison_table, gait_table, headline_table
from reporting.twins import twins_table
from schedules import SCHEDULES
from tasks import TASK_GROUPS

# A table's marker, its title, the note under it (a line that is neither a row nor a heading) and its rows: what follows
# them, a heading or a paragraph, is the page's own.
README_TABLE = re.compile(r"<!-- (results/report/[\w.-]+\.md) -->\n### .*?\n\n(?:[^|#\n].*\n\n)?(?:\|.*\n)+\n*")


def update_readme(readme: Path, out: Path) -> int:
    """Replace each table that follows a `<!-- results/report/NAME.md -->` marker in `readme` with out/NAME.md.
    Each table is left followed by a blank line: in GitHub's Markdown, a line of text right after a table is one
    more row of it. Returns how many were replaced; a marker whose file is not in `out` is an error."""
    def table(match):
        path = out / Path(match.group(1)).name
        if not path.exists():
            raise ReportError(f"--readme {readme}: {match.group(1)} is not among the tables written to {out}")
        return f"<!-- {match.group(1)} -->\n{path.read_text().strip()}\n\n"

    text, count = README_TABLE.subn(table, readme.read_text())
    text = fill_figures(fill_legend(text), out, f"--readme {readme}")
    readme.write_text(fill_words(text, out, f"--readme {readme}"))
    return count


# A number of the prose, filled in from a table report.py wrote: <!--fig:TABLE|ROW|COLUMN-->VALUE<!--/fig-->, the cell
# of out/TABLE.md in COLUMN and in the one row whose first cells are ROW's comma-separated values. The comments do
# not show on the page, so a reader sees VALUE, the cell as the table prints it.
FIGURE = re.compile(r"<!--fig:(?P<table>[\w.-]+)\|(?P<row>[^|>]*)\|(?P<column>[^>]*?)-->(?P<value>.*?)<!--/fig-->")


def table_row(out: Path, table: str, row: str) -> dict[str, str]:
    """The cells, by column, of the row of out/TABLE.md whose first cells are `row`'s comma-separated values;
    ReportError if the table or exactly one such row is not there."""
    path = out / f"{table}.md"
    if not path.exists():
        raise ReportError(f"{table}|{row}: {table}.md is not among the tables written to {out}")
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    header, *rows = ([cell.strip() for cell in line.strip("|").split(" | ")] for line in lines[:1] + lines[2:])
    keys = row.split(",") if row else []
    matches = [cells for cells in rows if cells[:len(keys)] == keys]
    if len(matches) != 1:
        raise ReportError(f"{table}|{row}: {len(matches)} rows of {table}.md begin with {keys}")
    return dict(zip(header, matches[0], strict=True))


def table_cell(out: Path, table: str, row: str, column: str) -> str:
    """The cell of out/TABLE.md in `column`, in the row whose first cells are `row`'s comma-separated values;
    ReportError if the table, the column or exactly one such row is not there."""
    cells = table_row(out, table, row)
    if column not in cells:
        raise ReportError(f"{table}|{row}|{column}: {table}.md has no column {column!r}")
    return cells[column]


def fill_figures(text: str, out: Path, where: str) -> str:
    """`text` with every figure placeholder's value replaced by its table's cell."""
    def figure(match):
        try:
            value = table_cell(out, match["table"], match["row"], match["column"])
        except ReportError as error:
            raise ReportError(f"{where}: {error}") from None
        return f"<!--fig:{match['table']}|{match['row']}|{match['column']}-->{value}<!--/fig-->"

    return FIGURE.sub(figure, text)


def fill_words(text: str, out: Path, where: str) -> str:
    """`text` with every judgement's words replaced by what reporting/words.py says of its table's rows."""
    def judged(match):
        keys = dict(zip(("kind", "table", "rows"), (match["kind"], match["table"], match["rows"]), strict=True))
        try:
            rows = [table_row(out, match["table"], row) for row in match["rows"].split(";")]
            value = words.judgement(match["kind"], rows)
        except (ReportError, ValueError) as error:
            raise ReportError(f"{where}: word:{'|'.join(keys.values())}: {error}") from None
        return f"<!--word:{match['kind']}|{match['table']}|{match['rows']}-->{value}<!--/word-->"

    return words.WORD.sub(judged, text)


# The legend that opens each page of a task group, one text for all of them: <!--legend-->\nLEGEND\n<!--/legend-->.
LEGEND = """\
> **Reading this page.** Metric I is the mean return of all of a run's training episodes (how it learns),
> Metric II of its last 100 (where it ends). A cell reads "ours · the reference's", mean ± std over seeds, then a
> mark: ≈ the two agree, ↑ / ↓ ours is higher / lower than the reference by more than the spread explains
> ([the rules](method.md#how-a-cell-is-compared)). *Bootstrapped* runs (the default) bootstrap an episode cut at its
> time limit from V(final observation); *as the study ran* (`--no-truncation-bootstrap`) ends it there. A Welch
> interval is of a strategy's Metric II minus constant's: one that leaves out 0 tells the two apart. The strategies
> set the clipping range ε over the run's progress t/T ([the schedules](report/schedules.png)): constant, linear,
> exponential, zshape (a Z-shaped decline) and movavg (a moving average of |r − 1|). A run's *twin* is its seed run
> the other variant's way; a task's *threshold* is the return that counts as solved; T/2 is half a run's steps."""
LEGEND_BLOCK = re.compile(r"<!--legend-->\n.*?\n<!--/legend-->", re.S)


def fill_legend(text: str) -> str:
    return LEGEND_BLOCK.sub(lambda _: f"<!--legend-->\n{LEGEND}\n<!--/legend-->", text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="report.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs_dir", type=Path, help="directory holding the run directories (searched recursively)")
    parser.add_argument("--out", type=Path, help="where to write the report (default: RUNS_DIR/report)")
    parser.add_argument("--smooth", type=int, default=10, help="learning curves: episodes averaged per point (10)")
    parser.add_argument("--reference", type=Path, action="append", default=[],
                        help="a reference table (references/*.tsv) to set beside ours in the Metric I and II "
                             "tables, with the agreement of each cell; may be given more than once")
    parser.add_argument("--readme", type=Path, nargs="+", action="extend", default=[], help="Markdown files whose "
                        "<!-- results/report/NAME.md --> tables, figures, judgements and legend are replaced by the "
                        "ones just written (--readme README.md results/*.md); may be repeated")
    parser.add_argument("--against", type=Path, help="instead of the study's tables, OUT/comparison.md: each cell "
                        "of RUNS_DIR beside the runs of the same keys under this directory (made another way)")
    return parser


def checked_references(args) -> list[Reference]:
    """The references, once every option is checked (ReportError names the first bad one)."""
    if not args.runs_dir.is_dir():
        raise ReportError(f"RUNS_DIR {args.runs_dir} is not a directory")
    if missing := [readme for readme in args.readme if not readme.is_file()]:
        raise ReportError(f"--readme {missing[0]}: no such file")
    if args.smooth < 1:
        raise ReportError(f"--smooth must be >= 1, got {args.smooth}")
    references = [read_reference(path) for path in args.reference]
    if len({reference.name for reference in references}) < len(references):
        raise ReportError("--reference: two files name the same reference")
    return references


def write_report(runs: list[FinishedRun], problems: list[str], references: list[Reference], out: Path, args) -> None:
    """Every variant's tables and figures, the headline, the gaits and the objective figure, and report.md."""
    sections, variants, started = [], [], time.time()
    for suffix in sorted({run.variant for run in runs}):  # the default way first
        variant_runs, title = [run for run in runs if run.variant == suffix], variant_title(suffix)
        variants.append(variant := Variant(variant_runs, ordered_tasks({run.env_id for run in variant_runs}),
                                           ordered({run.schedule for run in variant_runs}, SCHEDULES), out, suffix,
                                           title, references))
        sections.append(f"## {title[0].upper()}{title[1:]}")
        for table in (*TABLES, leave_out_tables):
            sections += table(variant)
        for group, members in TASK_GROUPS.items():
            if any(run.env_id in members for run in variant_runs):
                learning_curves(variant_runs, group, variant.schedules, out / f"curves_{group}{suffix}.png",
                                args.smooth, title)
        schedule_figure(out / f"schedules{suffix}.png", variant_runs, title)
    if references and variants[0].suffix == "":
        sections.insert(0, headline_table(variants, out))
    robot_sections, robot_estimates = robot_improvement_tables(variants, out)
    sections += mujoco_study_table(variants, out) + robot_sections
    forest_figures(variants, robot_estimates.get("mujoco_study"), out)
    sections += gait_table(runs, out) + backend_table(runs, out)
    sections += published_table(runs, out)
    sections += twins_table(runs, out)
    sections += missing_runs_table(runs, out) + compute_total_table(runs, out)
    objective_figure(out)
    problem_section = "\n".join(["### Missing or incomplete runs", "", *(f"- {p}" for p in problems or ["none"])])
    drawn = sorted(path.name for path in out.glob("*.png") if path.stat().st_mtime >= started - 1)
    figure_section = "\n".join(["## Figures", "", *(f"- [{name}]({name})" for name in drawn)])
    (out / "report.md").write_text("\n\n".join([f"# Report on {args.runs_dir.resolve().name}", f"{len(runs)} "
                                                "finished runs.", *sections, problem_section, figure_section]) + "\n")


def forest_figures(variants: list[Variant], mujoco_study: dict | None, out: Path) -> None:
    """improvement_forest.png of each variant: P(improves) per task group, then over all the study's tasks, then,
    for the default variant, over the MuJoCo robots at their studies' settings (beyond the study, so after "all")."""
    for variant in variants:
        forest = dict(variant.forest)
        if variant.suffix == "" and mujoco_study is not None:
            forest["MuJoCo robots, beyond the study"] = mujoco_study
        if len(forest) > 1:  # one set alone is improvement.png
            forest_figure(out / f"improvement_forest{variant.suffix}.png", forest,
                          f"Does a strategy beat constant? By task group, then over all;\n{variant.title}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.against is not None:
        return compare(args.runs_dir, args.against, args.out or args.runs_dir / "report")
    try:
        references = checked_references(args)
        runs, problems = load_runs(args.runs_dir)
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    for problem in problems:
        print(problem)
    if not runs:
        print(f"report.py: error: no finished run under {args.runs_dir}", file=sys.stderr)
        return 1
    out = args.out or args.runs_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    write_report(runs, problems, references, out, args)
    print(f"report of {len(runs)} finished runs written to {out}"
          + (f"; {len(problems)} missing or incomplete (listed above and in report.md)" if problems else ""))
    try:
        for readme in args.readme:
            print(f"{update_readme(readme, out)} tables of {readme} updated")
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    return 0


def compare(runs_dir: Path, against_dir: Path, out: Path) -> int:
    """report.py RUNS_DIR --against DIR: comparison_table of the two directories' finished runs."""
    try:
        for path in (runs_dir, against_dir):
            if not path.is_dir():
                raise ReportError(f"{path} is not a directory")
        (runs, problems), (against, _) = load_runs(runs_dir), load_runs(against_dir)
        problems = [problem for problem in problems if not problem.startswith("missing")]  # cells compare alone
        if problems or not runs:
            raise ReportError(f"{runs_dir}: " + (problems[0] if problems else "no finished run"))
        out.mkdir(parents=True, exist_ok=True)
        print(comparison_table(runs, against, out, (runs_dir.name, against_dir.name)))
    except ReportError as error:
        print(f"report.py: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
