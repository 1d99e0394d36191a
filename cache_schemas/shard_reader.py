"""A direct reader for the frame arrays the cache writes: frames [a, b) with one `preadv` per Zarr shard file
touched, instead of Zarr's per-chunk machinery, whose per-call and per-chunk costs exceed the raw read of a
ViT-B token frame (bench/train_throughput.py compares both).

Each frame's crc32c is verified the first time a reader reads it, not at every read: a complete cache never
changes, and training reads each frame about C times per epoch for many epochs, while crc32c runs at about
the speed of the read itself: checking once costs the first epoch only. `worlddit inspect` checks every chunk
at any time.

At most half the open-file soft limit (up to 1024) of data files are open at once per process (`OpenFiles`,
least recently used closed first): a libero_90 cache has about 16k of them (90 shards x 26 files x 7 arrays),
beyond a common `ulimit -n` of 1024.

It reads exactly the layouts `v2.array_layout` declares, as the Zarr v3 sharding spec defines them: inner chunks of
one frame encoded `bytes` (little endian), optionally `zstd`, then `crc32c`; the index (offset, length as uint64
per chunk) `bytes` + `crc32c` at the end of each shard file. Raw chunks are read by the kernel straight into the
caller's array; zstd chunks are read, checked and decompressed into it. `open_frame_array` checks an array's
metadata against those layouts and returns None for anything else, so the caller falls back to Zarr."""

from __future__ import annotations

import itertools
import json
import os
import resource
import threading
from collections import OrderedDict
from pathlib import Path

import crc32c
import numpy as np
import zstandard

from cache_schemas.validate import CacheError

_BYTES = ({"name": "bytes", "configuration": {"endian": "little"}}, {"name": "bytes"})  # the latter: 1-byte dtypes
_CRC = {"name": "crc32c"}
_INDEX_CODECS = [_BYTES[0], _CRC]
_MISSING = np.uint64(2**64 - 1)  # the sharding spec's offset/length of an absent chunk
# One zstd decompression context per thread, reused: numcodecs' one-shot call sets a context up for every
# chunk, a cost of the order of decompressing one frame's pixel patches.
_ZSTD = threading.local()


def _crc_ok(data, stored: int) -> bool:
    # the `crc32c` package, not zarr's google-crc32c: it releases the GIL, so loader threads check in parallel
    return crc32c.crc32c(data) == stored


class OpenFiles:
    """This process's descriptors of shard data files, at most `limit` open; the least recently used idle one is
    closed first, one in use by a read never (a closed descriptor's number could be reused by another file).
    Keys are (reader, file): each reader sees the files as they were when it first opened them."""

    def __init__(self, limit: int):
        self.limit = limit
        self._fds: OrderedDict[tuple, int] = OrderedDict()
        self._users: dict[tuple, int] = {}
        self._gone: list = []  # readers garbage-collected since the last call
        self._lock = threading.Lock()
        self._pid = os.getpid()

    def acquire(self, key: tuple, path: str) -> int:
        """The descriptor of `path` under `key` (opened read-only if not open), kept open until `release(key)`."""
        with self._lock:
            if os.getpid() != self._pid:  # forked: the inherited descriptors are the parent's to manage
                for fd in self._fds.values():
                    os.close(fd)
                self._fds, self._users, self._pid = OrderedDict(), {}, os.getpid()
            self._close_gone()
            fd = self._fds.get(key)
            if fd is None:
                fd = self._fds[key] = os.open(path, os.O_RDONLY)
            else:
                self._fds.move_to_end(key)
            self._users[key] = self._users.get(key, 0) + 1
            if len(self._fds) > self.limit:
                self._close_idle()
            return fd

    def release(self, key: tuple) -> None:
        with self._lock:
            if self._users[key] == 1:
                del self._users[key]
                if len(self._fds) > self.limit:
                    self._close_idle()
            else:
                self._users[key] -= 1

    def forget(self, reader) -> None:
        """A reader is gone: its descriptors close at the next call. Called from `__del__`, so it takes no lock
        (a garbage collection can run inside this thread's locked section)."""
        self._gone.append(reader)

    def __len__(self) -> int:
        with self._lock:
            self._close_gone()
            return len(self._fds)

    def _close_gone(self) -> None:
        gone = set()
        while self._gone:
            gone.add(self._gone.pop())
        if gone:
            for key in [k for k in self._fds if k[0] in gone]:
                os.close(self._fds.pop(key))

    def _close_idle(self) -> None:
        """Down to the limit, oldest first, skipping those in use."""
        excess = len(self._fds) - self.limit
        for key in list(itertools.islice((k for k in self._fds if k not in self._users), excess)):
            os.close(self._fds.pop(key))


