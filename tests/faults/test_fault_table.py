"""The table "What it promises under faults" (docs/faults.md) against the tests: every test a row names
exists, and every fault test has its row, so the table cannot promise what nothing checks."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FAULTS = Path(__file__).resolve().parent
SECTION = "## What it promises under faults"
TABLE = ROOT / "docs" / "faults.md"
TEST_REFERENCE = re.compile(r"`([\w/.]*)::(test_\w+)`")  # `FILE::NAME`, or `::NAME` for the file named before it


def _named_tests() -> set[tuple[Path, str]]:
    """(file, test name) of every test the table's rows name."""
    section = TABLE.read_text().split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| case |")]
    assert rows, f"no rows under {SECTION!r} in {TABLE.relative_to(ROOT)}"
    named = set()
    for row in rows:
        tests_cell = row.rstrip().rstrip("|").rsplit("|", 1)[1]
        references = TEST_REFERENCE.findall(tests_cell)
        assert references, f"a row of the fault table names no test: {row[:80]}"
        file = None
        for path, name in references:
            if path:
                file = ROOT / path if path.startswith("tests/") else FAULTS / path
            assert file is not None, f"`::{name}` follows no file: {row[:80]}"
            named.add((file, name))
    return named


def _defined_tests(file: Path) -> set[str]:
    return set(re.findall(r"^def (test_\w+)\(", file.read_text(), re.MULTILINE))


def test_every_test_the_fault_table_names_exists():
    missing = sorted(f"{file.relative_to(ROOT)}::{name}" for file, name in _named_tests()
                     if not file.is_file() or name not in _defined_tests(file))
    assert missing == []


def test_every_fault_test_has_its_row_in_the_table():
    named = _named_tests()
    unnamed = sorted(f"{file.name}::{name}" for file in FAULTS.glob("test_*.py") if file != Path(__file__).resolve()
                     for name in _defined_tests(file) if (file, name) not in named)
    assert unnamed == []
