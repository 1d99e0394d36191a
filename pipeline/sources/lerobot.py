"""LeRobot datasets (v2.0 / v2.1 / v3.0) as a stage-one source (pipeline.sources.Source).

The LIBERO sets on the hub (lerobot/libero, HuggingFaceVLA/libero, physical-intelligence/libero) were converted
from openvla's regenerated HDF5 through its RLDS export, which rotated both cameras by 180 degrees: their frames
are upright ('opencv' convention) and are not rotated again, so a physical frame gives the same tokens as from the
raw HDF5. `observation.state` (or `state`) is the raw `ee_states || gripper_states` (8), the action is the raw
7-dim one, the instruction is LIBERO's file-name wording of the task. Frames are PNG bytes inside the parquet
(feature dtype "image") or mp4 video (dtype "video", AV1 or H.264, decoded with PyAV), where frame t of an
episode is the video frame at `from_timestamp + timestamp[t]` (from_timestamp is 0 in v2.x's one-episode files).

Layouts read (meta/info.json `codebase_version`):
  v2.0, v2.1  meta/episodes.jsonl (episode_index, tasks, length); one parquet and one mp4 per camera per episode
              at info's data_path / video_path (episode_chunk = episode_index // chunks_size).
  v3.0        meta/episodes/chunk-*/file-*.parquet (episode_index, tasks, length, data/chunk_index,
              data/file_index, dataset_from_index, dataset_to_index, videos/<key>/{chunk_index, file_index,
              from_timestamp, to_timestamp}); many episodes per data file and per video file."""

from __future__ import annotations

import io
import json
import struct
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.sources import checks, paths
from pipeline.sources.base import DemoArrays, EpisodeRef, SourceFormatError, SourceTask
from simulator.protocol import SUITES

VERSIONS = ("v2.0", "v2.1", "v3.0")
# Feature names of the LIBERO sets on the hub, in the order they are tried.
PRIMARY_CAMERAS = ("observation.images.image", "observation.images.agentview_rgb", "observation.images.agentview",
                   "image")
WRIST_CAMERAS = ("observation.images.wrist_image", "observation.images.image2", "observation.images.eye_in_hand_rgb",
                 "observation.images.wrist", "wrist_image")
STATE_KEYS = ("observation.state", "state")  # (8,): ee position + axis-angle (6) || gripper finger positions (2)
ACTION_KEYS = ("action", "actions")  # (7,)
JOINT_KEYS = ("observation.states.joint_state",)  # (7,), in the sets converted with joint states kept
IMAGE_CONVENTION = "opencv"  # upright: rotated 180 degrees from the simulator's renders by the RLDS export
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobot's own default: a frame further from its timestamp than this is an error
IMAGE_FORMATS = ("PNG", "JPEG")  # what an "image" feature's bytes may be (the datasets library writes PNG)
MAX_EPISODE_INDEX = 10**9  # far past any real set; keeps {episode_index:06d} names and chunk numbers sane


class LeRobotFormatError(SourceFormatError):
    """A LeRobot dataset this reader cannot use; the message names the file and the episode, frame or key."""


@dataclass(frozen=True)
class _Episode:
    index: int
    instruction: str
    length: int
    data_file: str  # relative to the dataset root, confined to it
    rows: tuple[int, int] | None  # v3.0: [dataset_from_index, dataset_to_index) of the data file's `index`
    videos: dict = field(default_factory=dict)  # camera -> (file, from_timestamp, to_timestamp or None)

    @property
    def key(self) -> str:
        return f"episode_{self.index:06d}"


