"""A direct reader for the frame arrays version 1 writes: frames [a, b) with one `preadv` per Zarr shard file
touched, instead of Zarr's per-chunk machinery (measured here: ~2 ms per call plus ~0.5 ms per frame, several
times the raw read of a ViT-B token frame).

Each frame's crc32c is verified the first time a reader reads it, not at every read: a complete cache never
changes, and training reads each frame about C times per epoch for many epochs. Checking every read cost the
training loader 3.4x its rate here (crc32c runs at about the speed of the read itself); checking once costs
the first epoch only. `worlddit inspect` checks every chunk at any time.

It reads exactly the layout `v1.array_layout` declares, as the Zarr v3 sharding spec defines it: inner chunks of
one frame encoded `bytes` (little endian) + `crc32c`, the index (offset, length as uint64 per chunk) `bytes` +
`crc32c` at the end of each shard file. `open_frame_array` checks an array's metadata against that layout and
returns None for anything else, so the caller falls back to Zarr."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import crc32c
import numpy as np

from cache_schemas.validate import CacheError

_CHUNK_CODECS = [{"name": "bytes", "configuration": {"endian": "little"}}, {"name": "crc32c"}]
_MISSING = np.uint64(2**64 - 1)  # the sharding spec's offset/length of an absent chunk


def _crc_ok(data, stored: int) -> bool:
    # the `crc32c` package, not zarr's google-crc32c: it releases the GIL, so loader threads check in parallel
    return crc32c.crc32c(data) == stored


class FrameArray:
    """`array[a:b]` over the frame axis of one v1 frame array (read-only, one process: see `open_frame_array`)."""

    def __init__(self, path: Path, meta: dict):
        self.path = path
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        self.frames_per_file = meta["chunk_grid"]["configuration"]["chunk_shape"][0]
        self.frame_shape = self.shape[1:]
        self.frame_bytes = int(np.prod(self.frame_shape)) * self.dtype.itemsize
        self._files: dict[int, tuple[int, int | None, np.ndarray]] = {}  # file -> (fd, base offset, index)
        self._lock = threading.Lock()  # reads (pread) are thread-safe; opening a file once needs the lock
        self._verified = np.zeros(self.shape[0], bool)  # frames whose crc32c this reader has checked

    def __del__(self):
        for fd, _, _ in getattr(self, "_files", {}).values():
            os.close(fd)

    def _file(self, n: int) -> tuple[int, int | None, np.ndarray]:
        """(fd, base, index) of shard file n; base is the offset of its frame 0 when all its frames are
        present, of the right size and back to back (as v1 writes them), else None."""
        with self._lock:
            if n not in self._files:
                self._files[n] = self._open(n)
            return self._files[n]

    def _open(self, n: int) -> tuple[int, int | None, np.ndarray]:
        path = self.path / "c" / "/".join([str(n)] + ["0"] * len(self.frame_shape))
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            raise CacheError(f"{path}: data file missing (would read back as zeros)") from None
        frames = self.frames_per_file  # the index spans the whole shard shape, even for the last, partial file
        size = frames * 16 + 4
        raw = os.pread(fd, size, os.fstat(fd).st_size - size)
        if len(raw) != size or not _crc_ok(memoryview(raw)[:-4], int.from_bytes(raw[-4:], "little")):
            os.close(fd)
            raise CacheError(f"{path}: shard index damaged (crc32c mismatch)")
        index = np.frombuffer(raw[:-4], "<u8").reshape(frames, 2)
        present = index[:min(frames, self.shape[0] - n * frames)]  # the last file's tail holds no frames
        regular = ((present[:, 0] != _MISSING).all() and (present[:, 1] == self.frame_bytes + 4).all()
                   and (np.diff(present[:, 0].astype(np.int64)) == self.frame_bytes + 4).all())
        return fd, int(present[0, 0]) if regular and len(present) else None, index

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
            fd, base, index = self._file(n)
            rows = range(f - start, f - start + count)
            if base is not None:  # one call, offsets by arithmetic
                self._preadv(fd, [b for i in rows for b in (flat[i], crc_bytes[i])], base + first * step)
            else:
                offsets, lengths = index[first:first + count, 0], index[first:first + count, 1]
                if (offsets == _MISSING).any() or (lengths != step).any():
                    raise CacheError(f"{self.path}: frames {f}..{f + count - 1} missing or of the wrong size")
                for i, offset in zip(rows, offsets.tolist()):
                    self._preadv(fd, [flat[i], crc_bytes[i]], offset)
            f += count
        for i in np.flatnonzero(~self._verified[start:stop]).tolist():
            if not _crc_ok(flat[i], int(crcs[i])):
                raise CacheError(f"{self.path}: frame {start + i}: crc32c mismatch (corrupt data)")
            self._verified[start + i] = True  # threads may race here: at worst a frame is checked twice
        return out

    def _preadv(self, fd: int, buffers: list, offset: int) -> None:
        want = sum(len(b) for b in buffers)
        if os.preadv(fd, buffers, offset) != want:
            raise CacheError(f"{self.path}: short read at byte {offset} (truncated data file)")


def open_frame_array(path: Path) -> FrameArray | None:
    """A FrameArray when `path` holds exactly the v1 sharded layout, else None (read it with Zarr)."""
    try:
        meta = json.loads((Path(path) / "zarr.json").read_text())
        (codec,) = meta["codecs"]
        cfg = codec["configuration"]
        ok = (codec["name"] == "sharding_indexed" and cfg["chunk_shape"][0] == 1
              and list(cfg["chunk_shape"][1:]) == meta["shape"][1:] and cfg["codecs"] == _CHUNK_CODECS
              and cfg["index_codecs"] == _CHUNK_CODECS and cfg.get("index_location", "end") == "end"
              and meta["chunk_key_encoding"] == {"name": "default", "configuration": {"separator": "/"}}
              and meta["chunk_grid"]["configuration"]["chunk_shape"][1:] == meta["shape"][1:]
              and 2 * meta["chunk_grid"]["configuration"]["chunk_shape"][0] <= os.sysconf("SC_IOV_MAX"))
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return FrameArray(Path(path), meta) if ok else None
