"""The one validation layer of stage one's inputs: what a source's arrays and metadata must be before anything is
kept, and the limits that bound what a source may make a build allocate (docs/SECURITY.md). The readers know
their format and hand every value here; every refusal is a SourceFormatError naming the file and the place.

Sizes are checked twice: as declared (shapes, episode records, stored bytes), before anything is read, and as
found, after each array or frame is decoded."""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from pipeline.sources.base import DemoArrays, SourceFormatError

MAX_STEPS = 100_000  # steps of one episode
MAX_FRAME_SIDE = 4096  # height or width of a camera frame, pixels
MAX_EPISODE_BYTES = 2 << 30  # one episode's arrays as kept in memory (both cameras' uint8 frames, float32 vectors)
MAX_EXPANSION = 2048  # bytes a stored byte may decode to (compression, unwritten HDF5 chunks), beyond ...
EXPANSION_FLOOR = 64 << 20  # ... this many bytes, so that small arrays and files never count
MAX_FPS = 10_000.0  # frames per second of a dataset
MAX_SIM_STATE = 100_000  # values of one flattened MuJoCo state (a LIBERO scene's: about a hundred)

VECTOR_DIMS = {"ee_states": 6, "gripper_states": 2, "joint_states": 7, "actions": 7}  # DemoArrays' (T, dim) arrays
FRAME_ARRAYS = ("agentview_rgb", "eye_in_hand_rgb")  # DemoArrays' (T, H, W, 3) uint8 arrays


def refuse(where: str, what: str) -> SourceFormatError:
    return SourceFormatError(f"{where}: {what}")


def integer(value, where: str, low: int = 0, high: int | None = None) -> int:
    """An integer in [low, high] (bools, floats and strings are not integers here)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise refuse(where, f"{value!r} is not an integer")
    value = int(value)
    if value < low or (high is not None and value > high):
        raise refuse(where, f"{value} is outside [{low}, {'inf' if high is None else high}]")
    return value


def steps(value, where: str) -> int:
    """An episode's number of steps: 1 .. MAX_STEPS."""
    if isinstance(value, Integral) and not isinstance(value, bool) and int(value) == 0:
        raise refuse(where, "empty demo (0 steps)")
    return integer(value, where, 1, MAX_STEPS)


def seconds(value, where: str, positive: bool = False) -> float:
    """A finite, non-negative (or positive) number of seconds."""
    expected = f"{value!r}, expected a finite {'positive' if positive else 'non-negative'} number"
    if isinstance(value, bool) or not isinstance(value, Real):
        raise refuse(where, expected)
    try:
        value = float(value)
    except OverflowError as e:  # an integer past float's range
        raise refuse(where, expected) from e
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise refuse(where, expected)
    return value


def fps(value, where: str) -> float:
    """Frames per second: finite, positive, at most MAX_FPS."""
    value = seconds(value, where, positive=True)
    if value > MAX_FPS:
        raise refuse(where, f"{value} frames per second, more than {MAX_FPS:g}")
    return value


def timestamps(values: np.ndarray, where: str) -> np.ndarray:
    """(T,) float64 seconds, finite, non-negative and increasing."""
    values = np.asarray(values, np.float64)
    if not np.isfinite(values).all() or (values < 0).any():
        raise refuse(where, "timestamps must be finite and non-negative")
    if (np.diff(values) <= 0).any():
        raise refuse(where, "timestamps must increase from frame to frame")
    return values


def unique(identities: list, where: str, what: str) -> None:
    seen = set()
    for identity in identities:
        if identity in seen:
            raise refuse(where, f"{what} {identity} is listed twice")
        seen.add(identity)


def dtype(dt: np.dtype, name: str, where: str) -> None:
    """A DemoArrays field's stored dtype: uint8 frames, real-number vectors."""
    if name in FRAME_ARRAYS and dt != np.uint8:
        raise refuse(where, f"dtype {dt}, expected uint8")
    if name in VECTOR_DIMS and dt.kind not in "fiu":
        raise refuse(where, f"dtype {dt}, expected a float dtype")


def frame_size(height, width, where: str) -> tuple[int, int]:
    return integer(height, f"{where}: height", 1, MAX_FRAME_SIDE), integer(width, f"{where}: width", 1, MAX_FRAME_SIDE)


