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

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.sources import DemoArrays, EpisodeRef, SourceFormatError, SourceTask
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


class LeRobotFormatError(SourceFormatError):
    """A LeRobot dataset this reader cannot use; the message names the file and the episode, frame or key."""


@dataclass(frozen=True)
class _Episode:
    index: int
    instruction: str
    length: int
    data_file: str  # relative to the dataset root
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
        self.version = info.get("codebase_version")
        if self.version not in VERSIONS:
            raise LeRobotFormatError(f"{self.info_path}: codebase_version {self.version!r}; this reader knows "
                                     f"LeRobot {', '.join(VERSIONS)}")
        try:
            self.fps, self.features = float(info["fps"]), dict(info["features"])
        except (KeyError, TypeError, ValueError) as e:
            raise LeRobotFormatError(f"{self.info_path}: no usable 'fps' and 'features' ({e})") from e
        self.cameras = self._cameras(camera_keys)
        self.state_key = self._feature(STATE_KEYS, 8, "state (ee_states || gripper_states)")
        self.action_key = self._feature(ACTION_KEYS, 7, "action")
        self.joint_key = next((k for k in JOINT_KEYS if _shape(self.features.get(k)) == (7,)), None)
        self._meta_files: list[Path] = []  # the episode metadata read, for files()
        self._table: tuple | None = None  # (file, columns, pyarrow table): the last data file read
        self._check_paths(info)
        found = self._v2_episodes(info) if self.version.startswith("v2") else self._v3_episodes(info)
        self._select(found, suite)

    # ---- metadata --------------------------------------------------------------------------------------
    def _cameras(self, override: tuple[str, str] | None) -> tuple[str, str]:
        images = [k for k, f in self.features.items() if isinstance(f, dict) and f.get("dtype") in ("image", "video")]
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

    def _feature(self, names: tuple[str, ...], dim: int, what: str) -> str:
        for name in names:
            if name in self.features:
                if _shape(self.features[name]) != (dim,):
                    raise LeRobotFormatError(f"{self.info_path}: features[{name!r}] has shape "
                                             f"{_shape(self.features[name])}, expected ({dim},) for the {what}")
                return name
        raise LeRobotFormatError(f"{self.info_path}: no {what} feature (tried {', '.join(names)})")

    def _check_paths(self, info: dict) -> None:
        """The file-name templates (and v2's chunk size) the episode records are resolved with."""
        needed = ["data_path"] + (["video_path"] if any(self.features[c]["dtype"] == "video"
                                                         for c in self.cameras) else [])
        missing = [k for k in needed if not isinstance(info.get(k), str)]
        if missing:
            raise LeRobotFormatError(f"{self.info_path}: no {' or '.join(map(repr, missing))} (the file-name "
                                     f"templates of the dataset's parquet and video files)")
        if self.version.startswith("v2") and not (isinstance(info.get("chunks_size", 1000), int)
                                                   and info.get("chunks_size", 1000) > 0):
            raise LeRobotFormatError(f"{self.info_path}: chunks_size {info['chunks_size']!r}, expected a positive "
                                     f"integer")

    def _v2_episodes(self, info: dict) -> list[_Episode]:
        path = self.root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: missing (a LeRobot {self.version} dataset lists its episodes there)")
        self._meta_files.append(path)
        out = []
        for line_no, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                index, tasks, length = int(rec["episode_index"]), list(rec["tasks"]), int(rec["length"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise LeRobotFormatError(f"{path}: line {line_no}: not an episode record ({e})") from e
            chunk = index // int(info.get("chunks_size", 1000))
            fmt = {"episode_chunk": chunk, "episode_index": index}
            videos = {cam: (info["video_path"].format(**fmt, video_key=cam), 0.0, None)
                      for cam in self.cameras if self.features[cam]["dtype"] == "video"}
            out.append(_Episode(index, _one_task(tasks, f"{path}: line {line_no}"), length,
                                info["data_path"].format(**fmt), None, videos))
        return out

    def _v3_episodes(self, info: dict) -> list[_Episode]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(f"{self.root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet (a LeRobot "
                                     f"v3.0 dataset lists its episodes there)")
        video_cams = [cam for cam in self.cameras if self.features[cam]["dtype"] == "video"]
        need = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", *(f"videos/{cam}/{c}" for cam in video_cams
                                      for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))]
        self._meta_files += files
        out = []
        for path in files:
            t = _read_parquet(path, need)
            for i in range(len(t["episode_index"])):
                r = {c: t[c][i] for c in need}
                videos = {cam: (info["video_path"].format(video_key=cam,
                                                          chunk_index=int(r[f"videos/{cam}/chunk_index"]),
                                                          file_index=int(r[f"videos/{cam}/file_index"])),
                                float(r[f"videos/{cam}/from_timestamp"]), float(r[f"videos/{cam}/to_timestamp"]))
                          for cam in video_cams}
                data = info["data_path"].format(chunk_index=int(r["data/chunk_index"]),
                                                file_index=int(r["data/file_index"]))
                out.append(_Episode(int(r["episode_index"]), _one_task(list(r["tasks"]), f"{path}: row {i}"),
                                    int(r["length"]), data, (int(r["dataset_from_index"]), int(r["dataset_to_index"])),
                                    videos))
        return out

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
    def actions(self, ep: EpisodeRef) -> np.ndarray:
        e = self._episodes[ep.key]
        return self._vectors(e, self._rows(e, [self.action_key]), self.action_key, 7)

    def load(self, ep: EpisodeRef) -> DemoArrays:
        e = self._episodes[ep.key]
        image_cams = [cam for cam in self.cameras if self.features[cam]["dtype"] == "image"]
        extra = [self.joint_key] if self.joint_key else []
        rows = self._rows(e, [self.state_key, self.action_key, "timestamp", *extra, *image_cams])
        state = self._vectors(e, rows, self.state_key, 8)
        timestamps = rows["timestamp"].to_numpy().astype(np.float64)
        frames = [self._images(e, rows, cam) if cam in image_cams else self._video(e, cam, timestamps)
                  for cam in self.cameras]
        joints = self._vectors(e, rows, self.joint_key, 7) if self.joint_key else np.zeros((e.length, 7), np.float32)
        return DemoArrays(agentview_rgb=frames[0], eye_in_hand_rgb=frames[1], ee_states=state[:, :6],
                          gripper_states=state[:, 6:], joint_states=joints,
                          actions=self._vectors(e, rows, self.action_key, 7))

    def _rows(self, e: _Episode, columns: list[str]):
        """The episode's rows of its data file, in frame order, checked against the episode metadata."""
        import pyarrow.compute as pc

        path = self.root / e.data_file
        wanted = ["episode_index", "frame_index", *(["index"] if e.rows else []), *columns]
        if self._table is None or self._table[:2] != (path, wanted):
            import pyarrow.parquet as pq

            try:
                table = pq.read_table(path, columns=wanted)
            except Exception as err:  # pyarrow raises several types for missing columns and damaged files
                raise LeRobotFormatError(f"{path}: cannot read columns {wanted} ({_first_line(err)})") from err
            self._table = (path, wanted, table)
        table = self._table[2]
        rows = table.filter(pc.equal(table["episode_index"], e.index)).sort_by("frame_index")
        if rows.num_rows != e.length:
            raise LeRobotFormatError(f"{path}: episode {e.index}: {rows.num_rows} rows, but the episode metadata "
                                     f"says length {e.length}")
        frame_index = rows["frame_index"].to_numpy()
        if not np.array_equal(frame_index, np.arange(e.length)):
            raise LeRobotFormatError(f"{path}: episode {e.index}: frame_index is not 0..{e.length - 1}")
        if e.rows and not np.array_equal(rows["index"].to_numpy(), np.arange(*e.rows)):
            raise LeRobotFormatError(f"{path}: episode {e.index}: rows' index is not dataset_from_index.."
                                     f"dataset_to_index {list(e.rows)} of the episode metadata")
        return rows

    def _vectors(self, e: _Episode, rows, key: str, dim: int) -> np.ndarray:
        col = rows[key].combine_chunks()
        values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        where = f"{self.root / e.data_file}: episode {e.index}: {key}"
        if values.size != rows.num_rows * dim:
            raise LeRobotFormatError(f"{where}: {values.size} values for {rows.num_rows} rows, expected {dim} per row")
        if not np.isfinite(values).all():
            raise LeRobotFormatError(f"{where}: contains NaN or inf")
        return values.reshape(rows.num_rows, dim)

    def _images(self, e: _Episode, rows, cam: str) -> np.ndarray:
        """PNG (or any image) bytes stored in the parquet's struct<bytes, path> column, decoded to RGB."""
        import cv2

        col = rows[cam].combine_chunks()
        if not hasattr(col, "field"):
            raise LeRobotFormatError(f"{self.root / e.data_file}: {cam}: a {col.type} column, expected LeRobot's "
                                     f"image struct<bytes, path>")
        blobs = col.field("bytes").to_pylist()
        out = []
        for t, blob in enumerate(blobs):
            image = None if blob is None else cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise LeRobotFormatError(f"{self.root / e.data_file}: episode {e.index} frame {t}: {cam}: "
                                         f"{'no image bytes' if blob is None else 'unreadable image'}")
            out.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
        return _stack(out, f"{self.root / e.data_file}: episode {e.index}: {cam}")

    def _video(self, e: _Episode, cam: str, timestamps: np.ndarray) -> np.ndarray:
        """Frame t is the video frame at from_timestamp + timestamps[t]; every frame between the episode's
        from_timestamp and to_timestamp (v2.x: the whole file) must be one of them."""
        import av

        file, start, stop = e.videos[cam]
        path = self.root / file
        want = start + timestamps
        half = 0.5 / self.fps
        stop = np.inf if stop is None else stop
        times, frames = [], []
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                if start > 0:
                    container.seek(int(start / stream.time_base), stream=stream)  # the key frame before start
                for frame in container.decode(stream):
                    t = float(frame.time)
                    if t < start - half:
                        continue
                    if t >= stop - half:
                        break
                    times.append(t)
                    frames.append(frame.to_ndarray(format="rgb24"))
        except av.FFmpegError as err:
            raise LeRobotFormatError(f"{path}: cannot be decoded ({_first_line(err)})") from err
        where = f"{path}: episode {e.index}"
        if len(times) != len(want):
            span = "in the file" if stop == np.inf else f"from {start:.4f}s to {stop:.4f}s"
            raise LeRobotFormatError(f"{where}: {len(times)} video frames {span}, but {len(want)} rows in "
                                     f"{e.data_file}")
        late = np.flatnonzero(np.abs(np.asarray(times) - want) > TIMESTAMP_TOLERANCE_S)
        if len(late):
            t = int(late[0])
            raise LeRobotFormatError(f"{where}: frame {t} should be at {want[t]:.4f}s (from_timestamp + timestamp), "
                                     f"the video's is at {times[t]:.4f}s")
        return _stack(frames, f"{where}: {cam}")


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


