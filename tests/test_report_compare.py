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
    ("0.90 [0.55–5.44]", "1.71 [1.04–6.92]", True),    # a GA row: the intervals overlap
    ("0.9 [0.55–1.2]", "5.6 [4.0–6.9]", False),         # a GA row whose interval moved away
    ("0.9 [0.55–1.2]", "1.5 [1.21–2.0]", True),          # touching within one unit of the last digit
    ("93 [28–159] (2/5 seeds)", "22 [22–23] (2/5 seeds)", True),  # two converged runs claim no interval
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


def test_numbers_print_with_their_significant_digits_and_float_noise_as_a_floor():
    from uwbench.bench.harness.report import SIGNIFICANT_DIGITS, fmt_value

    assert SIGNIFICANT_DIGITS == 2
    assert [fmt_value(v) for v in (0.02812, 50.1448, 1176.185, 0.0, -20.0, 0.099996, 1.9e-13)] == \
        ["0.028", "50", "1176", "0", "-20", "0.10", "<1e-06"]
    assert [fmt_value(v, 3) for v in (0.02812, 50.1448, 0.099996)] == ["0.0281", "50.1", "0.100"]


def test_the_median_interval_is_the_order_statistics_with_binomial_coverage():
    from scipy.stats import binom

    from uwbench.bench.harness.report import fmt_spread, median_interval

    med, lo, hi, cover = median_interval([5.0, 1.0, 4.0, 2.0, 3.0])
    assert (med, lo, hi) == (3.0, 1.0, 5.0) and cover == pytest.approx(1 - 2 / 32)
    med, lo, hi, cover = median_interval(range(10))  # x_(2), x_(9): P(2 <= B <= 8), B ~ Bin(10, 1/2)
    assert (lo, hi) == (1.0, 8.0) and cover == pytest.approx(binom.cdf(8, 10, 0.5) - binom.cdf(1, 10, 0.5)) and cover >= 0.9
    assert median_interval([None, float("nan")]) is None
    assert median_interval([3.0, 1.0, 2.0])[3] == pytest.approx(0.75)  # three seeds: even the min and max fall short
    # The median printed to the decade of the interval's half-width: 1.71 with [1.0, 6.9] is '2'.
    assert fmt_spread([1.04, 1.5, 1.71, 3.0, 6.92]) == "2 [1.0–6.9]"
    assert fmt_spread([0.1, None, 0.2]) == "0.15 [0.10–0.20] (2/3 seeds)"
    assert fmt_spread([0.5, 0.6, 0.7], fmt=".2f") == "0.60 [0.50–0.70]"


def test_the_seed_count_a_gap_needs_is_computed_from_the_interval():
    import pandas as pd

    from uwbench.bench.harness.paper_sun import seeds_needed_line

    def frame(v):
        return pd.DataFrame([{"method": "m", "scene": "s", "set": "water", "split": "train", "view": "all", "camera": "all",
                              "metric": "reprojection_px", "value": v, "unit": "px"}])

    wide = [frame(v) for v in (0.1, 0.5, 1.0, 1.5, 9.0)]  # interval 0.1–9.0 around 1.0: 8.9 px wide
    line = seeds_needed_line(None, {"wide": wide, "tight": [frame(v) for v in (0.19, 0.2, 0.21, 0.2, 0.2)]}, 0.5)
    assert "wide: the median's 94% interval over 5 seeds is 8.9 px wide, wider than the difference (0.5 px): about 1585 seeds" in line
    assert "tight: the median's 94% interval over 5 seeds is 0.02 px wide, narrower than the difference (0.3 px), so 5 seeds suffice" in line
