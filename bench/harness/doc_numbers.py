"""The run-derived numbers of README.md and docs/*.md, written from the committed reports.

A doc holds marked blocks, ``<!-- generated: NAME -->…<!-- /generated -->``, inline in a sentence or
on lines of their own; BLOCKS maps each NAME to a function from the reports folder to the block's
markdown. The functions read the reports by structure (a markdown table's row labels and column
headers, a CSV's columns), so rows that appear or go elsewhere in a table do not matter; a report, a
row or a column a block needs that is missing is a ReportError naming it. ``uwbench docs`` rewrites
the blocks, ``uwbench docs --check`` only compares, and a default test runs the check.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

from uwbench.core.errors import DataError
from uwbench.core.files import atomic_write_bytes

COMMAND = "uwbench docs"
# A marker quoted in code (`<!-- generated: NAME -->`, as the docs that describe them write it) is text.
BLOCK = re.compile(r"(?<!`)<!-- generated: ([A-Za-z0-9_]+) -->(.*?)(?<!`)<!-- /generated -->", re.S)
OPENING = re.compile(r"(?<!`)<!-- generated: ([A-Za-z0-9_]+) -->")
CLOSING = "<!-- /generated -->"
CLOSINGS = re.compile(r"(?<!`)<!-- /generated -->")


class ReportError(DataError):
    """A report, or a row or column in it, that a generated doc block needs is missing or malformed."""


# --- reading the reports by structure -------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """One markdown table of a report: its header and rows of cells, and the heading it sits under."""

    path: Path
    section: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]

    def column(self, name: str) -> int:
        if name not in self.header:
            raise ReportError(f"{self.path}: table {self.section!r} has no column {name!r} (columns: {', '.join(self.header)}); "
                              f"rerun the experiment that writes it, or update the block in bench/harness/doc_numbers.py")
        return self.header.index(name)

    def row(self, *label: str) -> tuple[str, ...]:
        """The row whose first cells are ``label`` (one cell, or two for tables keyed by two columns)."""
        found = [r for r in self.rows if r[: len(label)] == label]
        if len(found) != 1:
            what = "no" if not found else f"{len(found)}"
            labels = ", ".join(" / ".join(r[: len(label)]) for r in self.rows)
            raise ReportError(f"{self.path}: table {self.section!r} has {what} row {' / '.join(label)!r} (rows: {labels}); "
                              f"rerun the experiment that writes it, or update the block in bench/harness/doc_numbers.py")
        return found[0]

    def cell(self, label: str | tuple[str, ...], column: str) -> str:
        label = (label,) if isinstance(label, str) else label
        return self.row(*label)[self.column(column)]

    def labels(self) -> list[str]:
        return [r[0] for r in self.rows]


def _cells(line: str) -> tuple[str, ...]:
    # A cell may hold an escaped pipe (\|); split on the others only.
    parts = re.split(r"(?<!\\)\|", line.strip().strip("|"))
    return tuple(p.strip().replace("\\|", "|") for p in parts)


def parse_tables(text: str, path: Path) -> list[Table]:
    """Every markdown table in ``text``, each with the nearest heading above it ('' before any)."""
    tables, section, lines = [], "", text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            section = line.lstrip("#").strip()
        if line.startswith("|") and i + 1 < len(lines) and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[i + 1].strip()):
            header = _cells(line)
            rows, i = [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            tables.append(Table(path, section, header, tuple(rows)))
            continue
        i += 1
    return tables


class Reports:
    """The committed reports folder, read once per file."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._text: dict[str, str] = {}

    def text(self, name: str) -> str:
        if name not in self._text:
            path = self.root / name
            if not path.is_file():
                raise ReportError(f"{path}: no such report; a generated doc block reads it (run the experiment that "
                                  f"writes it, e.g. `uwbench run paper`, then `{COMMAND}`)")
            self._text[name] = path.read_text(encoding="utf-8")
        return self._text[name]

    def table(self, name: str, section: str | None = None, first_column: str | None = None,
              section_prefix: str | None = None) -> Table:
        """The one table of report ``name`` under heading ``section`` (or one starting with ``section_prefix``, or
        anywhere) whose first column is ``first_column`` (or any)."""
        found = [t for t in parse_tables(self.text(name), self.root / name)
                 if (section is None or t.section == section) and (first_column is None or t.header[:1] == (first_column,))
                 and (section_prefix is None or t.section.startswith(section_prefix))]
        if len(found) != 1:
            where = f" under heading {section!r}" if section is not None else ""
            raise ReportError(f"{self.root / name}: {'no' if not found else len(found)} table{where} with first column "
                              f"{first_column!r}; rerun the experiment that writes it, or update bench/harness/doc_numbers.py")
        return found[0]

    def csv_rows(self, name: str) -> list[dict[str, str]]:
        return list(csv.DictReader(self.text(name).splitlines()))

    def json(self, name: str) -> dict:
        try:
            return json.loads(self.text(name))
        except json.JSONDecodeError as exc:
            raise ReportError(f"{self.root / name}: not valid JSON ({exc})") from None