class LeRobotSource:
    """A LeRobot dataset directory; `suite` (a LIBERO suite) keeps the episodes of that suite's tasks."""

    def __init__(self, root: Path, suite: str | None = None, camera_keys: tuple[str, str] | None = None):
        self.root = Path(root)
        self.info_path = self.root / "meta" / "info.json"
        info = _read_json(self.info_path)
        if not isinstance(info, dict):
            raise LeRobotFormatError(f"{self.info_path}: a JSON {type(info).__name__}, expected an object")
        self.version = info.get("codebase_version")
        if self.version not in VERSIONS:
            raise LeRobotFormatError(f"{self.info_path}: codebase_version {self.version!r}; this reader knows "
                                     f"LeRobot {', '.join(VERSIONS)}")
        self.fps = checks.fps(info.get("fps"), f"{self.info_path}: fps")
        if not isinstance(info.get("features"), dict):
            raise LeRobotFormatError(f"{self.info_path}: no 'features' object")
        self.features = {k: f for k, f in info["features"].items() if isinstance(f, dict)}
        self.cameras = self._cameras(camera_keys)
        self.frame_sizes = {cam: self._frame_size(cam) for cam in self.cameras}
        self.state_key = self._feature(STATE_KEYS, 8, "state (ee_states || gripper_states)")
        self.action_key = self._feature(ACTION_KEYS, 7, "action")
        self.joint_key = next((k for k in JOINT_KEYS if k in self.features and self._shape(k) == (7,)), None)
        self._meta_files: list[Path] = []  # the episode metadata read, for files()
        self._table: tuple | None = None  # (file, columns, pyarrow table): the last data file read
        self._check_paths(info)
        found = self._v2_episodes(info) if self.version.startswith("v2") else self._v3_episodes(info)
        checks.unique([e.index for e in found], f"{self.root / 'meta'}", "episode_index")
        self._select(found, suite)

    # ---- metadata --------------------------------------------------------------------------------------
    def _cameras(self, override: tuple[str, str] | None) -> tuple[str, str]:
        images = [k for k, f in self.features.items() if f.get("dtype") in ("image", "video")]
        if override is not None:
            unknown = [k for k in override if k not in images]
            if unknown:
                raise LeRobotFormatError(f"{self.info_path}: --camera-keys {', '.join(unknown)}: not an image or "
                                         f"video feature; the dataset has {images}")
            return override[0], override[1]
        primary = next((k for k in PRIMARY_CAMERAS if k in images), None)
        wrist = next((k for k in WRIST_CAMERAS if k in images), None)
        if primary is None or wrist is None:
            raise LeRobotFormatError(
                f"{self.info_path}: no {'primary' if primary is None else 'wrist'} camera found (tried "
                f"{', '.join(PRIMARY_CAMERAS if primary is None else WRIST_CAMERAS)}); the dataset's image features "
                f"are {images}: pass --camera-keys PRIMARY,WRIST")
        return primary, wrist

    def _shape(self, name: str) -> tuple | None:
        """features[name]['shape'] as a tuple of integers (None: no shape given)."""
        shape = self.features[name].get("shape")
        if shape is None:
            return None
        where = f"{self.info_path}: features[{name!r}]['shape']"
        if not isinstance(shape, list) or not shape:
            raise LeRobotFormatError(f"{where}: {shape!r}, expected a list of integers")
        return tuple(checks.integer(n, where, 0, checks.MAX_FRAME_SIDE) for n in shape)

    def _frame_size(self, cam: str) -> tuple[int, int]:
        """(H, W) a camera feature declares: shape (H, W, 3), or (3, H, W) when its names start with channels."""
        shape, where = self._shape(cam), f"{self.info_path}: features[{cam!r}]"
        names = self.features[cam].get("names")
        channels_first = isinstance(names, list) and bool(names) and str(names[0]).startswith("channel")
        if shape is None or len(shape) != 3 or shape[0 if channels_first else 2] != 3:
            raise LeRobotFormatError(f"{where}: shape {shape}, expected (height, width, 3)")
        return checks.frame_size(*(shape[1:] if channels_first else shape[:2]), where)

    def _feature(self, names: tuple[str, ...], dim: int, what: str) -> str:
        for name in names:
            if name in self.features:
                if self._shape(name) != (dim,):
                    raise LeRobotFormatError(f"{self.info_path}: features[{name!r}] has shape "
                                             f"{self._shape(name)}, expected ({dim},) for the {what}")
                return name
        raise LeRobotFormatError(f"{self.info_path}: no {what} feature (tried {', '.join(names)})")

    def _video_cameras(self) -> list[str]:
        return [cam for cam in self.cameras if self.features[cam]["dtype"] == "video"]

    def _check_paths(self, info: dict) -> None:
        """The file-name templates (and v2's chunk size) the episode records are resolved with."""
        needed = ["data_path"] + (["video_path"] if self._video_cameras() else [])
        missing = [k for k in needed if not isinstance(info.get(k), str)]
        if missing:
            raise LeRobotFormatError(f"{self.info_path}: no {' or '.join(map(repr, missing))} (the file-name "
                                     f"templates of the dataset's parquet and video files)")
        self.templates = {k: info[k] for k in needed}
        if self.version.startswith("v2"):
            size = info.get("chunks_size", 1000)
            if isinstance(size, bool) or not isinstance(size, int) or size < 1:
                raise LeRobotFormatError(f"{self.info_path}: chunks_size {size!r}, expected a positive integer")
            self.chunks_size = size

    def _path(self, template: str, fields: dict, where: str) -> str:
        """A metadata template filled (pipeline.sources.paths.fill) and confined to the dataset root."""
        filled = paths.fill(self.templates[template], fields, f"{self.info_path}: {template}")
        paths.inside(self.root, filled, f"{where}: {template}")
        return filled

    def _v2_episodes(self, info: dict) -> list[_Episode]:
        path = self.root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: missing (a LeRobot {self.version} dataset lists its episodes there)")
        self._meta_files.append(path)
        try:
            lines = path.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as e:
            raise LeRobotFormatError(f"{path}: cannot be read as text ({_first_line(e)})") from e
        out = []
        for line_no, line in enumerate(lines, 1):
            if not line.strip():
                continue
            where = f"{path}: line {line_no}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise LeRobotFormatError(f"{where}: not JSON ({e})") from e
            if not isinstance(rec, dict) or not {"episode_index", "tasks", "length"} <= rec.keys():
                raise LeRobotFormatError(f"{where}: not an episode record (episode_index, tasks, length)")
            index = checks.integer(rec["episode_index"], f"{where}: episode_index", 0, MAX_EPISODE_INDEX)
            fmt = {"episode_chunk": index // self.chunks_size, "episode_index": index}
            videos = {cam: (self._path("video_path", {**fmt, "video_key": cam}, where), 0.0, None)
                      for cam in self._video_cameras()}
            out.append(_Episode(index, _one_task(rec["tasks"], where), checks.steps(rec["length"], f"{where}: length"),
                                self._path("data_path", fmt, where), None, videos))
        return out

    def _v3_episodes(self, info: dict) -> list[_Episode]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(f"{self.root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet (a LeRobot "
                                     f"v3.0 dataset lists its episodes there)")
        need = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", *(f"videos/{cam}/{c}" for cam in self._video_cameras()
                                      for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))]
        self._meta_files += files
        return [self._v3_episode(r, f"{path}: row {i}") for path in files
                for i, r in enumerate(_read_table(path, need).to_pylist())]

    def _v3_episode(self, r: dict, where: str) -> _Episode:
        def number(column: str, high: int | None = None) -> int:
            return checks.integer(r[column], f"{where}: {column}", 0, high)

        length = checks.steps(r["length"], f"{where}: length")
        start = number("dataset_from_index")
        if number("dataset_to_index") != start + length:
            raise LeRobotFormatError(f"{where}: dataset_from_index..dataset_to_index [{start}, "
                                     f"{r['dataset_to_index']}) is not the episode's length {length}")
        videos = {}
        for cam in self._video_cameras():
            key = f"videos/{cam}"
            t0 = checks.seconds(r[f"{key}/from_timestamp"], f"{where}: {key}/from_timestamp")
            t1 = checks.seconds(r[f"{key}/to_timestamp"], f"{where}: {key}/to_timestamp", positive=True)
            if t1 <= t0:
                raise LeRobotFormatError(f"{where}: {key}: to_timestamp {t1} is not after from_timestamp {t0}")
            fmt = {"video_key": cam, "chunk_index": number(f"{key}/chunk_index"),
                   "file_index": number(f"{key}/file_index")}
            videos[cam] = (self._path("video_path", fmt, where), t0, t1)
        data = self._path("data_path", {"chunk_index": number("data/chunk_index"),
                                        "file_index": number("data/file_index")}, where)
        return _Episode(number("episode_index", MAX_EPISODE_INDEX), _one_task(r["tasks"], where), length, data,
                        (start, start + length), videos)

    def _select(self, found: list[_Episode], suite: str | None) -> None:
        """Tasks (sorted by LIBERO task name, as an HDF5 suite's files are) and their episodes."""
        names = task_names(sorted({e.instruction for e in found}), suite)
        kept = [e for e in found if names[e.instruction] is not None]
        self.skipped = len(found) - len(kept)
        if not kept:
            raise LeRobotFormatError(f"{self.root}: none of its {len(found)} episodes is a {suite} task (its "
                                     f"instructions: {sorted({e.instruction for e in found})[:5]} ...); check --suite")
        by_name = sorted({names[e.instruction] for e in kept})
        index = {name: i for i, (name, _) in enumerate(by_name)}
        self.tasks = [SourceTask(name, next(e.instruction for e in kept if names[e.instruction][0] == name),
                                 "tasks table") for name, _ in by_name]
        self.task_name_from = {name: how for name, how in by_name}
        unnamed = [name for name, how in by_name if how == "instruction"]
        if unnamed:  # eval cannot map these to a LIBERO task: say so now, not at evaluation time
            print(f"[cache] {len(unnamed)} instruction(s) match no single LIBERO task of "
                  f"{suite if suite in SUITES else 'any suite'} (shared by several, or by none), so their episodes "
                  f"form one task each, named by their words: {', '.join(unnamed[:3])}"
                  f"{' ...' if len(unnamed) > 3 else ''}; `worlddit eval` cannot map them to a LIBERO task",
                  flush=True)
        order = sorted(kept, key=lambda e: (index[names[e.instruction][0]], e.index))
        for e in order:
            self._check_files(e)
        self._episodes = {e.key: e for e in order}
        self._refs = [EpisodeRef(index[names[e.instruction][0]], self.root.name, e.key,
                                split_identity=f"lerobot/{names[e.instruction][0]}/{e.key}") for e in order]
        self.suite = suite if suite in SUITES else None

    def _check_files(self, e: _Episode) -> None:
        """Before anything is written, so that a build never stops half-way for a file that is not there."""
        needed = [("data", e.data_file), *((f"video of camera {cam}", f) for cam, (f, _, _) in e.videos.items())]
        for what, file in needed:
            if not (self.root / file).is_file():
                raise LeRobotFormatError(f"{self.root / file}: missing (episode {e.index}: {what})")

    def describe(self) -> dict:
        return {"format": "lerobot", "version": self.version, "fps": self.fps,
                "cameras": {"primary": self.cameras[0], "wrist": self.cameras[1]},
                "frames": {cam: self.features[cam]["dtype"] for cam in self.cameras},
                "state": self.state_key, "action": self.action_key,
                "joint_states": self.joint_key or "absent: state/joint holds zeros",
                "image_convention": f"{IMAGE_CONVENTION} (already upright: not rotated again)",
                "suite_filter": self.suite, "skipped_episodes": self.skipped,
                "task_names_from": self.task_name_from}

    def files(self) -> list[Path]:
        data = {e.data_file for e in self._episodes.values()}
        videos = {v[0] for e in self._episodes.values() for v in e.videos.values()}
        return [self.info_path, *self._meta_files, *(self.root / f for f in sorted(data | videos))]

    def episodes(self) -> list[EpisodeRef]:
        return list(self._refs)

    def image_convention(self, ep: EpisodeRef) -> str:
        return IMAGE_CONVENTION

    def origin(self, ep: EpisodeRef) -> dict:
        e = self._episodes[ep.key]
        out = {"dataset": self.root.name, "version": self.version, "episode_index": e.index, "data_file": e.data_file}
        if e.rows is not None:
            out["rows"] = list(e.rows)
        if e.videos:
            out["videos"] = {cam: {"file": f, "from_timestamp": t0} for cam, (f, t0, _) in e.videos.items()}
        return out

    # ---- frames --------------------------------------------------------------------------------------------
    def length(self, ep: EpisodeRef) -> int:
        return self._episodes[ep.key].length

    def actions(self, ep: EpisodeRef) -> np.ndarray:
        e = self._episodes[ep.key]
        return self._vectors(e, self._rows(e, [self.action_key]), self.action_key, 7)

    def load(self, ep: EpisodeRef) -> DemoArrays:
        e = self._episodes[ep.key]
        checks.episode_bytes(e.length, list(self.frame_sizes.values()), f"{self.root / e.data_file}: episode {e.index}")
        image_cams = [cam for cam in self.cameras if self.features[cam]["dtype"] == "image"]
        extra = [self.joint_key] if self.joint_key else []
        rows = self._rows(e, [self.state_key, self.action_key, "timestamp", *extra, *image_cams])
        where = f"{self.root / e.data_file}: episode {e.index}"
        state = self._vectors(e, rows, self.state_key, 8)
        timestamps = checks.timestamps(_numbers(rows, "timestamp", where), f"{where}: timestamp")
        frames = [self._images(e, rows, cam) if cam in image_cams else self._video(e, cam, timestamps)
                  for cam in self.cameras]
        joints = self._vectors(e, rows, self.joint_key, 7) if self.joint_key else np.zeros((e.length, 7), np.float32)
        arrays = {"agentview_rgb": frames[0], "eye_in_hand_rgb": frames[1], "ee_states": state[:, :6],
                  "gripper_states": state[:, 6:], "joint_states": joints,
                  "actions": self._vectors(e, rows, self.action_key, 7)}
        return checks.demo(arrays, {name: f"{where}: {name}" for name in arrays}, where)

    def _rows(self, e: _Episode, columns: list[str]):
        """The episode's rows of its data file, in frame order, checked against the episode metadata."""
        import pyarrow as pa
        import pyarrow.compute as pc

        path = self.root / e.data_file
        wanted = ["episode_index", "frame_index", *(["index"] if e.rows else []), *columns]
        if self._table is None or self._table[:2] != (path, wanted):
            self._table = (path, wanted, _read_table(path, wanted))
        table = self._table[2]
        where = f"{path}: episode {e.index}"
        try:
            rows = table.filter(pc.equal(table["episode_index"], e.index)).sort_by("frame_index")
        except (pa.ArrowException, TypeError) as err:  # columns of the wrong type
            raise LeRobotFormatError(f"{path}: episode_index / frame_index: {_first_line(err)}") from err
        if rows.num_rows != e.length:
            raise LeRobotFormatError(f"{where}: {rows.num_rows} rows, but the episode metadata says length {e.length}")
        if not np.array_equal(_numbers(rows, "frame_index", where), np.arange(e.length)):
            raise LeRobotFormatError(f"{where}: frame_index is not 0..{e.length - 1}")
        if e.rows and not np.array_equal(_numbers(rows, "index", where), np.arange(*e.rows)):
            raise LeRobotFormatError(f"{where}: rows' index is not dataset_from_index..dataset_to_index "
                                     f"{list(e.rows)} of the episode metadata")
        return rows

    def _vectors(self, e: _Episode, rows, key: str, dim: int) -> np.ndarray:
        """(T, dim) float32 of a list column: every row exactly `dim` values (a ragged column is refused, not
        re-chunked into rows it does not have)."""
        import pyarrow as pa
        import pyarrow.compute as pc

        col = rows[key].combine_chunks()
        where = f"{self.root / e.data_file}: episode {e.index}: {key}"
        if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type)
                or pa.types.is_fixed_size_list(col.type)) or not _is_number(col.type.value_type):
            raise LeRobotFormatError(f"{where}: a {col.type} column, expected a list of {dim} numbers per row")
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if col.null_count or (lengths != dim).any():
            t = int(np.flatnonzero(lengths != dim)[0]) if (lengths != dim).any() else 0
            raise LeRobotFormatError(f"{where}: frame {t} has {lengths[t]} values, expected {dim} per row")
        values = col.flatten().to_numpy(zero_copy_only=False)
        return checks.vectors(values.reshape(rows.num_rows, dim), dim, where)

    def _images(self, e: _Episode, rows, cam: str) -> np.ndarray:
        """PNG (or any image) bytes stored in the parquet's struct<bytes, path> column, decoded to RGB one by one,
        each checked against the declared frame size from its header before its pixels are decoded."""
        import cv2
        import pyarrow as pa
        from PIL import Image

        col = rows[cam].combine_chunks()
        where = f"{self.root / e.data_file}: episode {e.index}"
        if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0 or not (
                pa.types.is_binary(col.type.field("bytes").type) or pa.types.is_large_binary(
                    col.type.field("bytes").type)):
            raise LeRobotFormatError(f"{self.root / e.data_file}: {cam}: a {col.type} column, expected LeRobot's "
                                     f"image struct<bytes, path>")
        blobs, size = col.field("bytes"), self.frame_sizes[cam]
        out = np.empty((len(blobs), *size, 3), np.uint8)
        for t in range(len(blobs)):
            here, blob = f"{where} frame {t}: {cam}", blobs[t].as_py()
            if blob is None:
                raise LeRobotFormatError(f"{here}: no image bytes")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("error", Image.DecompressionBombWarning)
                    width, height = Image.open(io.BytesIO(blob), formats=IMAGE_FORMATS).size  # the header only
            except (OSError, ValueError, SyntaxError, EOFError, struct.error, Image.DecompressionBombWarning,
                    Image.DecompressionBombError) as err:  # what PIL raises for malformed headers
                raise LeRobotFormatError(f"{here}: unreadable image ({_first_line(err)})") from err
            checks.frame((height, width), size, here)
            try:
                image = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
            except cv2.error:
                image = None
            if image is None:
                raise LeRobotFormatError(f"{here}: unreadable image")
            checks.frame(image.shape, size, here)
            out[t] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        return out

    def _video(self, e: _Episode, cam: str, timestamps: np.ndarray) -> np.ndarray:
        """Frame t is the video frame at from_timestamp + timestamps[t]; every frame between the episode's
        from_timestamp and to_timestamp (v2.x: the whole file) must be one of them. Each frame is checked against
        the declared size before it is converted, and decoding stops at the first frame past the rows."""
        import av

        file, start, stop = e.videos[cam]
        path, size = self.root / file, self.frame_sizes[cam]
        where = f"{path}: episode {e.index}"
        checks.expansion(len(timestamps) * size[0] * size[1] * 3, path.stat().st_size, where)
        want = start + timestamps
        half = 0.5 / self.fps
        stop = np.inf if stop is None else stop
        times, frames = [], np.empty((len(want), *size, 3), np.uint8)
        try:
            with av.open(str(path)) as container:
                if not container.streams.video:
                    raise LeRobotFormatError(f"{path}: no video stream")
                stream = container.streams.video[0]
                if stream.codec_context.height and stream.codec_context.width:  # 0: known once decoded
                    checks.frame((stream.codec_context.height, stream.codec_context.width), size, where)
                stream.thread_type = "AUTO"
                if start > 0 and not stream.time_base:
                    raise LeRobotFormatError(f"{path}: a video stream without a time base")
                if start > 0:
                    container.seek(int(start / stream.time_base), stream=stream)  # the key frame before start
                for frame in container.decode(stream):
                    if frame.time is None:
                        raise LeRobotFormatError(f"{where}: a video frame without a timestamp")
                    t = float(frame.time)
                    if t < start - half:
                        continue
                    if t >= stop - half:
                        break
                    if len(times) == len(want):
                        raise LeRobotFormatError(f"{where}: more than {len(want)} video frames "
                                                 f"{_span(start, stop)}, but {len(want)} rows in {e.data_file}")
                    checks.frame((frame.height, frame.width), size, f"{where}: video frame {len(times)}")
                    frames[len(times)] = frame.to_ndarray(format="rgb24")
                    times.append(t)
        except LeRobotFormatError:
            raise
        except (av.FFmpegError, OSError, ValueError) as err:  # PyAV's errors, and pixel formats it cannot convert
            raise LeRobotFormatError(f"{path}: cannot be decoded ({_first_line(err)})") from err
        if len(times) != len(want):
            raise LeRobotFormatError(f"{where}: {len(times)} video frames {_span(start, stop)}, but {len(want)} rows "
                                     f"in {e.data_file}")
        late = np.flatnonzero(np.abs(np.asarray(times) - want) > TIMESTAMP_TOLERANCE_S)
        if len(late):
            t = int(late[0])
            raise LeRobotFormatError(f"{where}: frame {t} should be at {want[t]:.4f}s (from_timestamp + timestamp), "
                                     f"the video's is at {times[t]:.4f}s")
        return frames


