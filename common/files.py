"""Files that are either complete or absent, and their checksums."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable


def temporary_name(path: Path) -> Path:
    """A hidden name beside `path`, unique to this process, for writing `path` before renaming it into place."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """`write(tmp)` to a temporary name, then rename it to `path`: a crash never leaves a half-written file
    under the real name (a leftover temporary one is removed on failure)."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write_json(path: Path, data) -> None:
    """`data` as indented JSON, atomically, its folder made if missing."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(path), json.dumps(data, indent=2) + "\n")


def sha256_file(path: Path) -> str:
    """'sha256:<hex>' of a file's bytes."""
    with open(path, "rb") as f:
        return "sha256:" + hashlib.file_digest(f, "sha256").hexdigest()