def number(cell: str, where: str = "") -> float:
    """The leading number of a cell: '1.0880 [0.6549–4.4093]' -> 1.088, '+0.013' -> 0.013."""
    m = re.match(r"\s*([-+−]?\d+(?:\.\d+)?(?:e[+-]?\d+)?)", cell)
    if not m:
        raise ReportError(f"{where or 'a report cell'}: {cell!r} is not a number")
    return float(m.group(1).replace("−", "-"))


def spread(cell: str) -> str:
    """'1.0880 [0.6549–4.4093]' written as in prose: '1.0880 [0.6549–4.4093]' (the cell, its seeds' note dropped)."""
    return re.sub(r"\s*\(\d+/\d+ seeds\)", "", cell).strip()


def _csv_value(rows: list[dict[str, str]], name: str, value: str, **key: str) -> float:
    found = [r for r in rows if all(r.get(k) == v for k, v in key.items())]
    if len(found) != 1:
        raise ReportError(f"{name}: {'no' if not found else len(found)} rows with "
                          f"{', '.join(f'{k}={v}' for k, v in key.items())}; rerun the experiment that writes it")
    try:
        return float(found[0][value])
    except (KeyError, ValueError):
        raise ReportError(f"{name}: column {value!r} of the row {key} is missing or not a number") from None


# --- the blocks ---------------------------------------------------------------------------------

SUN7, SUN7_TILTED, SUN346 = "paper/sun_table7.md", "paper/sun_table7_tilted.md", "paper/sun_tables_3_4_6.md"
SUN7_METRICS, LIU1, LIU_FIG6, LIU_FIG8 = "paper/sun_table7_metrics.csv", "paper/liu_table1.md", "paper/liu_fig6.csv", "paper/liu_fig8.csv"
LIU_FIG6_MD = "paper/liu_fig6.md"
PEERS, PAPER_PROVENANCE = "peers/peers.md", "paper/provenance.json"
SUN_GA = "sun_ga"
REFRACTIVE_METHODS = ("liu_4d", "refractive_ba")


def _sun7(r: Reports, name: str = SUN7) -> Table:
    """Sun's Table 7 itself (under the report's title), not the datasheet-prior table below it."""
    return r.table(name, first_column="method", section_prefix="Sun et al. 2024, Table 7")


# A method's default reading where a table shows it beside others (bench.harness.paper_readings labels
# them): liu_4d's default is the paper's one-image start, the row labelled plainly "liu_4d".
DEFAULT_ROW = {"liu_4d": ("liu_4d",)}


def _default_row(t: Table, method: str) -> str:
    for label in DEFAULT_ROW.get(method, (method,)):
        if label in t.labels():
            return label
    return method  # Table.row names the missing row and the rows there are


