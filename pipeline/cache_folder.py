"""Which entries of an output folder are a cache's own, and removing only those.

A folder is a cache only when its build.json is this project's build record (`validate.is_build_record`).
Inside it, an entry is the cache's own when it is what a build writes there, checked by content, not by name
alone: the manifest (its schema marker), the tables (their columns), text.zarr (a Zarr group holding only the
text embeddings), shards/NNNNN.zarr (a shard's commit record: `complete`, frames, episodes, files) and the
temporary names of those (`.NAME.tmp-PID`, real files or folders). A user's file that shares a name is never
removed: a rebuild refuses before removing anything. Symbolic links at the cache's names are refused too
(removing or writing through one reaches outside the folder)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from cache_schemas import v1
from cache_schemas.validate import is_build_record
from common.errors import UserError
from common.files import UnsafePathError, is_temporary_name

TABLES = {v1.EPISODES: v1.EPISODE_COLUMNS, v1.WINDOWS: v1.WINDOW_COLUMNS, v1.TASKS: v1.TASK_COLUMNS}
FILES = (v1.MANIFEST, v1.BUILD_CONFIG, *TABLES)
ENTRIES = (*FILES, v1.TEXT, v1.SHARDS)  # every name a build writes in the folder
SHARD_NAME = re.compile(r"\d{5,}\.zarr")  # v1.shard_name
SHARD_TEMPORARY = re.compile(r"\.\d{5,}\.zarr\.tmp-\d+")  # a shard being written (shard_writer)


class NotACacheError(UserError, RuntimeError):
    """A folder, or an entry in it, that a build would replace but that is not a cache's own."""


def refuse_link(path: Path) -> None:
    """Refuse, in one line, a symbolic link where the cache has an entry of its own."""
    if path.is_symlink():
        raise UnsafePathError(f"{path} is a symbolic link; a cache's entries are its own files and folders: "
                              f"refusing to write or remove through it (choose another --out)")


def refuse_links(out: Path) -> None:
    """`refuse_link` for every name the cache writes in `out`."""
    for name in ENTRIES:
        refuse_link(out / name)


def read_build_record(out: Path) -> dict | None:
    """The build record in `out`, None where there is none; a build.json that is not one is refused."""
    path = out / v1.BUILD_CONFIG
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as e:
        raise NotACacheError(f"{path}: not readable as JSON ({e}); refusing to treat {out} as a cache (nothing "
                             f"removed): build into another --out") from None
    if not is_build_record(data):
        raise NotACacheError(f"{path}: not a WorldDiT build record (schema marker {v1.BUILD_SCHEMA!r} or the keys "
                             f"{sorted(v1.BUILD_KEYS)}); {out} is no cache: refusing to write into it or to remove "
                             f"anything there: choose an empty or new --out")
    return data


def _zarr_attrs(path: Path) -> dict | None:
    """The attributes of the Zarr group at `path` (a real folder), None where it is none."""
    try:
        meta = json.loads((path / "zarr.json").read_bytes())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if path.is_symlink() or not isinstance(meta, dict) or meta.get("node_type") != "group":
        return None
    attrs = meta.get("attributes", {})
    return attrs if isinstance(attrs, dict) else None


def is_own_shard(path: Path) -> bool:
    """A complete shard as `shard_writer` commits it: a real folder whose group attributes are its record."""
    attrs = _zarr_attrs(path)
    return (attrs is not None and attrs.get("complete") is True and isinstance(attrs.get("num_frames"), int)
            and isinstance(attrs.get("episodes"), list) and isinstance(attrs.get("files"), dict))


def is_own_text(path: Path) -> bool:
    """text.zarr as the build writes it: a real folder, a Zarr group holding the text embeddings alone."""
    return _zarr_attrs(path) is not None and {p.name for p in path.iterdir()} <= {"zarr.json", v1.TEXT_ARRAY.name}


def _is_own_file(path: Path) -> bool:
    if path.is_symlink() or not path.is_file():
        return False
    if path.name in TABLES:
        import pyarrow.parquet as pq

        try:
            return set(TABLES[path.name]) <= set(pq.read_schema(path).names)
        except Exception:  # pyarrow's errors for a file that is no parquet: not the cache's either
            return False
    try:
        data = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError):
        return False
    return is_build_record(data) if path.name == v1.BUILD_CONFIG else (
        isinstance(data, dict) and data.get("schema") == v1.SCHEMA_NAME)


def _temporaries(folder: Path, names, directories: bool) -> list[Path]:
    """Real files (or folders) at the temporary names of `names` in `folder`: left by a killed build."""
    return [p for p in folder.iterdir() if any(is_temporary_name(p.name, n) for n in names)
            and not p.is_symlink() and (p.is_dir() if directories else p.is_file())]


def own_entries(out: Path) -> list[Path]:
    """Every entry of the cache in `out` that a rebuild removes; a name of the cache's held by something else
    (a user's file, a link, a damaged shard) is refused, before anything is removed."""
    refuse_links(out)
    found, foreign = [], []
    for name in FILES:
        if (out / name).exists():
            (found if _is_own_file(out / name) else foreign).append(out / name)
    if (out / v1.TEXT).exists():
        (found if is_own_text(out / v1.TEXT) else foreign).append(out / v1.TEXT)
    found += _temporaries(out, FILES, directories=False) + _temporaries(out, (v1.TEXT,), directories=True)
    shards = out / v1.SHARDS
    if shards.exists() and not shards.is_dir():
        foreign.append(shards)
    elif shards.is_dir():
        for p in sorted(shards.iterdir()):
            if SHARD_NAME.fullmatch(p.name):
                refuse_link(p)
                (found if is_own_shard(p) else foreign).append(p)
            elif SHARD_TEMPORARY.fullmatch(p.name) and p.is_dir() and not p.is_symlink():
                found.append(p)
    if foreign:
        raise NotACacheError(f"{foreign[0]}: not an entry this cache wrote (a user's file, a link or a damaged "
                             f"shard at one of its names); refusing to remove anything in {out}: move it away, "
                             f"or build into another --out")
    return found


def remove_cache(out: Path) -> None:
    """Remove the cache's own entries in `out` (`own_entries`), and shards/ once nothing else is in it."""
    for entry in own_entries(out):
        shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    shards = out / v1.SHARDS
    if shards.is_dir() and not any(shards.iterdir()):
        shards.rmdir()
