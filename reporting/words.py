"""The words of a reading's judgements, computed from the tables like its numbers: one function per kind of word.

A page writes a judgement as <!--word:KIND|TABLE|ROWS-->WORDS<!--/word-->; report.py --readme replaces WORDS with
what KIND's function says of TABLE.md's rows (ROWS: `;`-separated rows, each named by its first cells as a figure's
row is, comma-separated). A judgement about several rows ("every interval ...") needs all of them to agree: where
they do not, the page must be rewritten, and ReportError says so. tests/test_readme.py checks that every word of the
committed pages is what the data say, so a word flipped by hand ("below" for "above") fails.

    odds     an interval of P(improves) (its CI low and CI high) against even odds, 0.5:
             "lies below even odds" / "contains even odds" / "lies above even odds"
    effect   the same interval as what a strategy does against constant: "hurts" / "neither helps nor hurts
             clearly" / "helps"
    rules    what an interval of P(improves) rules out: "rules out P(improves) below LOW and above HIGH" (a bound
             at 0 or 1 rules nothing out on its side)
    apart    a Welch interval of a difference of means (CI low, CI high) against 0: "told apart" / "not told apart"
    held     of a leave-one-out table's rows (cells "P [low, high]" per strategy), in how many every strategy's
             interval lies below even odds: "N of M" (a kind of the rows together, not of each)
    agree    of a row's marked cells (ours · the reference's, then ≈, ↑ or ↓), how many agree: "N of M"
    higher   of the same cells, how many have ours higher (↑): "N of M"; lower, ours lower (↓)
"""

from __future__ import annotations

import re
from collections.abc import Callable

EVEN_ODDS = 0.5


def against_even_odds(low: float, high: float) -> str:
    """Where a 95% interval of a probability of improvement lies against even odds."""
    if high < EVEN_ODDS:
        return "lies below even odds"
    if low > EVEN_ODDS:
        return "lies above even odds"
    return "contains even odds"


def effect(low: float, high: float) -> str:
    """What an interval of P(improves on constant) shows a strategy to do: an interval on one side of even odds
    shows it; one that contains even odds shows neither."""
    return {"lies below even odds": "hurts", "lies above even odds": "helps",
            "contains even odds": "neither helps nor hurts clearly"}[against_even_odds(low, high)]


def ruled_out(low: float, high: float) -> str:
    """What a 95% interval of P(improves) leaves out, in words: an interval that contains even odds shows no
    effect, but it does say how large an effect could be."""
    sides = ([f"below {low:.2f}"] if low > 0 else []) + ([f"above {high:.2f}"] if high < 1 else [])
    return f"rules out P(improves) {' and '.join(sides)}" if sides else "rules out nothing"


def told_apart(low: float, high: float) -> str:
    """Whether a 95% interval of a difference of means leaves out 0."""
    return "not told apart" if low <= 0 <= high else "told apart"


def agreeing(marks: list[str], mark: str = "≈") -> str:
    """How many of a row's marks are `mark` (≈: ours agrees with the reference; ↑ / ↓: ours is higher / lower), of
    all of them."""
    return f"{sum(each == mark for each in marks)} of {len(marks)}"


def interval(cells: dict[str, str]) -> tuple[float, float]:
    return float(cells["CI low"]), float(cells["CI high"])


def row_marks(cells: dict[str, str]) -> list[str]:
    """The marks that end a comparison row's cells ("500.0 ± 0.0 · 423.4 ± 1.0 ↑"), those that have one."""
    return [match[0] for value in cells.values() if (match := re.search(r"[≈↑↓]$", value.strip()))]


# KIND: what it reads of a row (its cells by column), and the word it makes of that.
KINDS: dict[str, Callable[[dict[str, str]], str]] = {
    "odds": lambda cells: against_even_odds(*interval(cells)),
    "effect": lambda cells: effect(*interval(cells)),
    "rules": lambda cells: ruled_out(*interval(cells)),
    "apart": lambda cells: told_apart(*interval(cells)),
    "agree": lambda cells: agreeing(row_marks(cells)),
    "higher": lambda cells: agreeing(row_marks(cells), "↑"),
    "lower": lambda cells: agreeing(row_marks(cells), "↓"),
}

def all_below(cells: dict[str, str]) -> bool:
    """Whether every interval of a leave-one-out row ("0.31 [0.21, 0.41]" per strategy) lies below even odds."""
    bounds = [re.fullmatch(r"[\d.]+ \[([\d.]+), ([\d.]+)\]", value.strip()) for value in cells.values()]
    intervals = [(float(match[1]), float(match[2])) for match in bounds if match]
    if not intervals:
        raise ValueError("the row has no interval \"P [low, high]\"")
    return all(against_even_odds(*bounds) == "lies below even odds" for bounds in intervals)


# Kinds said of the rows together: what they read of all of them, and the word.
ROWS_KINDS: dict[str, Callable[[list[dict[str, str]]], str]] = {
    "held": lambda rows: f"{sum(map(all_below, rows))} of {len(rows)}",
}

WORD = re.compile(r"<!--word:(?P<kind>\w+)\|(?P<table>[\w.-]+)\|(?P<rows>[^>]*?)-->(?P<words>.*?)<!--/word-->")


def judgement(kind: str, rows: list[dict[str, str]]) -> str:
    """KIND's word for every row of `rows`; ValueError if the rows do not all give the same one."""
    if kind in ROWS_KINDS:
        return ROWS_KINDS[kind](rows)
    if kind not in KINDS:
        raise ValueError(f"unknown kind of word {kind!r}; the kinds: {', '.join([*KINDS, *ROWS_KINDS])}")
    words = {KINDS[kind](cells) for cells in rows}
    if len(words) != 1:
        raise ValueError(f"its rows do not agree ({', '.join(sorted(words))}): say it of each")
    return words.pop()
