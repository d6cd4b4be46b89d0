"""Files named by users: output paths checked writable before any long work (so no result is lost at the end),
and JSON inputs read with errors that name the file."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any


class OutputPathError(ValueError):
    """An output file or folder cannot be created or written."""


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        p = p.parent
    return p


def _probe_dir(d: Path, what: str, target: Path) -> None:
    if not d.is_dir():
        raise OutputPathError(f"{what} {target}: {d} is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=d, prefix=".rtidp-write-test-"):
            pass
    except OSError as e:
        raise OutputPathError(f"{what} {target}: cannot write in {d}: {e.strerror or e}") from None


def check_writable_file(path: str | Path, what: str = "output file") -> None:
    """`path` can be (over)written as a file: it is not a folder and its nearest existing folder is writable."""
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{what} {p} is a directory")
    _probe_dir(_nearest_existing(p.parent), what, p)


def check_writable_dir(path: str | Path, what: str = "output folder") -> None:
    """`path` is, or can be created as, a writable folder."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{what} {p} exists and is not a directory")
    _probe_dir(_nearest_existing(p), what, p)


def read_json(path: str | Path, error: type[Exception], what: str) -> Any:
    """The parsed JSON of `path`, or `error` naming the file (`what` says which kind of file it should be)."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{what} not found: {p}")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{p}: not valid JSON: {e}") from None
