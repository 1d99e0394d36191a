"""The raw LIBERO HDF5 layout (one file per task, as LIBERO's `create_dataset.py` writes it), read and written
in one module so the recorder and the reader cannot disagree. docs/DESIGN.md, "Raw LIBERO HDF5"."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from cache_schemas.v1 import task_name
from common.files import atomic_write
from pipeline.sources import DemoArrays, EpisodeRef, SourceFormatError, SourceTask
from simulator.protocol import IMAGE_CONVENTION as RENDERED_CONVENTION

# obs/<key>: trailing shape (None = any size) and dtype kind ("u" uint8 images, "f" float).
OBS_ARRAYS = {
    "agentview_rgb": ((None, None, 3), "u"),
    "eye_in_hand_rgb": ((None, None, 3), "u"),
    "ee_states": ((6,), "f"),
    "gripper_states": ((2,), "f"),
    "joint_states": ((7,), "f"),
}
DEMO_ARRAYS = {"actions": ((7,), "f")}
DEMO_KEY = re.compile(r"^demo_(\d+)$")


class LiberoFormatError(SourceFormatError):
    """A raw file that does not follow the LIBERO layout; the message names the file, demo and key."""


@dataclass
class RawDemo:
    """One demonstration in the raw layout (T steps; obs_t is the observation before action_t)."""

    agentview_rgb: np.ndarray  # (T, H, W, 3) uint8, 'opengl' convention (upside down)
    eye_in_hand_rgb: np.ndarray  # (T, H, W, 3) uint8
    ee_states: np.ndarray  # (T, 6) eef position + axis-angle
    ee_pos: np.ndarray  # (T, 3)
    ee_ori: np.ndarray  # (T, 3)
    gripper_states: np.ndarray  # (T, 2)
    joint_states: np.ndarray  # (T, 7)
    actions: np.ndarray  # (T, 7)
    states: np.ndarray  # (T, Dm) flattened MuJoCo state
    robot_states: np.ndarray  # (T, 9) gripper qpos, eef pos, eef quat
    rewards: np.ndarray  # (T,) uint8
    dones: np.ndarray  # (T,) uint8, 1 at the last step
    init_state: np.ndarray  # (Dm,)
    model_file: str  # MuJoCo XML of the scene


_OBS_FIELDS = ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "ee_pos", "ee_ori", "gripper_states", "joint_states")


def write_libero_file(path: Path, demos: list[RawDemo], *, env_name: str, problem_info: dict, bddl_file_name: str,
                      bddl_file_content: str, env_args: dict, image_convention: str = "opengl") -> None:
    """Write `demos` as one task file in LIBERO's layout (float arrays as float64, like the released data)."""
    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs.update({
                "env_name": env_name, "problem_info": json.dumps(problem_info),
                "macros_image_convention": image_convention, "bddl_file_name": bddl_file_name,
                "bddl_file_content": bddl_file_content, "env_args": json.dumps(env_args),
                "num_demos": len(demos), "total": int(sum(len(d.actions) for d in demos)),
            })
            for i, demo in enumerate(demos):
                g = data.create_group(f"demo_{i}")
                obs = g.create_group("obs")
                for name in _OBS_FIELDS:
                    obs.create_dataset(name, data=_as_stored(getattr(demo, name)))
                for name in ("actions", "states", "robot_states"):
                    g.create_dataset(name, data=_as_stored(getattr(demo, name)))
                g.create_dataset("rewards", data=np.asarray(demo.rewards, np.uint8))
                g.create_dataset("dones", data=np.asarray(demo.dones, np.uint8))
                g.attrs.update({"num_samples": len(demo.actions), "model_file": demo.model_file,
                                "init_state": np.asarray(demo.init_state, np.float64)})

    atomic_write(Path(path), write)  # a crash never leaves a file that looks complete


