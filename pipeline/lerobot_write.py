"""Writes LIBERO demos as a LeRobot dataset (v2.1 or v3.0; PNG frames in the parquet or mp4 video), the way the
hub's LIBERO sets were converted: both cameras rotated 180 degrees, `observation.state` = ee_states ||
gripper_states, the raw 7-dim action, no joint states. Tests and benchmarks make their LeRobot inputs with it
from raw HDF5 demos, so a LeRobot-sourced cache can be compared with the cache of the same demos' HDF5."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.preprocess import upright
from pipeline.sources import DemoArrays

CAMERAS = ("observation.images.image", "observation.images.wrist_image")


@dataclass(frozen=True)
class LeRobotLayout:
    version: str = "v3.0"  # "v2.1" or "v3.0"
    frames: str = "video"  # "video" (mp4) or "image" (PNG bytes in the parquet)
    codec: str = "libsvtav1"  # PyAV encoder of the videos: libsvtav1 (LeRobot's default) or libx264
    crf: int = 20
    fps: int = 10
    cameras: tuple[str, str] = CAMERAS


def write_lerobot_dataset(root: Path, episodes: list[tuple[str, DemoArrays, str]], layout: LeRobotLayout) -> Path:
    """`episodes`: (instruction, demo arrays, the frames' image convention) in episode-index order."""
    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    tasks = list(dict.fromkeys(text for text, _, _ in episodes))
    frames = [{cam: upright(x, conv) for cam, x in zip(layout.cameras, (d.agentview_rgb, d.eye_in_hand_rgb))}
              for _, d, conv in episodes]
    rows, start = [], 0
    for i, (text, demo, _) in enumerate(episodes):
        rows.append(_rows(i, start, tasks.index(text), demo, frames[i], layout))
        start += len(demo)
    shape = next(iter(frames[0].values())).shape[1:]
    info = {"codebase_version": layout.version, "robot_type": "panda", "fps": layout.fps,
            "total_episodes": len(episodes), "total_frames": start, "total_tasks": len(tasks), "chunks_size": 1000,
            "features": {**{cam: {"dtype": layout.frames, "shape": list(shape), "names": ["height", "width", "rgb"]}
                            for cam in layout.cameras},
                         "observation.state": {"dtype": "float32", "shape": [8], "names": None},
                         "action": {"dtype": "float32", "shape": [7], "names": None},
                         **{k: {"dtype": t, "shape": [1], "names": None} for k, t in
                            (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                             ("index", "int64"), ("task_index", "int64"))}}}
    write = _write_v3 if layout.version == "v3.0" else _write_v2
    write(root, info, episodes, tasks, frames, rows, layout)
    return root


def _rows(episode: int, start: int, task: int, demo: DemoArrays, frames: dict, layout: LeRobotLayout) -> dict:
    n = len(demo)
    out = {"observation.state": np.concatenate([demo.ee_states, demo.gripper_states], 1).astype(np.float32),
           "action": demo.actions.astype(np.float32), "timestamp": (np.arange(n) / layout.fps).astype(np.float32),
           "frame_index": np.arange(n), "episode_index": np.full(n, episode), "index": start + np.arange(n),
           "task_index": np.full(n, task)}
    if layout.frames == "image":
        import cv2

        for cam, x in frames.items():
            out[cam] = [{"bytes": cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes(), "path": None}
                        for f in x]
    return out


def _table(rows: list[dict]):
    import pyarrow as pa

    cols = {}
    for k in rows[0]:
        parts = [r[k] for r in rows]
        if isinstance(parts[0], list):  # images: LeRobot's struct<bytes, path>
            cols[k] = pa.array([x for p in parts for x in p], type=pa.struct([("bytes", pa.binary()),
                                                                             ("path", pa.string())]))
        elif parts[0].ndim == 2:
            cols[k] = pa.array(list(np.concatenate(parts)), type=pa.list_(pa.float32()))
        else:
            cols[k] = pa.array(np.concatenate(parts))
    return pa.table(cols)


def write_video(path: Path, frames: np.ndarray, layout: LeRobotLayout) -> None:
    """(N, H, W, 3) RGB frames -> mp4, yuv420p, frame n at n / fps, a key frame every 2 frames (as LeRobot)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(layout.codec, rate=layout.fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.options = {"crf": str(layout.crf), "g": "2"}
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
        container.mux(stream.encode())


def _write_v3(root: Path, info: dict, episodes, tasks, frames, rows, layout) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    info.update(data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    data = root / "data" / "chunk-000" / "file-000.parquet"
    data.parent.mkdir(parents=True)
    pq.write_table(_table(rows), data)
    meta = {"episode_index": [], "tasks": [], "length": [], "data/chunk_index": [], "data/file_index": [],
            "dataset_from_index": [], "dataset_to_index": []}
    start = 0
    for i, (text, demo, _) in enumerate(episodes):
        for k, v in (("episode_index", i), ("tasks", [text]), ("length", len(demo)), ("data/chunk_index", 0),
                     ("data/file_index", 0), ("dataset_from_index", start), ("dataset_to_index", start + len(demo))):
            meta[k].append(v)
        start += len(demo)
    if layout.frames == "video":
        for cam in layout.cameras:
            write_video(root / "videos" / cam / "chunk-000" / "file-000.mp4",
                        np.concatenate([f[cam] for f in frames]), layout)
            ends = np.cumsum([len(d) for _, d, _ in episodes]) / layout.fps
            meta.update({f"videos/{cam}/chunk_index": [0] * len(episodes),
                         f"videos/{cam}/file_index": [0] * len(episodes),
                         f"videos/{cam}/from_timestamp": [0.0, *ends[:-1]], f"videos/{cam}/to_timestamp": list(ends)})
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table(meta), path)
    pq.write_table(pa.table({"task": tasks, "task_index": np.arange(len(tasks))}), root / "meta" / "tasks.parquet")
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=1))


def _write_v2(root: Path, info: dict, episodes, tasks, frames, rows, layout) -> None:
    import pyarrow.parquet as pq

    info.update(data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    lines = []
    for i, (text, demo, _) in enumerate(episodes):
        fmt = {"episode_chunk": 0, "episode_index": i}
        data = root / info["data_path"].format(**fmt)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table([rows[i]]), data)
        if layout.frames == "video":
            for cam in layout.cameras:
                write_video(root / info["video_path"].format(**fmt, video_key=cam), frames[i][cam], layout)
        lines.append(json.dumps({"episode_index": i, "tasks": [text], "length": len(demo)}))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(tasks)))
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=1))