def episode_bytes(length: int, frame_sizes: list[tuple[int, int]], where: str) -> None:
    """An episode of `length` steps and these cameras, as kept in memory, fits MAX_EPISODE_BYTES."""
    total = length * (sum(h * w * 3 for h, w in frame_sizes) + 4 * sum(VECTOR_DIMS.values()))
    if total > MAX_EPISODE_BYTES:
        raise refuse(where, f"{length} steps of frames {frame_sizes} need {total / 2**30:.1f} GiB, more than the "
                            f"{MAX_EPISODE_BYTES / 2**30:.0f} GiB an episode may take")


def expansion(declared: int, stored: int, where: str) -> None:
    """`declared` decoded bytes from `stored` bytes on disk: refused past MAX_EXPANSION per byte, so that a small
    file cannot make the build allocate without bound (unwritten chunks, extreme compression)."""
    if declared > MAX_EXPANSION * stored + EXPANSION_FLOOR:
        raise refuse(where, f"declares {declared} bytes but stores {stored}: more than {MAX_EXPANSION}x "
                            f"expansion (unwritten chunks or a decompression bomb)")


def declared(shapes: dict[str, tuple], where: dict[str, str], episode: str) -> int:
    """Declared (not yet read) shapes of one demo's DemoArrays fields -> its number of steps. Every shape must be
    (T, dim) or (T, H, W, 3) within the limits, T the same for all, the episode within MAX_EPISODE_BYTES.
    `where`: each field's place in the source, `episode`: the demo's."""
    lengths = {}
    for name, shape in shapes.items():
        if name in FRAME_ARRAYS:
            if len(shape) != 4 or shape[3] != 3:
                raise refuse(where[name], f"shape {tuple(shape)}, expected (T, *, *, 3)")
            frame_size(shape[1], shape[2], where[name])
        elif len(shape) != 2 or shape[1] != VECTOR_DIMS[name]:
            raise refuse(where[name], f"shape {tuple(shape)}, expected (T, {VECTOR_DIMS[name]})")
        lengths[name] = steps(shape[0], where[name])
    if len(set(lengths.values())) > 1:
        raise refuse(episode, f"arrays of different lengths {lengths}")
    length = next(iter(lengths.values()))
    episode_bytes(length, [tuple(shapes[n][1:3]) for n in FRAME_ARRAYS if n in shapes], episode)
    return length


def vectors(x: np.ndarray, dim: int, where: str) -> np.ndarray:
    """(T, dim) real numbers -> float32, refused unless finite after the cast (float64 1e300 is inf in float32)."""
    x = np.asarray(x)
    if x.dtype.kind not in "fiu" or x.ndim != 2 or x.shape[1] != dim:
        raise refuse(where, f"{x.dtype} {x.shape}, expected (T, {dim}) real numbers")
    with np.errstate(over="ignore", invalid="ignore"):
        x = x.astype(np.float32)
    if not np.isfinite(x).all():
        raise refuse(where, "contains NaN or inf (or values beyond float32)")
    return x


def frames(x: np.ndarray, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """(T, H, W, 3) uint8 frames, of `size` (H, W) when the source declared one."""
    x = np.asarray(x)
    if x.dtype != np.uint8 or x.ndim != 4 or x.shape[3] != 3:
        raise refuse(where, f"{x.dtype} {x.shape}, expected (T, H, W, 3) uint8")
    if size is not None and tuple(x.shape[1:3]) != tuple(size):
        raise refuse(where, f"frames of {x.shape[1]}x{x.shape[2]}, declared {size[0]}x{size[1]}")
    return x


def frame(shape: tuple, size: tuple[int, int], where: str) -> None:
    """One decoded frame's (H, W[, C]) against the declared size, before its pixels are kept."""
    if tuple(shape[:2]) != tuple(size):
        raise refuse(where, f"a {shape[0]}x{shape[1]} frame, declared {size[0]}x{size[1]}")


def demo(arrays: dict[str, np.ndarray], where: dict[str, str], episode: str) -> DemoArrays:
    """The DemoArrays fields read (the others None): vectors as float32 and finite, frames uint8, one length."""
    out = {name: vectors(x, VECTOR_DIMS[name], where[name]) if name in VECTOR_DIMS else frames(x, where[name])
           for name, x in arrays.items()}
    lengths = {name: len(x) for name, x in out.items()}
    if len(set(lengths.values())) > 1:
        raise refuse(episode, f"arrays of different lengths {lengths}")
    if not next(iter(lengths.values())):
        raise refuse(episode, "empty demo (0 steps)")
    return DemoArrays(**{name: out.get(name) for name in (*FRAME_ARRAYS, *VECTOR_DIMS)})

