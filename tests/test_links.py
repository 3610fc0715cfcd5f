"""Every link of the pages a reader follows (README.md, docs/, results/) goes somewhere: a file of the repository,
and where it names an anchor, a heading of that file (as GitHub makes anchors of headings)."""

import re
from pathlib import Path

import pytest

from conftest import ROOT

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "results").rglob("*.md")),
            *sorted((ROOT / "benchmarks").glob("*.md"))]


def anchors(page: Path) -> set[str]:
    """The anchors GitHub gives the headings of a Markdown file: lower case, punctuation dropped, spaces as
    hyphens, a repeated one numbered -1, -2, ... (code blocks have no headings)."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    made, seen = set(), {}
    for heading in re.findall(r"^#{1,6} +(.+?) *#*$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", "")).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        made.add(slug if count == 0 else f"{slug}-{count}")
    return made


def links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```|`[^`\n]*`", "", page.read_text(), flags=re.S)
    return [first or second for first, second in LINK.findall(text)]


def test_github_anchors_are_made_as_github_makes_them(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Runs and grids: a run's directory\n## Pixels (CarRacing)\n## Pixels (CarRacing)\n"
                    "```\n# not a heading\n```\n### `--env-backend envpool`\n")
    assert anchors(page) == {"runs-and-grids-a-runs-directory", "pixels-carracing", "pixels-carracing-1",
                             "--env-backend-envpool"}


@pytest.mark.parametrize("page", pages(), ids=lambda page: str(page.relative_to(ROOT)))
def test_every_link_and_anchor_of_a_page_resolves(page):
    broken = []
    for target in links(page):
        if re.match(r"[a-z]+:", target):  # https:, mailto: — outside the repository
            continue
        path, _, anchor = target.partition("#")
        linked = (page.parent / path).resolve() if path else page
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
            broken.append(f"{target}: {linked.name} has no heading with the anchor #{anchor}")
    assert not broken, "\n".join(broken)
