"""A record of evaluations already run, so a long search interrupted mid-way resumes instead of starting over."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def file_digest(path: str | Path) -> str:
    """Short sha256 of a file: cached results follow a checkpoint's contents, not its name.

    A folder (a LeRobot policy) is digested over its files' relative paths and contents."""
    p = Path(path)
    if not p.is_dir():
        return hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    h = hashlib.sha256()
    for f in sorted(x for x in p.rglob("*") if x.is_file()):
        h.update(f.relative_to(p).as_posix().encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


def eval_key(checkpoint: str | Path, *parts: Any) -> str:
    """Cache key of one evaluation: the checkpoint's digest plus JSON-serialisable settings (sampler, seeds, ...)."""
    return json.dumps([file_digest(checkpoint), *parts], sort_keys=True)


class EvalCache:
    """Append-only JSON-lines store of {key, result}; `path=None` keeps it in memory only."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path is not None else None
        self.entries: dict[str, dict[str, Any]] = {}
        if self.path is not None and self.path.is_file():
            for line in self.path.read_text().splitlines():
                if not line.strip():
                    continue
                try:
                    entry = json.loads(line)
                    self.entries[entry["key"]] = entry["result"]
                except (json.JSONDecodeError, KeyError, TypeError):
                    # a line cut short by an interrupted write: skip it, that evaluation just runs again
                    continue

    def get(self, key: str) -> dict[str, Any] | None:
        return self.entries.get(key)

    def put(self, key: str, result: dict[str, Any]) -> None:
        self.entries[key] = result
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a+b") as f:  # appends always go to the end, whatever is read first
                torn = False
                if f.seek(0, 2) > 0:
                    f.seek(-1, 2)
                    torn = f.read(1) != b"\n"  # the last line was cut short
                f.write((b"\n" if torn else b"") + json.dumps({"key": key, "result": result}).encode() + b"\n")
