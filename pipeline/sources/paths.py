"""Paths a dataset's metadata names (LeRobot's `data_path` / `video_path` templates, camera keys), filled and
confined to the dataset root.

The rule (docs/SECURITY.md): a path is checked as named, before any link is followed. It must be relative, free
of `..`, and so lexically inside the root; a symlink inside the root that points elsewhere is followed, because
hub snapshots are folders of symlinks into a blob store."""

from __future__ import annotations

import re
import string
from pathlib import Path, PurePosixPath

from pipeline.sources.checks import refuse

MAX_WIDTH = 20  # the widest integer field a template may ask for ({episode_index:06d} is 6)
MAX_NAME_BYTES = 255  # one path component, as most file systems allow
_INTEGER_SPEC = re.compile(r"^0?(\d{1,2})?d?$")


def fill(template: str, fields: dict[str, int | str], where: str) -> str:
    """`template` with its `{name}` / `{name:0Nd}` fields replaced: only the names in `fields`, integers with a
    width of at most MAX_WIDTH, strings as they are; no attribute or index lookups, conversions or other specs."""
    out = []
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as e:  # unbalanced braces
        raise refuse(where, f"template {template!r}: {e}") from e
    for literal, name, spec, conversion in parsed:
        out.append(literal)
        if name is None:
            continue
        if name not in fields or conversion is not None:
            raise refuse(where, f"template {template!r}: field {{{name}{'!' + conversion if conversion else ''}}}; "
                                f"known fields are {', '.join(sorted(fields))}")
        value = fields[name]
        match = _INTEGER_SPEC.match(spec or "")
        if isinstance(value, str) and spec:
            raise refuse(where, f"template {template!r}: {{{name}:{spec}}}, a text field takes no format spec")
        if isinstance(value, int) and (match is None or int(match.group(1) or 0) > MAX_WIDTH):
            raise refuse(where, f"template {template!r}: {{{name}:{spec}}}, expected an integer spec like 03d "
                                f"of width at most {MAX_WIDTH}")
        out.append(value if isinstance(value, str) else format(value, spec or "d"))
    return "".join(out)


def inside(root: Path, relative: str, where: str) -> Path:
    """`root / relative`, refused unless `relative` is a relative path without `..` (checked as named)."""
    path = PurePosixPath(relative)
    if not relative or "\0" in relative or "\\" in relative or path.is_absolute() or ".." in path.parts:
        raise refuse(where, f"path {relative!r} leaves the dataset root {root} (absolute, or with '..'); paths a "
                            f"dataset names must stay inside it")
    if any(len(part.encode()) > MAX_NAME_BYTES for part in path.parts):
        raise refuse(where, f"path {relative[:80]!r}...: a name longer than {MAX_NAME_BYTES} bytes")
    return Path(root) / path