def _sun_ga_row(t: Table, reading: str = "carried") -> tuple[str, ...]:
    """sun_ga's row under a reading of the paper's protocol ('carried' or 'own-fit'): the one sun_ga row, or of
    several the one whose label names the reading."""
    rows = [label for label in t.labels() if label.split(" ")[0] == SUN_GA]
    if len(rows) > 1:
        rows = [label for label in rows if f"({reading})" in label]
    if len(rows) != 1:
        raise ReportError(f"{t.path}: table {t.section!r} has no single sun_ga row under the {reading} reading (rows: "
                          f"{', '.join(t.labels())}); update _sun_ga_row in bench/harness/doc_numbers.py")
    return (rows[0],)


def zhang_sun2024(r: Reports) -> str:
    t = _sun7(r)
    fig8 = r.csv_rows(LIU_FIG8)
    z = {m: _csv_value(fig8, LIU_FIG8, "max_abs_mm", method=m, axis="Z", sigma_px="1.0") for m in ("zhang", *REFRACTIVE_METHODS)}
    fx = number(t.cell("zhang", "fx err px"))
    bigger = "large" if fx > 0 else "small"
    return (f"on `sun2024` its fx is {t.cell('zhang', 'fx err px').lstrip('+-')} px too {bigger}, its mean pose translation error "
            f"{t.cell('zhang', 'pose t err mm')} mm, and in Liu's Fig. 8 rig its Z errors reach "
            f"{z['zhang']:.1f} mm where the refractive models' reach {max(z[m] for m in REFRACTIVE_METHODS):.1f} mm")


def _centre_rule_row(r: Reports, t: Table) -> str:
    """The row of refraction at the optical centre with the in-air camera: ``lavest``, or in reports written
    before lavest was its own method, the row the table's header says holds that model."""
    if "lavest" in t.labels():
        return "lavest"
    m = re.search(r"(\w+) = in-air K and distortion with refraction at the optical centre", r.text(SUN7))
    if not m or m.group(1) not in t.labels():
        raise ReportError(f"{t.path}: no row 'lavest' (refraction at the optical centre) (rows: {', '.join(t.labels())}); "
                          f"rerun `uwbench run paper`")
    return m.group(1)


def lavest_sun2024(r: Reports) -> str:
    t = _sun7(r)
    row = _centre_rule_row(r, t)
    cells = [t.cell(row, c) for c in ("Average Error train", "RMSE train", "Re-projection train")]
    avg, rmse, rep = (number(c) for c in cells)
    rows = r.csv_rows(SUN7_METRICS)
    depths = r.table(SUN346, first_column="image")
    per_view = []
    for image in depths.labels():
        if not image.isdigit():
            continue
        v = _csv_value(rows, SUN7_METRICS, "value", method=row, set="water", split="train", view=str(int(image) - 1),
                       camera="all", metric="reprojection_px")
        per_view.append((number(depths.cell(image, "t_z true (mm)")), v))
    if not per_view:
        raise ReportError(f"{r.root / SUN346}: no per-image rows (1, 2, …) with a 't_z true (mm)'")
    (near_z, near), (far_z, far) = min(per_view), max(per_view)
    values = [v for _, v in per_view]
    where = ("the neglected ray offset matters most near the port" if near > far
             else "the nearest board is not the worst here")
    label = "" if row == "lavest" else f" (the row {row!r} of reports written before lavest was its own method)"
    return (f"average {cells[0]}, RMSE {cells[1]}, reprojection {cells[2]} px (RMSE / mean {rmse / rep:.2f}); "
            f"per view {min(values):.2f}–{max(values):.2f} px, {near:.2f} px on the nearest board (t_z = {near_z:.0f} mm) "
            f"and {far:.2f} px on the farthest ({far_z:.0f} mm){label}: {where}")


def bashar_linear_sun2024(r: Reports) -> str:
    """Both readings of stage 2 on sun2024 (exact tangents, the default; the third-order series) and the tilted port."""
    t, tilted = _sun7(r), _sun7(r, SUN7_TILTED)
    normal = tilted.cell("bashar_linear", "normal err deg")
    tilt = _true_tilt_deg(r, SUN7_TILTED)
    whole = "the whole tilt, by construction" if abs(number(normal) - tilt) < 0.01 else f"against a true tilt of {tilt:g}°"
    exact, series = "bashar_linear", "bashar_linear (series)"
    return (f"On `sun2024` the exact tangents' d0 is {t.cell(exact, 'd0 err mm')} mm off (train RMSE "
            f"{t.cell(exact, 'RMSE train')} px), the series' {t.cell(series, 'd0 err mm')} mm (train RMSE "
            f"{t.cell(series, 'RMSE train')} px); on `sun2024-tilted` the normal error is {normal}°, {whole}")