def _as_stored(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    return x if x.dtype == np.uint8 else x.astype(np.float64)


class LiberoFile:
    """A raw task file: attributes, instruction, image convention and demos in numeric order.

    Two variants share the layout. The original files (LIBERO's `create_dataset.py`) carry attributes: the
    instruction in `problem_info`, the image convention in `macros_image_convention`. openvla's regenerated
    "no_noops" files (`regenerate_libero_dataset.py`: replayed at 256x256, no-ops and failed replays dropped, so
    demo keys have gaps) carry no attributes at all: the instruction is LIBERO's own file-name wording
    (`instruction_from_file_name`), and the frames are the simulator's renders saved as they came, upside down
    like the originals (that script leaves the 180-degree rotation to its later RLDS conversion)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            with h5py.File(self.path, "r") as f:
                if "data" not in f:
                    raise self._error("", "data", "missing group")
                data = f["data"]
                self.attrs = {k: _decode(v) for k, v in data.attrs.items()}
                keys = [k for k in data.keys() if DEMO_KEY.match(k)]
        except OSError as e:  # unreadable, truncated or not HDF5 at all
            raise LiberoFormatError(f"{self.path}: cannot be read as HDF5 ({e})") from e
        self.demo_keys = sorted(keys, key=lambda k: int(DEMO_KEY.match(k).group(1)))  # demo_2 before demo_10
        if not self.demo_keys:
            raise self._error("", "data", "no demo_<i> groups")
        self.variant = "original" if self.attrs else "regenerated"
        if self.variant == "regenerated":
            self.instruction, self.instruction_from = instruction_from_file_name(self.path.name), "file name"
            self.image_convention = RENDERED_CONVENTION
            return
        self.instruction, self.instruction_from = self._instruction(), "problem_info"
        self.image_convention = self._require_attr("macros_image_convention")
        if self.image_convention not in ("opengl", "opencv"):
            raise self._error("", "macros_image_convention", f"unknown convention {self.image_convention!r}")

    @property
    def task_name(self) -> str:
        return task_name(self.path.name)

    def _error(self, demo: str, key: str, what: str) -> LiberoFormatError:
        where = "/".join(p for p in ("data", demo, key) if p)
        return LiberoFormatError(f"{self.path}: {where}: {what}")

    def _require_attr(self, name: str):
        if name not in self.attrs:
            raise self._error("", f"attrs[{name!r}]", "missing attribute")
        return self.attrs[name]

    def _instruction(self) -> str:
        raw = self._require_attr("problem_info")
        try:
            instruction = json.loads(raw)["language_instruction"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise self._error("", "attrs['problem_info']", f"no language_instruction in {raw!r}") from e
        return " ".join(instruction) if isinstance(instruction, list) else str(instruction)

    def actions(self, demo: str) -> np.ndarray:
        """(T, 7) float32 actions only: cheap, for planning (no-op filtering, lengths, statistics)."""
        with h5py.File(self.path, "r") as f:
            return self._read(f, demo, "actions", DEMO_ARRAYS["actions"])

    def load(self, demo: str, keys: tuple[str, ...] | None = None) -> DemoArrays:
        """Read and validate one demo: every array present, of the right shape and dtype, finite, one length."""
        wanted = set(keys or (*OBS_ARRAYS, *DEMO_ARRAYS))
        try:
            with h5py.File(self.path, "r") as f:
                out = {}
                for key, spec in {**OBS_ARRAYS, **DEMO_ARRAYS}.items():
                    path = key if key in DEMO_ARRAYS else f"obs/{key}"
                    out[key] = self._read(f, demo, path, spec) if key in wanted else None
        except OSError as e:
            raise self._error(demo, "", f"read failed, file truncated or corrupt ({e})") from e
        lengths = {k: len(v) for k, v in out.items() if v is not None}
        if len(set(lengths.values())) > 1:
            raise self._error(demo, "", f"arrays of different lengths {lengths}")
        return DemoArrays(**out)

    def _read(self, f: h5py.File, demo: str, key: str, spec) -> np.ndarray:
        trailing, kind = spec
        group = f["data"].get(demo)
        if group is None:
            raise self._error(demo, "", "missing demo group")
        if key not in group:
            raise self._error(demo, key, "missing key")
        ds = group[key]
        if not isinstance(ds, h5py.Dataset):
            raise self._error(demo, key, "expected a dataset")
        if ds.ndim != 1 + len(trailing) or any(t is not None and t != s for t, s in zip(trailing, ds.shape[1:])):
            want = ("T", *("*" if t is None else t for t in trailing))
            raise self._error(demo, key, f"shape {ds.shape}, expected ({', '.join(map(str, want))})")
        if ds.shape[0] == 0:
            raise self._error(demo, key, "empty demo (0 steps)")
        if kind == "u" and ds.dtype != np.uint8:
            raise self._error(demo, key, f"dtype {ds.dtype}, expected uint8")
        if kind == "f" and ds.dtype.kind != "f":
            raise self._error(demo, key, f"dtype {ds.dtype}, expected a float dtype")
        try:
            x = ds[()]
        except OSError as e:
            raise self._error(demo, key, f"read failed, file truncated or corrupt ({e})") from e
        if kind == "f":
            if not np.isfinite(x).all():
                raise self._error(demo, key, "contains NaN or inf")
            x = x.astype(np.float32)
        return x


def _decode(v):
    return v.decode() if isinstance(v, bytes) else v


def instruction_from_file_name(file_name: str) -> str:
    """LIBERO's `grab_language_from_filename` applied to a task file: the words of the task name, less the
    leading `<SCENE>n_` of the capitalized libero_90 / libero_10 names (KITCHEN_SCENE3_turn_on_the_stove ->
    "turn on the stove"). LIBERO's benchmark gives each task this wording as `task.language`."""
    name = task_name(file_name)
    if name[:1].isupper():
        name = re.sub(r"^.*?SCENE\d+_", "", name)
    return " ".join(name.split("_"))


class LiberoSuite:
    """One suite's task files as a stage-one source (pipeline.sources.Source); tasks in file-name order."""

    def __init__(self, raw_dir: Path):
        self.root = Path(raw_dir)
        self.task_files = [LiberoFile(p) for p in find_task_files(raw_dir)]
        self.tasks = [SourceTask(f.task_name, f.instruction, f.instruction_from) for f in self.task_files]

    def describe(self) -> dict:
        variants = sorted({f.variant for f in self.task_files})
        return {"format": "libero-hdf5", "version": "+".join(variants), "joint_states": "recorded",
                "image_convention": "per file: macros_image_convention, or the simulator's as rendered "
                                    f"({RENDERED_CONVENTION}) for regenerated files without attributes"}

    def files(self) -> list[Path]:
        return [f.path for f in self.task_files]

    def episodes(self) -> list[EpisodeRef]:
        return [EpisodeRef(i, f.path.name, key) for i, f in enumerate(self.task_files) for key in f.demo_keys]

    def actions(self, ep: EpisodeRef) -> np.ndarray:
        return self.task_files[ep.task_index].actions(ep.key)

    def load(self, ep: EpisodeRef) -> DemoArrays:
        return self.task_files[ep.task_index].load(ep.key)

    def image_convention(self, ep: EpisodeRef) -> str:
        return self.task_files[ep.task_index].image_convention

    def origin(self, ep: EpisodeRef) -> dict:
        return {"file": ep.file, "demo_key": ep.key, "variant": self.task_files[ep.task_index].variant}


def find_task_files(raw_dir: Path) -> list[Path]:
    """One suite's `*_demo.hdf5` files, sorted by name (the task order of the cache)."""
    files = sorted(Path(raw_dir).glob("*_demo.hdf5"))
    if not files:
        raise FileNotFoundError(f"{raw_dir}: no *_demo.hdf5 files (expected one raw LIBERO file per task)")
    return files


# ---- frames files: camera frames without demonstrations (`worlddit demo-frames`), for encoder pretraining ----
FRAMES_SUFFIX = "_frames.hdf5"
FRAME_KEYS = ("agentview_rgb", "eye_in_hand_rgb")


def write_frames_file(path: Path, frames: dict[str, np.ndarray], *, image_convention: str, attrs: dict) -> None:
    """`<TASK_NAME>_frames.hdf5`: root datasets `agentview_rgb`, `eye_in_hand_rgb` (N, H, W, 3) uint8, named
    and oriented as in the raw task files; `attrs` (JSON-serializable) describe where the frames came from."""
    path = Path(path)
    if not path.name.endswith(FRAMES_SUFFIX):
        raise ValueError(f"{path}: a frames file's name ends with {FRAMES_SUFFIX}")

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            for key in FRAME_KEYS:
                f.create_dataset(key, data=np.asarray(frames[key], np.uint8), chunks=(1, *frames[key].shape[1:]))
            f.attrs.update({"macros_image_convention": image_convention, "info": json.dumps(attrs)})

    atomic_write(path, write)


def read_frames_file(path: Path) -> tuple[dict[str, np.ndarray], str]:
    """({key: (N, H, W, 3) uint8}, image convention) of a frames file, validated."""
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in FRAME_KEYS if k not in f]
            if missing:
                raise LiberoFormatError(f"{path}: missing datasets {missing} (expected {list(FRAME_KEYS)})")
            frames = {k: f[k][()] for k in FRAME_KEYS}
            convention = _decode(f.attrs.get("macros_image_convention", ""))
    except OSError as e:
        raise LiberoFormatError(f"{path}: cannot be read as HDF5 ({e})") from e
    for key, x in frames.items():
        if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3 or not len(x):
            raise LiberoFormatError(f"{path}: {key}: {x.dtype} {x.shape}, expected (N, H, W, 3) uint8, N > 0")
    if len({len(x) for x in frames.values()}) > 1:
        raise LiberoFormatError(f"{path}: cameras of different lengths {[len(x) for x in frames.values()]}")
    if convention not in ("opengl", "opencv"):
        raise LiberoFormatError(f"{path}: attrs['macros_image_convention'] {convention!r}: opengl or opencv")
    return frames, convention
