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
from pipeline.sources import checks
from pipeline.sources.base import DemoArrays, EpisodeRef, SourceFormatError, SourceTask
from simulator.protocol import IMAGE_CONVENTION as RENDERED_CONVENTION

# Where each DemoArrays field lies in a demo group.
ARRAY_PATHS = {"agentview_rgb": "obs/agentview_rgb", "eye_in_hand_rgb": "obs/eye_in_hand_rgb",
               "ee_states": "obs/ee_states", "gripper_states": "obs/gripper_states",
               "joint_states": "obs/joint_states", "actions": "actions"}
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
                data = _node(f, ("data",), self._error(""), h5py.Group)
                self.attrs = {k: _decode(v) for k, v in data.attrs.items()}
                keys = [k for k in data.keys() if DEMO_KEY.match(k)]
        except (OSError, TypeError, ValueError) as e:  # unreadable, truncated, not HDF5, attributes of no numpy type
            raise LiberoFormatError(f"{self.path}: cannot be read as HDF5 ({e})") from e
        self.demo_keys = sorted(keys, key=lambda k: int(DEMO_KEY.match(k).group(1)))  # demo_2 before demo_10
        if not self.demo_keys:
            raise self._error("")("data", "no demo_<i> groups")
        self.variant = "original" if self.attrs else "regenerated"
        if self.variant == "regenerated":
            self.instruction, self.instruction_from = instruction_from_file_name(self.path.name), "file name"
            self.image_convention = RENDERED_CONVENTION
            return
        self.instruction, self.instruction_from = self._instruction(), "problem_info"
        self.image_convention = self._require_attr("macros_image_convention")
        if self.image_convention not in ("opengl", "opencv"):
            raise self._error("data")("macros_image_convention", f"unknown convention {self.image_convention!r}")

    @property
    def task_name(self) -> str:
        return task_name(self.path.name)

    def _where(self, path: str) -> str:
        return f"{self.path}: {path}"

    def _error(self, parent: str):
        """A function (key, what) -> LiberoFormatError naming this file and parent/key, the place in it."""
        return lambda key, what: LiberoFormatError(f"{self._where('/'.join(p for p in (parent, key) if p))}: {what}")

    def _require_attr(self, name: str):
        if name not in self.attrs:
            raise self._error("data")(f"attrs[{name!r}]", "missing attribute")
        value = self.attrs[name]
        if not isinstance(value, str):
            raise self._error("data")(f"attrs[{name!r}]", f"{value!r}, expected a string")
        return value

    def _instruction(self) -> str:
        raw = self._require_attr("problem_info")
        try:
            instruction = json.loads(raw)["language_instruction"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise self._error("data")("attrs['problem_info']", f"no language_instruction in {raw[:200]!r}") from e
        words = instruction if isinstance(instruction, list) else [instruction]
        if not words or not all(isinstance(w, str) for w in words) or not " ".join(words).strip():
            raise self._error("data")("attrs['problem_info']", f"language_instruction {instruction!r}, expected text")
        return " ".join(words)

    def length(self, demo: str) -> int:
        """The demo's number of steps, from its declared shapes (nothing read)."""
        with self._open(demo) as f:
            return self._declared(f, demo, tuple(ARRAY_PATHS))[1]

    def actions(self, demo: str) -> np.ndarray:
        """(T, 7) float32 actions only: cheap, for planning (no-op filtering, lengths, statistics)."""
        return self.load(demo, ("actions",)).actions

    def load(self, demo: str, keys: tuple[str, ...] | None = None) -> DemoArrays:
        """Read and validate one demo (`keys`: only these DemoArrays fields, the others None). Every array's
        declared shape, dtype and layout is checked, for all of the demo's arrays, before any is read."""
        wanted = tuple(keys or ARRAY_PATHS)
        where = {name: self._where(f"data/{demo}/{ARRAY_PATHS[name]}") for name in wanted}
        with self._open(demo) as f:
            datasets, _ = self._declared(f, demo, tuple(ARRAY_PATHS))
            out = {}
            for name in wanted:
                out[name] = _read(datasets[name], where[name])
        return checks.demo(out, where, self._where(f"data/{demo}"))

    def last_sim_state(self, demo: str) -> np.ndarray:
        """(Dm,) float64: the demo's last flattened MuJoCo state (its `states` row, which the DemoArrays do not
        hold), checked like the arrays: in this file, real numbers, one row per step, finite."""
        where = self._where(f"data/{demo}/states")
        with self._open(demo) as f:
            _, length = self._declared(f, demo, ("actions",))
            ds = _node(f, ("data", demo, "states"), self._error(""), h5py.Dataset)
            stored = _dtype(ds, where)
            if stored.kind not in "fiu" or len(ds.shape) != 2 or ds.shape[0] != length:
                raise LiberoFormatError(f"{where}: {stored} {ds.shape}, expected ({length}, state size) real numbers")
            checks.integer(ds.shape[1], f"{where}: state size", 1, checks.MAX_SIM_STATE)
            checks.expansion(ds.size * stored.itemsize, ds.id.get_storage_size(), where)
            state = np.asarray(_read(ds, where, length - 1), np.float64)
        if not np.isfinite(state).all():
            raise LiberoFormatError(f"{where}: the last state contains NaN or inf")
        return state

    def _open(self, demo: str) -> h5py.File:
        try:
            return h5py.File(self.path, "r")
        except OSError as e:
            raise self._error(f"data/{demo}")("", f"read failed, file truncated or corrupt ({e})") from e

    def _declared(self, f: h5py.File, demo: str, names: tuple[str, ...]) -> tuple[dict, int]:
        """({name: dataset}, steps) of a demo's arrays, every one checked as declared: a dataset of this file
        (no external link, external storage or virtual layout), its dtype, shape, and stored bytes."""
        data = _node(f, ("data",), self._error(""), h5py.Group)
        if data.get(demo, getlink=True) is None:
            raise self._error(f"data/{demo}")("", "missing demo group")
        group = _node(data, (demo,), self._error("data"), h5py.Group)
        datasets, shapes, where = {}, {}, {}
        for name in names:
            ds = datasets[name] = _node(group, tuple(ARRAY_PATHS[name].split("/")), self._error(f"data/{demo}"),
                                        h5py.Dataset)
            where[name] = self._where(f"data/{demo}/{ARRAY_PATHS[name]}")
            checks.dtype(_dtype(ds, where[name]), name, where[name])
            shapes[name] = ds.shape
        length = checks.declared(shapes, where, self._where(f"data/{demo}"))
        for name, ds in datasets.items():
            checks.expansion(ds.size * ds.dtype.itemsize, ds.id.get_storage_size(), where[name])
        return datasets, length


def _dtype(ds: h5py.Dataset, where: str) -> np.dtype:
    """The dataset's numpy dtype, refused where its HDF5 type has no numpy equivalent."""
    try:
        return ds.dtype
    except TypeError as e:
        raise LiberoFormatError(f"{where}: {e}") from e


def _read(ds: h5py.Dataset, where: str, index=()) -> np.ndarray:
    """ds[index] (all of it by default), a failed read refused as a truncated or corrupt file."""
    try:
        return ds[index]
    except OSError as e:
        raise LiberoFormatError(f"{where}: read failed, file truncated or corrupt ({e})") from e


def _node(parent: h5py.Group, parts: tuple[str, ...], error, kind: type):
    """parent/parts[0]/parts[1]/..., refused unless every link on the way is in this file and the object is of
    `kind`: an HDF5 external link, external storage or a virtual dataset would read bytes from another file."""
    node, done = parent, []
    for part in parts:
        done.append(part)
        here = "/".join(done)
        link = node.get(part, getlink=True) if isinstance(node, h5py.Group) else None
        if link is None:
            raise error(here, "missing key")
        if isinstance(link, h5py.ExternalLink):
            raise error(here, f"an HDF5 external link to {link.filename}:{link.path}; data from outside the file "
                              f"is refused")
        node = node[part]
    if node.file.filename != parent.file.filename:
        raise error(here, f"resolves into another file ({node.file.filename}); data from outside the file is refused")
    if not isinstance(node, kind):
        raise error(here, f"expected {'a dataset' if kind is h5py.Dataset else 'a group'}")
    if isinstance(node, h5py.Dataset):
        if node.is_virtual:
            raise error(here, "a virtual dataset (mapped from other files); data from outside the file is refused")
        if node.external:
            raise error(here, f"external storage in {[e[0] for e in node.external]}; data from outside the file is "
                              f"refused")
    return node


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

    def length(self, ep: EpisodeRef) -> int:
        return self.task_files[ep.task_index].length(ep.key)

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
            missing = [k for k in FRAME_KEYS if f.get(k, getlink=True) is None]
            if missing:
                raise LiberoFormatError(f"{path}: missing datasets {missing} (expected {list(FRAME_KEYS)})")
            error = lambda key, what: LiberoFormatError(f"{path}: {key}: {what}")  # noqa: E731
            datasets = {k: _node(f, (k,), error, h5py.Dataset) for k in FRAME_KEYS}
            for k, ds in datasets.items():
                checks.expansion(ds.size * _dtype(ds, f"{path}: {k}").itemsize, ds.id.get_storage_size(),
                                 f"{path}: {k}")
            frames = {k: ds[()] for k, ds in datasets.items()}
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