def _true_tilt_deg(r: Reports, name: str) -> float:
    m = re.search(r"true port: tilt ([\d.]+)°", r.text(name))
    if not m:
        raise ReportError(f"{r.root / name}: its header gives no 'true port: tilt N°'")
    return float(m.group(1))


def sun_ga_d0_sun2024(r: Reports) -> str:
    return f"d0 error {spread(_sun7(r).cell(_sun_ga_row(_sun7(r)), 'd0 err mm'))} mm"


def sun_ga_paper_protocol(r: Reports) -> str:
    t = r.table(SUN346, first_column="image")
    images = [label for label in t.labels() if label.isdigit()]
    if not images:
        raise ReportError(f"{r.root / SUN346}: no per-image rows (1, 2, …)")
    s1 = t.cell("Average", "S1 ours")
    seeds = re.search(r"\((\d+)/(\d+) seeds\)", s1)
    s1_seeds = f" over the {seeds.group(1)} of {seeds.group(2)} seeds that converged" if seeds else ""
    paper_s3 = [number(t.cell(i, "S3 paper")) for i in images]
    parts = []
    for reading in ("carried", "own-fit"):
        col = f"S3 ours ({reading})"
        ours = [number(t.cell(i, col)) for i in images]
        alike = min(ours) >= min(paper_s3) / 2 and max(ours) <= 2 * max(paper_s3)
        parts.append(f"{reading}: {spread(t.cell('Average', col))} px per image, the images' medians "
                     f"{min(ours):.3g}–{max(ours):.3g} px ({'within' if alike else 'not within'} a factor 2 of the paper's "
                     f"{min(paper_s3):.2f}–{max(paper_s3):.2f} px)")
    t7_tilted = _sun7(r, SUN7_TILTED)
    tilted = spread(t7_tilted.cell(_sun_ga_row(t7_tilted), "Re-projection train"))
    return (f"strategy 3 (paper {t.cell('Average', 'S3 paper')} px per image), by reading of its protocol: "
            + "; ".join(parts) + f"; our re-fit (`lsq`) {spread(t.cell('Average', 'S3 re-fit (ours)'))} px; "
            f"strategy 2 {spread(t.cell('Average', 'S2 ours (carried)'))} px carried, "
            f"{spread(t.cell('Average', 'S2 ours (own-fit)'))} px own-fit (paper {t.cell('Average', 'S2 paper')}); strategy 1 "
            f"{spread(s1)} px{s1_seeds} (paper {t.cell('Average', 'S1 paper')}). On the tilted port the model is "
            f"misspecified by design (normal error = the tilt; strategy 3 train reprojection {tilted} px, carried)")


def sun_ga_translation_bounds(r: Reports) -> str:
    """sun2024's farthest board and the translation bound sun_ga derived for it (the Tables 3, 4, 6 header)."""
    t = r.table(SUN346, first_column="image")
    far = max(number(t.cell(i, "t_z true (mm)")) for i in t.labels() if i.isdigit())
    m = re.search(r"translation bounds ±([\d.]+) mm", r.text(SUN346))
    if not m:
        raise ReportError(f"{r.root / SUN346}: its header gives no 'translation bounds ±N mm'")
    fits = "cannot" if far > 500 else "can"
    return (f"the paper's [−500, 500] mm {fits} hold sun2024's farthest boards (t_z up to {far:.0f} mm); "
            f"on sun2024 the derived L is {float(m.group(1)):g} mm")


