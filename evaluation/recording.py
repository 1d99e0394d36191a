"""Per-episode recordings: an mp4 (both cameras upright, side by side, step and outcome drawn) and an MCAP
log (both cameras as foxglove.CompressedImage, executed actions, state, predicted chunks) for Foxglove.

Each file is written under a `.partial` name and renamed when the episode ends, so a crash never leaves a
recording that looks complete; a resumed run overwrites it.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Optional

import cv2
import imageio_ffmpeg
import numpy as np
from mcap.writer import Writer

from evaluation.results import Episode
from evaluation.workers import Observation
from pipeline.preprocess import upright
from simulator.protocol import IMAGE_CONVENTION

CONTROL_HZ = 20  # LIBERO's control frequency: playback speed and MCAP timestamps only
VIDEO_SCALE = 2  # 128 px frames are upscaled so the overlay text stays legible
OUTCOME_HOLD_S = 1.0  # the last frame, with the outcome, is held this long
OUTCOME_COLORS = {"success": (40, 200, 40), "failure": (230, 60, 40), "error": (240, 160, 0)}  # RGB


def _upright_views(obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    frames = upright(np.stack([obs["primary"], obs["wrist"]]), IMAGE_CONVENTION)
    return np.ascontiguousarray(frames[0]), np.ascontiguousarray(frames[1])


class VideoRecorder:
    def __init__(self, path: Path):
        self.path, self._partial = Path(path), Path(path).with_suffix(".partial.mp4")
        self._writer, self._last = None, None

    def record(self, step: int, obs: Observation, action: np.ndarray, chunk: Optional[np.ndarray]) -> None:
        self._write(self._frame(obs, f"step {step}"))

    def finish(self, step: int, obs: Optional[Observation], outcome: str) -> None:
        if obs is not None:
            self._last = self._frame(obs, f"step {step}")
        if self._last is not None:
            final = self._last.copy()
            h = final.shape[0]
            cv2.putText(final, outcome, (8, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.9, OUTCOME_COLORS[outcome], 2,
                        cv2.LINE_AA)
            for _ in range(round(OUTCOME_HOLD_S * CONTROL_HZ)):
                self._write(final)
        if self._writer is not None:
            self._writer.close()
            self._partial.replace(self.path)

    def _frame(self, obs: Observation, text: str) -> np.ndarray:
        frame = np.concatenate(_upright_views(obs), axis=1)
        frame = cv2.resize(frame, None, fx=VIDEO_SCALE, fy=VIDEO_SCALE, interpolation=cv2.INTER_NEAREST)
        cv2.putText(frame, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        return frame

    def _write(self, frame: np.ndarray) -> None:
        if self._writer is None:
            h, w = frame.shape[:2]
            self._writer = imageio_ffmpeg.write_frames(
                str(self._partial), (w, h), fps=CONTROL_HZ, codec="libx264", pix_fmt_out="yuv420p",
                macro_block_size=1, ffmpeg_log_level="error")
            self._writer.send(None)  # start the generator
        self._writer.send(np.ascontiguousarray(frame))
        self._last = frame


# foxglove.CompressedImage (JSON encoding: bytes as base64), as Foxglove's published JSON schema has it.
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
JSON_SCHEMAS = {
    "/action": {"title": "worlddit.Action", "type": "object",
                "properties": {"step": {"type": "integer"}, "action": _NUMBERS}},
    "/state": {"title": "worlddit.State", "type": "object",
               "properties": {"step": {"type": "integer"}, "ee": _NUMBERS, "gripper": _NUMBERS}},
    "/predicted_chunk": {"title": "worlddit.ActionChunk", "type": "object",
                         "properties": {"step": {"type": "integer"},
                                        "actions": {"type": "array", "items": _NUMBERS}}},
    "/outcome": {"title": "worlddit.Outcome", "type": "object",
                 "properties": {"step": {"type": "integer"}, "outcome": {"type": "string"}}},
}
CAMERA_TOPICS = {"primary": "/camera/primary", "wrist": "/camera/wrist"}


class McapRecorder:
    def __init__(self, path: Path, metadata: dict[str, str]):
        self.path, self._partial = Path(path), Path(path).with_suffix(".partial.mcap")
        self._file = open(self._partial, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="worlddit")
        self._writer.add_metadata("episode", metadata)
        image_schema = self._schema(COMPRESSED_IMAGE_SCHEMA)
        self._channels = {topic: self._writer.register_channel(topic, "json", image_schema)
                          for topic in CAMERA_TOPICS.values()}
        self._channels |= {topic: self._writer.register_channel(topic, "json", self._schema(schema))
                           for topic, schema in JSON_SCHEMAS.items()}

    def record(self, step: int, obs: Observation, action: np.ndarray, chunk: Optional[np.ndarray]) -> None:
        self._observation(step, obs)
        self._log("/action", step, {"step": step, "action": np.asarray(action).tolist()})
        if chunk is not None:
            self._log("/predicted_chunk", step, {"step": step, "actions": np.asarray(chunk).tolist()})

    def finish(self, step: int, obs: Optional[Observation], outcome: str) -> None:
        if obs is not None:
            self._observation(step, obs)
        self._log("/outcome", step, {"step": step, "outcome": outcome})
        self._writer.finish()
        self._file.close()
        self._partial.replace(self.path)

    def _observation(self, step: int, obs: Observation) -> None:
        sec, nsec = divmod(self._time_ns(step), 10**9)
        for (view, topic), image in zip(CAMERA_TOPICS.items(), _upright_views(obs)):
            _, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            self._log(topic, step, {"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": view,
                                    "data": base64.b64encode(jpeg.tobytes()).decode(), "format": "jpeg"})
        self._log("/state", step, {"step": step, "ee": obs["ee"].tolist(), "gripper": obs["gripper"].tolist()})

    def _schema(self, schema: dict) -> int:
        return self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())

    def _log(self, topic: str, step: int, message: dict) -> None:
        t = self._time_ns(step)
        self._writer.add_message(self._channels[topic], log_time=t, data=json.dumps(message).encode(),
                                 publish_time=t, sequence=step)

    @staticmethod
    def _time_ns(step: int) -> int:
        return step * 10**9 // CONTROL_HZ


def open_recorders(out_dir: Path, episode: Episode, video: bool, mcap: bool) -> list:
    """The recorders asked for, writing `videos/<stem>.mp4` and `mcap/<stem>.mcap` under out_dir."""
    recorders = []
    if video:
        (out_dir / "videos").mkdir(parents=True, exist_ok=True)
        recorders.append(VideoRecorder(out_dir / "videos" / f"{episode.stem}.mp4"))
    if mcap:
        (out_dir / "mcap").mkdir(parents=True, exist_ok=True)
        metadata = {"suite": episode.suite, "task": str(episode.task), "task_name": episode.task_name,
                    "instruction": episode.language, "init_index": str(episode.init_index)}
        recorders.append(McapRecorder(out_dir / "mcap" / f"{episode.stem}.mcap", metadata))
    return recorders
