"""The run-derived numbers of README.md and docs/*.md are the committed reports' (bench.harness.doc_numbers)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from uwbench.bench.cli import main
from uwbench.bench.harness import doc_numbers as dn

ROOT = Path(__file__).resolve().parents[1]
REPORT_FILES = [dn.SUN7, dn.SUN7_TILTED, dn.SUN346, dn.SUN7_METRICS, dn.LIU1, dn.LIU_FIG6, dn.LIU_FIG6_MD, dn.LIU_FIG8,
                dn.PEERS, dn.PAPER_PROVENANCE]


def test_committed_docs_match_the_committed_reports():
    with_blocks, stale = dn.update_docs(ROOT, check=True)
    assert ROOT / "README.md" in with_blocks and ROOT / "docs" / "methods.md" in with_blocks
    assert not stale, "\n".join(map(str, stale))


def test_every_block_is_used_in_the_docs():
    used = {name for p in dn.doc_files(ROOT) for name in dn.OPENING.findall(p.read_text(encoding="utf-8"))}
    assert used == set(dn.BLOCKS)


@pytest.fixture()
def repo(tmp_path):
    """A repository root with a copy of the reports the blocks read and one doc holding two blocks."""
    for name in REPORT_FILES:
        (tmp_path / "reports" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROOT / "reports" / name, tmp_path / "reports" / name)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "x.md").write_text("Results: <!-- generated: refractive_ba_sun2024 -->old<!-- /generated -->.\n\n"
                                            "<!-- generated: aquacal_rendered -->\nold\n<!-- /generated -->\n")
    dn.update_docs(tmp_path)
    return tmp_path


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, 1), encoding="utf-8")


def test_blocks_keep_their_form_and_carry_the_reports_numbers(repo):
    text = (repo / "docs" / "x.md").read_text()
    assert "Results: <!-- generated: refractive_ba_sun2024 -->`sun2024`: normal error " in text  # inline stays inline
    assert "<!-- generated: aquacal_rendered -->\n| scene | method |" in text and "|\n<!-- /generated -->\n" in text
    t7 = dn._sun7(dn.Reports(repo / "reports"))
    assert f"held-out reprojection {t7.cell('refractive_ba', 'Re-projection held-out')} px" in text
    assert dn.update_docs(repo, check=True)[1] == []


def test_a_block_that_differs_is_caught_and_rewritten(repo, capsys):
    doc = repo / "docs" / "x.md"
    normal0 = dn._sun7(dn.Reports(repo / "reports")).cell("refractive_ba", "normal err deg")
    _edit(doc, f"normal error {normal0}°", "normal error 9.99°")  # a hand edit of a generated number
    assert main(["docs", "--check", "--root", str(repo)]) == 1
    out = capsys.readouterr().out
    assert f"{doc}: generated block 'refractive_ba_sun2024' differs from the committed reports (run `uwbench docs`)" in out
    assert "aquacal_rendered" not in out
    assert main(["docs", "--root", str(repo)]) == 0
    normal = dn._sun7(dn.Reports(repo / "reports")).cell("refractive_ba", "normal err deg")
    assert f"normal error {normal}°" in doc.read_text() and dn.update_docs(repo, check=True)[1] == []


def _row_line(path: Path, label: str) -> str:
    return next(line for line in path.read_text(encoding="utf-8").splitlines() if line.startswith(f"| {label} |"))


def test_a_changed_report_makes_the_committed_block_stale(repo):
    path = repo / "reports" / dn.SUN7
    line = _row_line(path, "refractive_ba")
    cells = line.split("|")
    cells[-5] = " 9.99 "  # its normal err deg (the fourth cell from the end)
    _edit(path, line, "|".join(cells))
    _, stale = dn.update_docs(repo, check=True)
    assert [s.block for s in stale] == ["refractive_ba_sun2024"]


def test_rows_that_appear_elsewhere_in_a_table_change_nothing(repo):
    _edit(repo / "reports" / dn.SUN7, "| truth | yes |", "| lavest | yes | 0.1 | 0.2 | 0.3 | 0.3 | 0.1 | 0.2 | 0.3 |  | 0.0000 | "
          "-20.0000 | 1.0 | 1.0 |\n| truth | yes |")
    assert dn.update_docs(repo, check=True)[1] == []


def test_a_missing_row_is_a_clear_error(repo):
    path = repo / "reports" / dn.SUN7
    path.write_text("\n".join(line for line in path.read_text().splitlines() if not line.startswith("| refractive_ba |")))
    with pytest.raises(dn.ReportError, match=r"sun_table7.md: table .* has no row 'refractive_ba' \(rows: zhang, lavest"):
        dn.update_docs(repo, check=True)


def test_a_missing_column_or_report_is_a_clear_error(repo, capsys):
    _edit(repo / "reports" / dn.SUN7, "| d0 err mm |", "| d0 error (mm) |")
    with pytest.raises(dn.ReportError, match=r"has no column 'd0 err mm' \(columns: method, converged"):
        dn.update_docs(repo, check=True)
    _edit(repo / "reports" / dn.SUN7, "| d0 error (mm) |", "| d0 err mm |")
    (repo / "reports" / dn.PEERS).unlink()
    assert main(["docs", "--check", "--root", str(repo)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("uwbench docs: error: ") and "peers/peers.md: no such report" in err and "\n" not in err


def test_malformed_markers_are_refused(repo):
    reports = dn.Reports(repo / "reports")
    with pytest.raises(dn.ReportError, match="needs its own '<!-- /generated -->'"):
        dn.render("a <!-- generated: refractive_ba_sun2024 --> b", reports, "d.md")
    with pytest.raises(dn.ReportError, match="unknown generated block 'nope'"):
        dn.render("<!-- generated: nope -->x<!-- /generated -->", reports, "d.md")


def test_cells_are_read_as_numbers():
    assert dn.number("1.0880 [0.6549–4.4093]") == 1.088
    assert dn.number("-0.5633 [-0.5633–-0.5633]") == -0.5633
    assert dn.number("+0.013") == 0.013
    with pytest.raises(dn.ReportError, match="'—' is not a number"):
        dn.number("—")


def test_reading_rows_are_picked_by_label(repo):
    """Of sun_ga's two rows, each protocol reading's is picked by its label; a table without it is a clear error."""
    path = repo / "reports" / dn.SUN7
    text = path.read_text()
    t = dn._sun7(dn.Reports(repo / "reports"))
    assert dn._sun_ga_row(t, "carried") == ("sun_ga S3 (carried)",) and dn._sun_ga_row(t, "own-fit") == ("sun_ga S3 (own-fit)",)
    assert "lavest" in t.labels() and dn._default_row(t, "liu_4d") == "liu_4d"
    path.write_text(text.replace("| sun_ga S3 (carried) |", "| sun_ga S3 (other) |"))
    with pytest.raises(dn.ReportError, match="no single sun_ga row under the carried reading"):
        dn.sun_ga_d0_sun2024(dn.Reports(repo / "reports"))
