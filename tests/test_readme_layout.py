"""README.md's layout table is the import map: each room's row lists exactly the doors
``tests/test_import_directions.py`` allows it, and every room has a row, so the table cannot drift from the code."""
import re
from pathlib import Path

from tests.test_import_directions import ALLOWED

README = Path(__file__).resolve().parents[1] / "README.md"


def layout_rows() -> dict[str, set[str]]:
    """room -> the names of its "may import" cell, from the README's layout table."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("\n## Layout"):]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        match = re.fullmatch(r"`stages/(\w+)(?:/|\.py)`", cells[0]) if len(cells) == 3 else None
        if match:
            rows[match.group(1)] = set(re.findall(r"`([\w.]+)`", cells[2]))
    return rows


def test_the_layout_table_is_the_import_map():
    assert layout_rows() == ALLOWED
