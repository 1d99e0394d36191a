"""`worlddit inspect`: a cache's summary and a deep validation of every shard."""

from __future__ import annotations

import os
from pathlib import Path

from cache_schemas.reader import Cache
from cache_schemas.validate import CacheError
from common.progress import progress


def _bytes(root: Path) -> int:
    return sum(Path(r, f).stat().st_size for r, _, fs in os.walk(root) for f in fs)


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}"
        n /= 1024


def _bytes_per_frame(cache: Cache) -> dict[str, float]:
    """Frame array -> its bytes on disk (data files and shard indexes, over every shard) per frame."""
    frames = max(1, cache.manifest["counts"]["frames"])
    return {name: sum(_bytes(cache.shard_dir(s) / name) for s in cache.shard_frames()) / frames
            for name in cache.specs}


def inspect_cache(root: Path) -> bool:
    """Print the summary; validate every chunk (crc32c) of every shard. True when the cache is valid."""
    try:
        cache = Cache(root)
    except CacheError as e:
        print(f"INVALID: {e}")
        return False
    m, c = cache.manifest, cache.manifest["counts"]
    size = _bytes(Path(root))
    img, txt = m["encoders"]["image"], m["encoders"]["text"]
    rows = [
        ("cache", f"{root} (schema v{m['schema_version']}, suite {m['suite']})"),
        ("episodes", f"{c['episodes']} ({c['train_episodes']} train, {c['val_episodes']} val)"),
        ("frames", str(c["frames"])),
        ("windows", f"{c['windows']} ({c['train_windows']} train, {c['val_windows']} val), "
                    f"C={m['windows']['context_steps']} H={m['windows']['horizon']}"),
        ("tasks", str(c["tasks"])),
        ("shards", str(c["shards"])),
        ("image encoder", f"{img['name']} [{img['source']}] D={img['token_dim']} {img['checksum'][:23]}"),
        ("text encoder", f"{txt['name']} [{txt['source']}] E={txt['dim']} {txt['checksum'][:23]}"),
        ("on disk", f"{_human(size)} ({_human(size / max(1, c['frames']))} per frame)"),
        ("image tokens", f"{cache.token_dtype}"),
    ]

    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    per_array = _bytes_per_frame(cache)
    print("bytes per frame on disk:")
    for name, n in per_array.items():
        spec = cache.specs[name]
        print(f"  {name:<28} {n:>10,.0f}  {spec.dtype}{', ' + spec.codec if spec.codec else ''}")
    print(f"  {'total (frame arrays)':<28} {sum(per_array.values()):>10,.0f}")
    problems = cache.check_shards(deep=True, progress=lambda xs: progress(xs, desc="validating", unit="shard"))
    for p in problems:
        print(f"INVALID: {p}")
    print("valid: every shard complete, every chunk's crc32c verified" if not problems
          else f"{len(problems)} problem(s); the same `worlddit cache` command with --repair rebuilds the damaged "
               f"shards")
    return not problems
