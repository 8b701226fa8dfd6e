"""Content-hash caches: keys from what a result depends on, entries that verify themselves.

Every cache of uwbench (captures, observations, calibrations, sampled views, sweep rows) is keyed by
:func:`content_key` of its inputs and the :func:`code_fingerprint` of the code that computes it, and
stores its result with a SHA-256 of the payload, so that an entry edited or damaged on disk is
recomputed instead of trusted. :class:`JsonRecordCache` is that for results that are JSON;
:func:`file_digests` / :func:`verify_digests` for results that are files (images, Parquet).
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
from pathlib import Path

from .files import atomic_write_bytes, read_json, sha256_bytes, sha256_file

log = logging.getLogger("uwbench.cache")


def content_key(obj, length: int = 64) -> str:
    """SHA-256 (hex, the first ``length`` digits) of ``obj`` as canonical JSON (sorted keys, compact;
    objects JSON has no type for are written with str())."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return sha256_bytes(blob.encode())[:length]


def code_fingerprint(paths) -> str:
    """SHA-256 of the code in these Python files, blind to comments and docstrings.

    Cache keys use it instead of a revision number bumped by hand: any change to what the code
    does invalidates the cache, while editing a comment or a docstring does not.
    """
    h = hashlib.sha256()
    for p in sorted(Path(x) for x in paths):
        tree = ast.parse(p.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                    and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
        h.update(p.name.encode() + b"\0" + ast.dump(tree).encode() + b"\0")
    return h.hexdigest()


def package_sources(package_dir: str | Path, exclude: tuple[str, ...] = ()) -> list[Path]:
    """Every .py file under ``package_dir``, subfolders included (a flat glob would miss a module
    moved into one), less the files named in ``exclude`` (paths relative to ``package_dir``)."""
    root = Path(package_dir)
    return sorted(p for p in root.rglob("*.py") if p.relative_to(root).as_posix() not in exclude)


class JsonRecordCache:
    """A folder of JSON results, one file per key: ``{schema, key, sha256, payload}``.

    :meth:`get` returns the payload only when the file is whole, its schema and key are the ones asked
    for and the payload's checksum matches; otherwise None, so the caller computes it again (a damaged
    entry costs time, never a wrong result). :meth:`put` writes atomically; a cache that cannot be
    written is logged and skipped.
    """

    def __init__(self, folder: str | Path, schema: str, prefix: str = ""):
        self.folder = Path(folder)
        self.schema = schema
        self.prefix = prefix

    def path(self, key: str) -> Path:
        return self.folder / f"{self.prefix}{key}.json"

    @staticmethod
    def _payload_bytes(payload) -> bytes:
        return json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()

    def get(self, key: str):
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            record = read_json(path)
            payload = record["payload"]
            if (record.get("schema") != self.schema or record.get("key") != key
                    or record.get("sha256") != sha256_bytes(self._payload_bytes(payload))):
                raise ValueError("its schema, key or checksum does not match")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.info("%s: not a valid cache entry (%s); computing it again", path, exc)
            return None
        return payload

    def put(self, key: str, payload) -> Path:
        path = self.path(key)
        record = {"schema": self.schema, "key": key, "sha256": sha256_bytes(self._payload_bytes(payload)), "payload": payload}
        try:
            atomic_write_bytes(path, json.dumps(record, separators=(",", ":")).encode())
        except OSError as exc:
            log.warning("%s; the result is not cached", exc)
        return path


def file_digests(folder: str | Path, names) -> dict[str, str]:
    """{relative name: SHA-256} of these files of ``folder``."""
    folder = Path(folder)
    return {name: sha256_file(folder / name) for name in names}


def verify_digests(folder: str | Path, digests: dict[str, str]) -> str | None:
    """None when every file of ``digests`` exists under ``folder`` with its SHA-256; else the first
    that does not, as a reason ("NAME is missing" / "NAME changed")."""
    folder = Path(folder)
    for name, digest in digests.items():
        p = folder / name
        if not p.is_file():
            return f"{name} is missing"
        if sha256_file(p) != digest:
            return f"{name} changed"
    return None
