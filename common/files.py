"""Files that are either complete or absent, and their checksums.

A temporary name (`.NAME.tmp-PID`, beside the real one) is created exclusively, never followed: a folder may be
shared, and a link planted at that name would otherwise make the writer overwrite a file anywhere the user can
write. An entry already there is refused, not removed: it is not this process's to delete."""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import stat
from pathlib import Path
from typing import Callable

from common.errors import ConfigError, UserError

JSON_MAX_BYTES = 64 << 20  # a record or result file; larger is no file of this project's or LeRobot's results
_EXCLUSIVE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW


class UnsafePathError(UserError, FileExistsError):
    """A name a write would create or replace is taken by a link or by something else than the writer's own."""


def temporary_name(path: Path) -> Path:
    """A hidden name beside `path`, unique to this process, for writing `path` before renaming it into place."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def is_temporary_name(name: str, of: str) -> bool:
    """Whether `name` is a `temporary_name` of a file named `of` (of any process)."""
    prefix = f".{of}.tmp-"
    return name.startswith(prefix) and name[len(prefix):].isdigit()


def _taken(tmp: Path) -> UnsafePathError:
    what = "a symbolic link" if tmp.is_symlink() else "an entry of another run"
    return UnsafePathError(f"{tmp}: the temporary name is taken ({what}); refusing to write through it or to "
                           f"remove it: remove it yourself if it is yours, then run again")


def create_exclusive(path: Path) -> int:
    """Create `path` as a new empty file, failing if any entry (a link included) is there; -> its permission bits."""
    try:
        fd = os.open(path, _EXCLUSIVE, 0o666)  # the umask then applies, as to any new file
    except FileExistsError:
        raise _taken(path) from None
    try:
        return stat.S_IMODE(os.fstat(fd).st_mode)
    finally:
        os.close(fd)


def make_exclusive_dir(path: Path) -> None:
    """Create `path` as a new directory, failing if any entry (a link included) is there."""
    try:
        os.mkdir(path)
    except FileExistsError:
        raise _taken(path) from None


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """`write(tmp)` to a temporary name created exclusively in `path`'s folder, then rename it to `path`: a crash
    never leaves a half-written file under the real name (the temporary file is removed on failure). The file
    keeps the mode the umask gives a new one, also where `write` replaced it (safetensors' writer leaves 0600,
    which would hide a shared run's weights from the user's group)."""
    path = Path(path)
    tmp = temporary_name(path)
    mode = create_exclusive(tmp)
    try:
        write(tmp)
        _set_mode(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _set_mode(path: Path, mode: int) -> None:
    """Give the regular file a writer left at `path` these permission bits, through its own descriptor: no link
    followed, no FIFO waited on, no other file's mode changed through a second name (a hard link)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as e:
        if e.errno != errno.ELOOP:
            raise
        raise UnsafePathError(f"{path}: a symbolic link where a file was just written; refusing to follow it") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise UnsafePathError(f"{path}: not the file just written (not a regular file, or a second name of "
                                  f"another); refusing to change its mode")
        os.fchmod(fd, mode)
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "r+", encoding="utf-8") as f:  # the file just created: no truncating open by name
            f.write(text)

    atomic_write(path, write)


class NonFiniteError(UserError, ValueError):
    """A record that would hold NaN or an infinity: no JSON reader but Python's accepts those."""


def _non_finite_key(data, where: str = "") -> str | None:
    """The dotted key of the first NaN or infinity in `data`, None where there is none."""
    if isinstance(data, float) and not math.isfinite(data):
        return where or "the value"
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, (list, tuple)) else ()
    for k, v in items:
        found = _non_finite_key(v, f"{where}.{k}" if where else str(k))
        if found:
            return found
    return None


def atomic_write_json(path: Path, data, indent: int = 2, sort_keys: bool = False, finite: bool = False) -> None:
    """`data` as indented JSON, atomically, its folder made if missing. `finite`: refuse NaN and infinities
    (records other programs read: they would reject the file) in one line naming the key."""
    path = Path(path)
    key = _non_finite_key(data) if finite else None
    if key is not None:
        raise NonFiniteError(f"{path}: {key} is not a finite number; refusing to write it")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(data, indent=indent, sort_keys=sort_keys) + "\n")


def sha256_file(path: Path) -> str:
    """'sha256:<hex>' of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):  # hashlib.file_digest needs Python 3.11
            digest.update(block)
    return "sha256:" + digest.hexdigest()


def read_json_object(path: Path, error: type[Exception] = ConfigError, max_bytes: int = JSON_MAX_BYTES) -> dict:
    """A JSON object from a file a user handed over, its size checked before it is read; anything else is refused
    with `error` in one line naming the file."""
    try:
        size = Path(path).stat().st_size
    except OSError as e:
        raise error(f"{path}: not readable ({e.strerror})") from None
    if size > max_bytes:
        raise error(f"{path}: {size} bytes, more than the {max_bytes} a JSON record may have")
    try:
        data = json.loads(Path(path).read_bytes())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise error(f"{path}: not readable as JSON ({e})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: a JSON {type(data).__name__}, expected an object")
    return data