# half the soft limit on open files (the rest for everything else), at most 1024
OPEN_FILES = OpenFiles(max(16, min(1024, resource.getrlimit(resource.RLIMIT_NOFILE)[0] // 2)))
_readers = itertools.count()


class FrameArray:
    """`array[a:b]` over the frame axis of one frame array (read-only, one process: see `open_frame_array`).
    `compressed`: its chunks are zstd frames (else raw bytes)."""

    def __init__(self, path: Path, meta: dict, compressed: bool = False):
        self.path, self.compressed = path, compressed
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        self.frames_per_file = meta["chunk_grid"]["configuration"]["chunk_shape"][0]
        self.frame_shape = self.shape[1:]
        self.frame_bytes = int(np.prod(self.frame_shape)) * self.dtype.itemsize
        # the longest chunk a frame can be: zstd's worst case (ZSTD_COMPRESSBOUND) or the raw bytes, + crc32c
        self.max_chunk = (_zstd_bound(self.frame_bytes) if compressed else self.frame_bytes) + 4
        # data file -> (base offset, index): base is the offset of its frame 0 when all its frames are present,
        # raw, of the right size and back to back (as raw arrays are written), and then the index is not kept
        self._layouts: dict[int, tuple[int | None, np.ndarray | None]] = {}
        self._lock = threading.Lock()  # reads (pread) are thread-safe; reading a file's index once needs the lock
        self._verified = np.zeros(self.shape[0], bool)  # frames whose crc32c this reader has checked
        self._reader = next(_readers)
        self._inner_key = "/0" * len(self.frame_shape)  # the chunk key of a data file: c/<n>/0/0...

    def __del__(self):
        OPEN_FILES.forget(getattr(self, "_reader", None))

    def _data_file(self, n: int) -> str:
        return f"{self.path}/c/{n}{self._inner_key}"

    def _acquire(self, n: int) -> tuple[int, int | None, np.ndarray | None]:
        """(fd, base, index) of data file n; its descriptor stays open until `OPEN_FILES.release((reader, n))`."""
        try:
            fd = OPEN_FILES.acquire((self._reader, n), self._data_file(n))
        except FileNotFoundError:
            raise CacheError(f"{self._data_file(n)}: data file missing (would read back as zeros)") from None
        if n not in self._layouts:
            try:
                with self._lock:
                    if n not in self._layouts:  # another thread may have read it meanwhile
                        self._layouts[n] = self._layout(n, fd)
            except CacheError:
                OPEN_FILES.release((self._reader, n))
                raise
        return (fd, *self._layouts[n])

    def _layout(self, n: int, fd: int) -> tuple[int | None, np.ndarray | None]:
        frames = self.frames_per_file  # the index spans the whole shard shape, even for the last, partial file
        size = frames * 16 + 4
        raw = os.pread(fd, size, os.fstat(fd).st_size - size)
        if len(raw) != size or not _crc_ok(memoryview(raw)[:-4], int.from_bytes(raw[-4:], "little")):
            raise CacheError(f"{self._data_file(n)}: shard index damaged (crc32c mismatch)")
        index = np.frombuffer(raw[:-4], "<u8").reshape(frames, 2)
        present = index[:min(frames, self.shape[0] - n * frames)]  # the last file's tail holds no frames
        here = present[present[:, 0] != _MISSING]
        end = here[:, 0].astype(np.float64) + here[:, 1]  # float: a forged offset may overflow uint64
        if (here[:, 1] > self.max_chunk).any() or (here[:, 1] < 5).any() or (end > os.fstat(fd).st_size - size).any():
            raise CacheError(f"{self._data_file(n)}: shard index damaged (a chunk longer than a frame's "
                             f"{self.max_chunk} bytes, or past the data)")
        regular = (not self.compressed and (present[:, 0] != _MISSING).all()
                   and (present[:, 1] == self.frame_bytes + 4).all()
                   and (np.diff(present[:, 0].astype(np.int64)) == self.frame_bytes + 4).all())
        return (int(present[0, 0]), None) if regular and len(present) else (None, index)

    def __getitem__(self, key: slice) -> np.ndarray:
        start, stop, step = key.indices(self.shape[0])
        if step != 1:
            raise IndexError("only contiguous frame ranges are read")
        return self.read_into(start, stop, np.empty((max(0, stop - start), *self.frame_shape), self.dtype))

    def read_into(self, start: int, stop: int, out: np.ndarray) -> np.ndarray:
        """Frames [start, stop) into `out`, a C-contiguous (stop - start, *frame_shape) array of this dtype.
        The kernel scatters each chunk straight into its frame of `out` and its crc32c aside (`preadv`), so
        the bytes are copied once, as a plain file read copies them; frames not read before are checked."""
        if out.shape != (stop - start, *self.frame_shape) or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"{self.path}: out is {out.dtype}{out.shape}, frames [{start}, {stop}) need "
                             f"a C-contiguous {self.dtype}{(stop - start, *self.frame_shape)}")
        flat = out.reshape(len(out), self.frame_bytes // self.dtype.itemsize).view(np.uint8)
        crcs = np.empty(len(out), "<u4")
        crc_bytes = crcs.view(np.uint8).reshape(-1, 4)
        step, f = self.frame_bytes + 4, start
        while f < stop:
            n, first = divmod(f, self.frames_per_file)
            count = min(stop - f, self.frames_per_file - first)
            rows = range(f - start, f - start + count)
            fd, base, index = self._acquire(n)
            try:
                if base is not None:  # one call, offsets by arithmetic
                    self._preadv(fd, [b for i in rows for b in (flat[i], crc_bytes[i])], base + first * step)
                else:
                    offsets, lengths = index[first:first + count, 0], index[first:first + count, 1]
                    if (offsets == _MISSING).any() or (not self.compressed and (lengths != step).any()):
                        raise CacheError(f"{self.path}: frames {f}..{f + count - 1} missing or of the wrong size")
                    for i, offset, length in zip(rows, offsets.tolist(), lengths.tolist(), strict=True):
                        if self.compressed:
                            self._decompress(fd, offset, length, flat[i], start + i)
                        else:
                            self._preadv(fd, [flat[i], crc_bytes[i]], offset)
            finally:
                OPEN_FILES.release((self._reader, n))
            f += count
        if self.compressed:  # checked before decompressing
            return out
        for i in np.flatnonzero(~self._verified[start:stop]).tolist():
            if not _crc_ok(flat[i], int(crcs[i])):
                raise CacheError(f"{self.path}: frame {start + i}: crc32c mismatch (corrupt data)")
            self._verified[start + i] = True  # threads may race here: at worst a frame is checked twice
        return out

    def _decompress(self, fd: int, offset: int, length: int, into: np.ndarray, frame: int) -> None:
        """One zstd chunk at `offset` into `into` (a frame's bytes), its crc32c checked on its first read."""
        chunk = memoryview(bytearray(length))
        self._preadv(fd, [chunk], offset)
        if not self._verified[frame]:
            if not _crc_ok(chunk[:-4], int.from_bytes(chunk[-4:], "little")):
                raise CacheError(f"{self.path}: frame {frame}: crc32c mismatch (corrupt data)")
            self._verified[frame] = True
        try:
            reader = _zstd_context().stream_reader(chunk[:-4])
            if reader.readinto(into) != len(into) or reader.read(1):
                raise zstandard.ZstdError(f"not the frame's {len(into)} bytes")
        except zstandard.ZstdError as e:
            raise CacheError(f"{self.path}: frame {frame}: cannot be decompressed ({e})") from None

    def _preadv(self, fd: int, buffers: list, offset: int) -> None:
        want = sum(len(b) for b in buffers)
        if os.preadv(fd, buffers, offset) != want:
            raise CacheError(f"{self.path}: short read at byte {offset} (truncated data file)")


def _zstd_bound(n: int) -> int:
    """zstd's ZSTD_COMPRESSBOUND (the most bytes a compressed frame of n bytes takes), plus room for a frame
    header's optional fields."""
    return n + (n >> 8) + ((128 << 10) - n >> 11 if n < 128 << 10 else 0) + 32


def _zstd_context() -> zstandard.ZstdDecompressor:
    """This thread's decompression context (`_ZSTD`), made on its first use."""
    context = getattr(_ZSTD, "context", None)
    if context is None:
        context = _ZSTD.context = zstandard.ZstdDecompressor()
    return context


def open_frame_array(path: Path) -> FrameArray | None:
    """A FrameArray when `path` holds exactly one of the cache's sharded layouts, else None (read it with Zarr)."""
    try:
        meta = json.loads((Path(path) / "zarr.json").read_text())
        (codec,) = meta["codecs"]
        cfg = codec["configuration"]
        chunk_codecs = cfg["codecs"]
        compressed = len(chunk_codecs) == 3 and chunk_codecs[1]["name"] == "zstd"
        ok = (codec["name"] == "sharding_indexed" and cfg["chunk_shape"][0] == 1
              and list(cfg["chunk_shape"][1:]) == meta["shape"][1:] and chunk_codecs[0] in _BYTES
              and chunk_codecs[-1] == _CRC and len(chunk_codecs) == 2 + compressed
              and cfg["index_codecs"] == _INDEX_CODECS and cfg.get("index_location", "end") == "end"
              and meta["chunk_key_encoding"] == {"name": "default", "configuration": {"separator": "/"}}
              and meta["chunk_grid"]["configuration"]["chunk_shape"][1:] == meta["shape"][1:]
              and 2 * meta["chunk_grid"]["configuration"]["chunk_shape"][0] <= os.sysconf("SC_IOV_MAX"))
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return FrameArray(Path(path), meta, compressed) if ok else None
