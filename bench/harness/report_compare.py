"""Two runs' reports, number by number, at the precision each number is printed with.

A printed number claims its digits: a value printed as 0.0281 says the next run — on another
CPU, with other SIMD paths, a renderer whose last bits differ — prints 0.0281 too, or at most one
unit of its last digit away (a value that sits on a rounding boundary). A random method's row is
printed as ``median [low–high]`` over its seeds, [low, high] the median's interval: it claims
less — that another run's interval overlaps the committed one (two runs of the same random method
agree within their intervals; a changed method moves its interval away). :func:`compare_folders` reads every markdown table of two report
folders and lists each cell that breaks its claim.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from uwbench.core.errors import DataError

NUMBER = re.compile(r"[-+−]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
MIN_SEEDS = 5  # fewer converged GA runs than this: the min and max cover the median less than 90 % of the time
SPREAD = re.compile(r"^\s*(" + NUMBER.pattern + r")\s*\[(" + NUMBER.pattern + r")\s*[–-]\s*(" + NUMBER.pattern + r")\]")


@dataclass(frozen=True)
class Difference:
    file: str
    table: int
    row: str
    column: str
    committed: str
    now: str
    why: str

    def line(self) -> str:
        return (f"{self.file} table {self.table}, row '{self.row}', column '{self.column}': committed {self.committed!r}, "
                f"now {self.now!r} ({self.why})")


def _num(text: str) -> float:
    return float(text.replace("−", "-"))


def unit_of(text: str) -> float:
    """One unit of the last printed digit of a number as printed ('0.0281' -> 1e-4, '50' -> 1, '1e-05' -> 1e-05 x 1)."""
    mant = text.replace("−", "-").lstrip("+-")
    exp = 0
    if "e" in mant.lower():
        mant, e = re.split("[eE]", mant)
        exp = int(e)
    decimals = len(mant.split(".")[1]) if "." in mant else 0
    return 10.0 ** (exp - decimals)


def markdown_tables(text: str) -> list[list[list[str]]]:
    """The pipe tables of a markdown text: each a list of rows (header first), each a list of cell texts."""
    tables, cur = [], []
    for line in text.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if all(re.fullmatch(r":?-{3,}:?", c) for c in cells):
                continue
            cur.append(cells)
        elif cur:
            tables.append(cur)
            cur = []
    if cur:
        tables.append(cur)
    return tables


def compare_cells(committed: str, now: str) -> str | None:
    """Why ``now`` breaks the claim of ``committed`` (None when it keeps it)."""
    if committed == now:
        return None
    spread = SPREAD.match(committed)
    few = re.search(r"\((\d+)/\d+ seeds\)", committed)
    if spread and few and int(few.group(1)) < MIN_SEEDS:
        return None  # an interval over fewer than MIN_SEEDS converged runs covers its median too rarely to claim it
    if spread:
        m = SPREAD.match(now)
        if not m:
            return "no longer a median [low–high]"
        lo, hi = _num(spread.group(2)), _num(spread.group(3))
        lo2, hi2 = _num(m.group(2)), _num(m.group(3))
        slack = max(unit_of(spread.group(2)), unit_of(m.group(2)))
        if lo2 <= hi + slack and lo - slack <= hi2:
            return None
        return f"interval [{lo2:g}, {hi2:g}] does not overlap the committed [{lo:g}, {hi:g}]"
    a, b = NUMBER.findall(committed), NUMBER.findall(now)
    if len(a) != len(b) or NUMBER.sub("#", committed) != NUMBER.sub("#", now):
        return "the cell's text changed"
    for x, y in zip(a, b):
        u = max(unit_of(x), unit_of(y))
        if abs(_num(x) - _num(y)) > u * (1 + 1e-9):
            return f"{x} -> {y} differs by more than one unit of its last printed digit ({u:g})"
    return None


def compare_texts(name: str, committed: str, now: str) -> list[Difference]:
    out = []
    ta, tb = markdown_tables(committed), markdown_tables(now)
    if len(ta) != len(tb):
        return [Difference(name, 0, "-", "-", f"{len(ta)} tables", f"{len(tb)} tables", "a table appeared or went")]
    for i, (a, b) in enumerate(zip(ta, tb), 1):
        if a[0] != b[0] or len(a) != len(b):
            out.append(Difference(name, i, "-", "-", " | ".join(a[0]), " | ".join(b[0]), "the table's columns or rows changed"))
            continue
        header = a[0]
        firsts = [r[0] for r in a[1:]]
        two = len(set(firsts)) < len(firsts)  # rows named by their first two cells where the first repeats
        for ra, rb in zip(a[1:], b[1:]):
            label = " / ".join(ra[:2]) if two else ra[0]
            for j, (ca, cb) in enumerate(zip(ra, rb)):
                why = compare_cells(ca, cb)
                if why:
                    out.append(Difference(name, i, label, header[j] if j < len(header) else str(j), ca, cb, why))
    return out


def compare_folders(committed: Path, now: Path) -> list[Difference]:
    """Every markdown table of ``committed`` (recursively) against the same file under ``now``."""
    committed, now = Path(committed), Path(now)
    files = sorted(p.relative_to(committed) for p in committed.rglob("*.md") if p.name != "README.md")
    if not files:
        raise DataError(f"{committed}: no report tables (*.md) to compare; run the experiment into it first")
    out = []
    for rel in files:
        if not (now / rel).is_file():
            out.append(Difference(str(rel), 0, "-", "-", "present", "missing", f"{now / rel} was not written"))
            continue
        texts = []
        for folder in (committed, now):
            try:
                texts.append((folder / rel).read_bytes().decode("utf-8"))
            except UnicodeDecodeError:
                raise DataError(f"{folder / rel}: not a UTF-8 text file (a report table is Markdown); regenerate it") from None
        out += compare_texts(str(rel), *texts)
    return out