def _one_task(tasks: list, where: str) -> str:
    if len(tasks) != 1 or not isinstance(tasks[0], str):
        raise LeRobotFormatError(f"{where}: tasks {tasks!r}; a LIBERO episode has exactly one instruction")
    return tasks[0]


def _shape(feature) -> tuple | None:
    return tuple(feature["shape"]) if isinstance(feature, dict) and "shape" in feature else None


def _stack(frames: list[np.ndarray], where: str) -> np.ndarray:
    shapes = {f.shape for f in frames}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
        raise LeRobotFormatError(f"{where}: frames of shapes {sorted(shapes)}, expected one (H, W, 3)")
    return np.stack(frames)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise LeRobotFormatError(f"{path}: missing (not a LeRobot dataset)") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"{path}: not JSON ({_first_line(e)})") from e


def _read_parquet(path: Path, columns: list[str]) -> dict:
    """`columns` of a parquet file as Python lists (an episodes table: small, read once)."""
    import pyarrow.parquet as pq

    try:
        names = pq.read_schema(path).names
        table = pq.read_table(path, columns=[c for c in columns if c in names])
    except Exception as e:  # pyarrow raises several types for damaged files
        raise LeRobotFormatError(f"{path}: cannot be read as parquet ({_first_line(e)})") from e
    missing = [c for c in columns if c not in names]
    if missing:
        raise LeRobotFormatError(f"{path}: missing columns {missing}")
    return {name: table.column(name).to_pylist() for name in columns}
