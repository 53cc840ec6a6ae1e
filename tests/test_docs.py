"""The project's own docs: every "SPEC x.y" the code cites is a section of docs/spec.md,
and nothing points at documents outside the repository."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("algos", "envs", "leaderboard", "suite", "tasks", "tests")
REFERENCE = re.compile(r"SPEC (\d+(?:\.\d+)?)")
HEADING = re.compile(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", re.MULTILINE)


def _source_files():
    for folder in SOURCES:
        yield from (ROOT / folder).rglob("*.py")
    yield ROOT / "README.md"


def test_every_spec_reference_is_a_section_of_docs_spec():
    sections = set(HEADING.findall((ROOT / "docs" / "spec.md").read_text()))
    assert {"1", "2.1", "4.7", "5"} <= sections  # the pattern reads the headings
    cited = {
        (path.relative_to(ROOT).as_posix(), number)
        for path in _source_files()
        for number in REFERENCE.findall(path.read_text())
    }
    assert len(cited) > 100
    assert [item for item in sorted(cited) if item[1] not in sections] == []


def test_nothing_points_outside_the_repository():
    sibling = ".." + "/shared"  # the folder beside a checkout, which a clone does not have
    outside = [
        path.relative_to(ROOT).as_posix()
        for path in [*_source_files(), *(ROOT / "docs").glob("*.md")]
        if sibling in path.read_text()
    ]
    assert outside == []