def liu_4d_sun2024_glass(r: Reports) -> str:
    t = _sun7(r)
    liu = _default_row(t, "liu_4d")
    d0 = number(t.cell(liu, "d0 err mm"))
    glass = re.search(r"true port: tilt [\d.]+°, d0 [\d.]+ mm, t ([\d.]+) mm", r.text(SUN7))
    if not glass:
        raise ReportError(f"{r.root / SUN7}: its header gives no 'true port: … t N mm'")
    t_mm = float(glass.group(1))
    return (f"{d0 / t_mm:+.2f} × t on `sun2024` ({t_mm:g} mm: d0 off by {t.cell(liu, 'd0 err mm')} mm, normal by "
            f"{t.cell(liu, 'normal err deg')}°)")


def _vector(cell: str, where: str) -> list[float]:
    m = re.match(r"\s*\(([^)]*)\)", cell)
    if not m:
        raise ReportError(f"{where}: {cell!r} is not a vector (x, y, z)")
    return [number(v, where) for v in m.group(1).split(",")]


def liu_4d_liu2022_sim(r: Reports) -> str:
    t = r.table(LIU1, first_column="camera")
    where = str(r.root / LIU1)
    d0_err = max(abs(number(t.cell((c, "d0 (mm)"), "liu_4d optimized"), where) - number(t.cell((c, "d0 (mm)"), "truth"), where))
                 for c in ("left", "right"))
    n_err = max(abs(a - b) for c in ("left", "right")
                for a, b in zip(_vector(t.cell((c, "normal n"), "liu_4d optimized"), where), _vector(t.cell((c, "normal n"), "truth"), where)))
    return f"it recovers d0 to {d0_err:.2f} mm and every normal component to {n_err:.4f}"


def liu_fig6_sigma(r: Reports) -> str:
    """What Liu's unitless "σ = 1" can have been: the sentence liu_fig6.md's header computes (the corner noise at
    which each liu_4d reading's held-out error reaches Liu's 0.078 px, scored against the noisy and the noise-free
    corners)."""
    text = r.text(LIU_FIG6_MD)
    m = re.search(r"Liu's 0\.078 px \(Table 1[^:]*\): (.*?)\.\n", text)
    if not m:
        raise ReportError(f"{r.root / LIU_FIG6_MD}: its header has no line \"Liu's 0.078 px (Table 1 …): …\"")
    return m.group(1).replace("**", "")


def refractive_ba_sun2024(r: Reports) -> str:
    t, tilted = _sun7(r), _sun7(r, SUN7_TILTED)
    own, truth = (t.cell(m, "Re-projection held-out") for m in ("refractive_ba", "truth"))
    same = "equal to" if own == truth else f"against {truth} px for"
    return (f"`sun2024`: normal error {t.cell('refractive_ba', 'normal err deg')}°, d0 error "
            f"{t.cell('refractive_ba', 'd0 err mm')} mm, held-out reprojection {own} px, {same} the true "
            f"model on the same detected corners; `sun2024-tilted`: normal error "
            f"{tilted.cell('refractive_ba', 'normal err deg')}°, d0 error {tilted.cell('refractive_ba', 'd0 err mm')} mm")


