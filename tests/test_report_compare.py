"""uwbench reproduce: a report's numbers checked at the precision they are printed with."""

from __future__ import annotations

import pytest

from uwbench.bench.harness.report_compare import compare_cells, compare_folders, markdown_tables, unit_of

TABLE = """# a report

- a note with a runtime of 12.3 s that is not a table

| method | px | spread |
| --- | --- | --- |
| zhang | 0.0281 | — |
| sun_ga | 0.14 | 0.90 [0.55–5.44] |
"""


def test_the_unit_of_the_last_printed_digit():
    assert unit_of("0.0281") == pytest.approx(1e-4)
    assert unit_of("50") == 1 and unit_of("-20.000") == pytest.approx(1e-3)
    assert unit_of("1.5e-05") == pytest.approx(1e-6)


def test_tables_are_read_cell_by_cell_and_notes_are_not():
    (t,) = markdown_tables(TABLE)
    assert t[0] == ["method", "px", "spread"] and t[2] == ["sun_ga", "0.14", "0.90 [0.55–5.44]"]


@pytest.mark.parametrize("committed,now,ok", [
    ("0.0281", "0.0281", True),
    ("0.0281", "0.0282", True),          # one unit: a value on a rounding boundary
    ("0.0281", "0.0283", False),         # two units: the printed digit does not hold
    ("50.1427", "50.1448", False),       # another CPU moved it 21 units: printed too finely
    ("50.14", "50.14", True),
    ("(0.0001, 0.0001, 1.0000)", "(0.0002, 0.0001, 1.0000)", True),
    ("(0.0001, 0.0001, 1.0000)", "(0.0004, 0.0001, 1.0000)", False),
    ("train view 4 (12 of 12 views admissible)", "train view 8 (12 of 12 views admissible)", False),
    ("yes", "no", False),
    ("0.90 [0.55–5.44]", "1.71 [1.04–6.92]", True),    # a GA median: within the committed range
    ("0.90 [0.55–5.44]", "5.60 [1.04–6.92]", False),
    ("0.90 [0.55–5.44]", "0.90", False),
])
def test_each_cell_keeps_its_claim_or_says_why_not(committed, now, ok):
    assert (compare_cells(committed, now) is None) == ok


def test_folders_are_compared_file_by_file(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    (a / "tank").mkdir(parents=True)
    (b / "tank").mkdir(parents=True)
    for d in (a, b):
        (d / "README.md").write_text("| x |\n| --- |\n| 1 |\n")  # the index is not compared
    (a / "t.md").write_text(TABLE)
    (b / "t.md").write_text(TABLE.replace("0.0281", "0.0290").replace("12.3 s", "99.9 s"))
    (a / "tank" / "u.md").write_text(TABLE)
    diffs = compare_folders(a, b)
    assert [(d.file, d.row, d.column) for d in diffs] == [("t.md", "zhang", "px"), ("tank/u.md", "-", "-")]
    assert "more than one unit" in diffs[0].why and "was not written" in diffs[1].why
    (b / "tank" / "u.md").write_text(TABLE)
    (b / "t.md").write_text(TABLE)
    assert compare_folders(a, b) == []
