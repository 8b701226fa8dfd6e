"""The sweep's row store: one Parquet file per finished task, ``DIR/results/KEY.parquet``.

Every file has the sweep's one schema (:func:`axis_dtypes`), is written atomically, and has its SHA-256
beside it (``results/.KEY.sha256.json``, hidden from the dataset reader): a file whose digest does not
match is not finished, and its task runs again. Files of keys that are not this sweep's tasks are set
aside (:func:`set_aside`).
"""

from __future__ import annotations

import io
import logging
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from uwbench.bench.harness.sweep_file import Axis

if TYPE_CHECKING:
    # A worker's tasks make their rows as records and write them with pyarrow: pandas (~0.25 s of
    # every worker's start) is imported only by the client's reading, summary and figures.
    import pandas as pd


log = logging.getLogger("uwbench.sweep")


def axis_dtypes(sweep_axes: list[Axis]) -> dict[str, str]:
    """One column type per axis, the same in every file (the dataset reader needs one schema)."""
    out = {}
    for a in sweep_axes:
        vals = a.values
        if all(isinstance(v, bool) for v in vals):
            out[a.key] = "bool"
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            out[a.key] = "int64"
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out[a.key] = "float64"
        elif all(isinstance(v, str) for v in vals):
            out[a.key] = "string"
        else:
            out[a.key] = "json"  # lists (a distance range): stored as their JSON text
    return out


def _arrow_schema(dtypes: dict[str, str]):
    import pyarrow as pa

    fixed = [("task", pa.string()), ("scene", pa.string()), ("method", pa.string()), ("metric", pa.string()),
             ("value", pa.float64()), ("crlb", pa.float64()), ("reported_std", pa.float64()), ("unit", pa.string()),
             ("set", pa.string()), ("split", pa.string()), ("camera", pa.string()), ("seed", pa.int64()),
             ("runtime_s", pa.float64()), ("converged", pa.bool_()), ("reason", pa.string())]
    kinds = {"bool": pa.bool_(), "int64": pa.int64(), "float64": pa.float64(), "string": pa.string(), "json": pa.string()}
    return pa.schema(fixed + [(k, kinds[t]) for k, t in dtypes.items()])


def arrow_column(values: list, arrow_type):
    """A pyarrow array of ``values`` (None: null; NaN floats: null, as pandas' writer stores them) built
    from its buffers: pa.array on any input imports pandas (pyarrow checks for pandas objects), ~0.25 s
    of a worker's start that its tasks need nowhere else. float64, int64, bool and string columns."""
    import pyarrow as pa

    def bits(flags) -> bytes:
        return np.packbits(np.asarray(flags, dtype=bool), bitorder="little").tobytes()

    if pa.types.is_float64(arrow_type):
        data = np.array([math.nan if v is None else v for v in values], dtype=np.float64)
        valid = ~np.isnan(data)
        body = [pa.py_buffer(data.tobytes())]
    else:
        valid = np.array([v is not None for v in values], dtype=bool)
        if pa.types.is_int64(arrow_type):
            body = [pa.py_buffer(np.array([v if v is not None else 0 for v in values], dtype=np.int64).tobytes())]
        elif pa.types.is_boolean(arrow_type):
            body = [pa.py_buffer(bits([bool(v) if v is not None else False for v in values]))]
        elif pa.types.is_string(arrow_type):
            encoded = [str(v).encode() if v is not None else b"" for v in values]
            offsets = np.cumsum([0] + [len(e) for e in encoded], dtype=np.int64)
            if offsets[-1] >= 2**31:
                raise ValueError(f"arrow_column: {offsets[-1]} bytes of text is more than one string column holds")
            body = [pa.py_buffer(offsets.astype(np.int32).tobytes()), pa.py_buffer(b"".join(encoded))]
        else:
            raise TypeError(f"arrow_column: no {arrow_type} columns (float64, int64, bool and string only)")
    nulls = int(len(values) - valid.sum())
    array = pa.Array.from_buffers(arrow_type, len(values), [pa.py_buffer(bits(valid)) if nulls else None] + body,
                                  null_count=nulls)
    array.validate(full=True)
    return array


# The SHA-256 record beside each result file: its schema, then {file name: SHA-256}.
DIGEST_SCHEMA = "uwbench.sweep-rows-sha256/1"