def aquacal_rendered(r: Reports) -> str:
    t = r.table(PEERS, section="rendered", first_column="scene")
    lines = ["| scene | method | normal err (deg) | d0 err (mm) | baseline err (mm) | held-out reproj (px) | runtime (s) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    scenes = sorted({row[0] for row in t.rows})
    for scene in scenes:
        for method in ("aquacal", "refractive_ba"):
            lines.append(f"| {scene} | {method} | " + " | ".join(t.cell((scene, method), c) for c in
                         ("normal err", "d0 err", "baseline err", "held-out reproj", "runtime")) + " |")
    return "\n".join(lines)


def paper_run_provenance(r: Reports) -> str:
    p = r.json(PAPER_PROVENANCE)
    try:
        wall, sha, cpus = float(p["wall_s"]), str(p["git_sha"])[:7], p["machine"]["cpus"]
        host = p["versions"]["isa"]["host_cpu"]
    except (KeyError, TypeError, ValueError):
        raise ReportError(f"{r.root / PAPER_PROVENANCE}: needs wall_s, git_sha, machine.cpus and versions.isa.host_cpu") from None
    dirty = " (with uncommitted changes)" if p.get("git_dirty") else ""
    return f"{wall:.0f} s for both conditions, commit {sha}{dirty}, {cpus} cores, host CPU {host}"


BLOCKS = {
    "zhang_sun2024": zhang_sun2024,
    "lavest_sun2024": lavest_sun2024,
    "bashar_linear_sun2024": bashar_linear_sun2024,
    "sun_ga_d0_sun2024": sun_ga_d0_sun2024,
    "sun_ga_paper_protocol": sun_ga_paper_protocol,
    "sun_ga_translation_bounds": sun_ga_translation_bounds,
    "liu_4d_sun2024_glass": liu_4d_sun2024_glass,
    "liu_4d_liu2022_sim": liu_4d_liu2022_sim,
    "liu_fig6_sigma": liu_fig6_sigma,
    "refractive_ba_sun2024": refractive_ba_sun2024,
    "aquacal_rendered": aquacal_rendered,
    "paper_run_provenance": paper_run_provenance,
}


# --- the docs -----------------------------------------------------------------------------------


def doc_files(root: str | Path) -> list[Path]:
    """README.md and docs/*.md under the repository root ``root``."""
    root = Path(root)
    paths = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    # A link to nowhere or a folder under a doc's name would be skipped, and its blocks with it, unchecked.
    broken = next((p for p in paths if (p.exists() or p.is_symlink()) and not p.is_file()), None)
    if broken is not None:
        raise ReportError(f"{broken}: not a readable file (a broken link or a folder); restore it")
    return [p for p in paths if p.is_file()]


def render(text: str, reports: Reports, path: str | Path = "the doc", blocks: dict | None = None) -> str:
    """``text`` with every generated block's content written anew. A block on lines of its own keeps
    its markers on their own lines; an inline one stays inline."""
    blocks = BLOCKS if blocks is None else blocks
    if len(CLOSINGS.findall(text)) != len(OPENING.findall(text)) or len(BLOCK.findall(text)) != len(OPENING.findall(text)):
        raise ReportError(f"{path}: every '<!-- generated: NAME -->' needs its own '{CLOSING}' after it")

    def fill(m: re.Match) -> str:
        name, old = m.group(1), m.group(2)
        if name not in blocks:
            raise ReportError(f"{path}: unknown generated block {name!r}; known: {', '.join(sorted(blocks))}")
        new = blocks[name](reports).strip("\n")
        body = f"\n{new}\n" if old.startswith("\n") else new
        return f"<!-- generated: {name} -->{body}{CLOSING}"

    return BLOCK.sub(fill, text)


@dataclass(frozen=True)
class Stale:
    path: Path
    block: str

    def __str__(self) -> str:
        return f"{self.path}: generated block {self.block!r} differs from the committed reports (run `{COMMAND}`)"


def stale_blocks(text: str, new: str, path: Path) -> list[Stale]:
    old_blocks, new_blocks = BLOCK.findall(text), BLOCK.findall(new)
    return [Stale(path, a[0]) for a, b in zip(old_blocks, new_blocks) if a[1] != b[1]]


def update_docs(root: str | Path, check: bool = False, blocks: dict | None = None) -> tuple[list[Path], list[Stale]]:
    """Every doc under ``root`` with its blocks rendered from ``root/reports``: the docs that hold blocks and
    the blocks that differed. Unless ``check``, the differing docs are rewritten."""
    reports = Reports(Path(root) / "reports")
    with_blocks, stale = [], []
    for path in doc_files(root):
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ReportError(f"{path}: not a UTF-8 text file; restore it from git") from None
        if not OPENING.search(text):
            continue
        with_blocks.append(path)
        new = render(text, reports, path, blocks)
        found = stale_blocks(text, new, path)
        stale += found
        if found and not check:
            atomic_write_bytes(path, new.encode("utf-8"))
    return with_blocks, stale