def task_names(instructions: list[str], suite: str | None) -> dict[str, tuple[str, str] | None]:
    """instruction -> (LIBERO task name, "benchmark"), from the simulator package's task lists: the suite's when
    `suite` is a LIBERO suite (None: not one of its tasks, to be skipped), else all suites'. An instruction no
    task or several tasks have (libero_90 repeats a few across scenes) is named by its words joined with "_",
    which is the task name for the suites whose names carry no scene prefix: ("...", "instruction")."""
    from simulator.tasks import list_tasks

    suites = [suite] if suite in SUITES else list(SUITES)
    by_words = defaultdict(set)
    for s in suites:
        for task in list_tasks(s):
            by_words[_words(task.language)].add(task.name)
    out = {}
    for text in instructions:
        names = by_words.get(_words(text), set())
        if len(names) == 1:
            out[text] = (names.pop(), "benchmark")
        elif suite in SUITES and not names:
            out[text] = None
        else:
            out[text] = ("_".join(_words(text).split()), "instruction")
    return out


def _first_line(err: Exception) -> str:
    """pyarrow's and FFmpeg's messages can span lines (a schema dump); ours are one line."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def _words(text: str) -> str:
    return " ".join(text.lower().split())


def _one_task(tasks, where: str) -> str:
    if not isinstance(tasks, list) or len(tasks) != 1 or not isinstance(tasks[0], str) or not tasks[0].strip():
        raise LeRobotFormatError(f"{where}: tasks {tasks!r}; a LIBERO episode has exactly one instruction")
    return tasks[0]


def _span(start: float, stop: float) -> str:
    return "in the file" if stop == np.inf else f"from {start:.4f}s to {stop:.4f}s"


def _is_number(t) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t)


def _numbers(rows, column: str, where: str) -> np.ndarray:
    """A column of one number per row, as numpy (nulls refused)."""
    col = rows[column]
    if not _is_number(col.type) or col.null_count:
        raise LeRobotFormatError(f"{where}: {column}: a {col.type} column{' with nulls' if col.null_count else ''}, "
                                 f"expected one number per row")
    return col.to_numpy()


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise LeRobotFormatError(f"{path}: missing (not a LeRobot dataset)") from e
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise LeRobotFormatError(f"{path}: not JSON ({_first_line(e)})") from e
    except OSError as e:
        raise LeRobotFormatError(f"{path}: cannot be read ({_first_line(e)})") from e


def _read_table(path: Path, columns: list[str]):
    """`columns` of a parquet file as a pyarrow table, after its footer says they are there and that the file
    decodes to at most MAX_EXPANSION times its size (checks.expansion)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        file = pq.ParquetFile(path)
        meta = file.metadata
        missing = [c for c in columns if c not in file.schema_arrow.names]
        if missing:
            raise LeRobotFormatError(f"{path}: missing columns {missing}")
        decoded = sum(max(chunk.total_uncompressed_size, 8 * chunk.num_values)
                      for chunk in (meta.row_group(g).column(c) for g in range(meta.num_row_groups)
                                    for c in range(meta.num_columns)))
        checks.expansion(decoded, Path(path).stat().st_size, str(path))
        return file.read(columns=columns)
    except (pa.ArrowException, OSError) as e:  # damaged files, unsupported encodings
        raise LeRobotFormatError(f"{path}: cannot be read as parquet ({_first_line(e)})") from e