def digest_path(result: Path) -> Path:
    """The SHA-256 record of a result file: ``results/.KEY.sha256.json`` (its leading '.' hides it
    from the dataset reader, as the temp files of the atomic writes)."""
    return result.with_name(f".{result.stem}.sha256.json")


def write_rows(rows: list[dict], path: Path, dtypes: dict[str, str]) -> None:
    """A task's records as one Parquet file of the sweep's schema (atomically), its SHA-256 recorded
    beside it. NaN floats are stored as nulls, as pandas' own writer stores them (read back, both are NaN)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from uwbench.core.files import atomic_write_bytes, atomic_write_json, sha256_bytes

    schema = _arrow_schema(dtypes)
    table = pa.Table.from_arrays([arrow_column([r.get(f.name) for r in rows], f.type) for f in schema], schema=schema)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    data = buf.getvalue()
    # The digest first: a result file under its real name always has its digest beside it, so a kill
    # between the two writes leaves a digest without its file (the task runs again), never a finished
    # task whose file counts as unfinished.
    atomic_write_json(digest_path(path), {"schema": DIGEST_SCHEMA, "files": {path.name: sha256_bytes(data)}})
    # Temp names start with '.', which the dataset reader skips: a half-written task is never read.
    atomic_write_bytes(path, data)


def unfinished_reason(result: Path) -> str | None:
    """None when ``result`` is a finished task's file (its SHA-256 is the one recorded when uwbench
    wrote it); else why it is not."""
    from uwbench.core.cache import verify_digests
    from uwbench.core.errors import DataError
    from uwbench.core.files import read_json

    record_path = digest_path(result)
    if not record_path.is_file():
        return "no SHA-256 was recorded for it"
    try:
        record = read_json(record_path)
        files = record["files"]
        if record.get("schema") != DIGEST_SCHEMA or not isinstance(files, dict) or set(files) != {result.name}:
            raise ValueError("not this file's record")
    except (OSError, ValueError, KeyError, TypeError, AttributeError, DataError):
        return f"its SHA-256 record {record_path.name} is damaged"
    why = verify_digests(result.parent, files)
    return None if why is None else f"{why} since it was written"


def result_keys(results: Path) -> set[str]:
    """The keys of every result file in ``results``, finished or not."""
    return {p.stem for p in results.glob("*.parquet")}


def finished_keys(results: Path) -> set[str]:
    """Keys whose result file is finished (:func:`unfinished_reason`). The other files are left as
    they are: uwbench may not have written them; a task's own is replaced when the task runs again."""
    return {p.stem for p in results.glob("*.parquet") if unfinished_reason(p) is None}


def set_aside(results: Path, keys: set[str], out: Path, stale: str, finished: set[str] | None = None) -> None:
    """Take the result files of ``keys`` (not tasks of this sweep) out of ``results``, with their SHA-256
    records: moved to ``out/stale/TIME/``, or with ``stale="delete"`` deleted where they are ``finished``
    (files uwbench wrote, as their digest shows; any other is moved, never deleted)."""
    if not keys:
        return
    if stale == "delete":
        finished = finished_keys(results) if finished is None else finished
        for k in keys & finished:
            (results / f"{k}.parquet").unlink(missing_ok=True)
            digest_path(results / f"{k}.parquet").unlink(missing_ok=True)
        keys = keys - finished
        if not keys:
            return
    dest = out / "stale" / time.strftime("%Y%m%d-%H%M%S")
    dest.mkdir(parents=True, exist_ok=True)
    for k in keys:
        shutil.move(str(results / f"{k}.parquet"), dest / f"{k}.parquet")
        record = digest_path(results / f"{k}.parquet")
        if record.is_file():
            shutil.move(str(record), dest / record.name)
    log.warning("%s: %d result file(s) were not tasks of this sweep (the sweep, the methods' code or the library "
                "versions changed); moved to %s", results, len(keys), dest)


def read_results(out: str | Path) -> pd.DataFrame:
    """DIR/results' result files as one DataFrame (what ``pandas.read_parquet(DIR / "results")`` gives
    while the folder holds only them): any other file a user put there (notes, a CSV) is not read."""
    import pandas as pd

    results = Path(out) / "results"
    files = sorted(str(p) for p in results.glob("*.parquet"))
    return pd.read_parquet(files if files else results)
