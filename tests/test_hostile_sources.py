"""Hostile and broken dataset inputs, each a few KB, through the real `worlddit cache` command: every one ends in
exactly one `worlddit: error:` line naming its file and place (or, for the valid controls, in a cache), without a
traceback or a warning, with nothing created or changed outside --out, and with the command's peak memory bounded.

The command runs in one driver subprocess that imports the CLI once and forks a child per input (each child's
peak RSS is measured from its own start, /proc/self/clear_refs + VmHWM); one input also runs as a plain
`worlddit` process. The fuzzers call the readers in-process: a SourceFormatError or a valid result, nothing else.
docs/SECURITY.md lists what is refused and why."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import cache_args  # noqa: E402
from pipeline.lerobot_write import LeRobotLayout, write_lerobot_dataset, write_video  # noqa: E402
from pipeline.sources import SourceFormatError, checks  # noqa: E402
from pipeline.sources.lerobot import LeRobotSource  # noqa: E402
from pipeline.sources.libero_hdf5 import LiberoFile, LiberoSuite  # noqa: E402
from pipeline.synthetic import synthetic_demo, write_task  # noqa: E402

SIZE, LENGTHS = 32, (4, 5)  # frames of the inputs; two episodes
TASK_FILE = "TASK_0_pick_thing_0_demo.hdf5"
PEAK_ABOVE_START_MB = 300  # what one input may cost the command above its memory at the start
os.environ.setdefault("SVT_LOG", "1")


# ---- the valid inputs every case starts from ---------------------------------------------------------------
def hdf5_base(root: Path) -> Path:
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    write_task(root / TASK_FILE, [synthetic_demo(rng, n, SIZE) for n in LENGTHS], "pick up thing 0 and place it")
    return root


def regenerated_base(root: Path, raw: Path) -> Path:
    """openvla's layout: the same arrays, no attributes anywhere."""
    root.mkdir(parents=True)
    with h5py.File(raw / TASK_FILE, "r") as src, h5py.File(root / TASK_FILE, "w") as dst:
        for key in src["data"]:
            for name in ("actions", "obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/ee_states",
                         "obs/gripper_states", "obs/joint_states"):
                dst.create_dataset(f"data/{key}/{name}", data=src[f"data/{key}/{name}"][()])
    return root


def lerobot_base(root: Path, raw: Path, version: str, frames: str) -> Path:
    f = LiberoFile(raw / TASK_FILE)
    episodes = [(f.instruction, f.load(key), f.image_convention) for key in f.demo_keys]
    return write_lerobot_dataset(root, episodes, LeRobotLayout(version=version, frames=frames, codec="libx264"))


BASES = ("hdf5", "regen", "v3-png", "v3-video", "v2-png", "v2-video")


# ---- damage helpers ----------------------------------------------------------------------------------------
def h5(root: Path, fn):
    with h5py.File(root / TASK_FILE, "a") as f:
        fn(f)


def replace(group, name: str, **dataset):
    del group[name]
    return group.create_dataset(name, **dataset)


def outside_hdf5(out: Path) -> Path:
    out.mkdir(exist_ok=True)
    with h5py.File(out / "secret.hdf5", "w") as f:
        f["actions"] = np.full((4, 7), 0.25)
        f["demo/actions"] = np.full((5, 7), 0.25)
    return out / "secret.hdf5"


def external_storage(f, out: Path):
    out.mkdir(exist_ok=True)
    (out / "secret.bin").write_bytes(np.full((4, 7), 0.25).tobytes())
    del f["data/demo_0/actions"]
    f["data/demo_0"].create_dataset("actions", (4, 7), "f8", external=[(str(out / "secret.bin"), 0, 224)])


def virtual(f, out: Path):
    layout = h5py.VirtualLayout((4, 7), "f8")
    layout[:] = h5py.VirtualSource(str(outside_hdf5(out)), "actions", shape=(4, 7))
    del f["data/demo_0/actions"]
    f["data/demo_0"].create_virtual_dataset("actions", layout)


def info(root: Path, **changes):
    path = root / "meta" / "info.json"
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


def feature(root: Path, name: str, **changes):
    path = root / "meta" / "info.json"
    data = json.loads(path.read_text())
    data["features"][name].update(changes)
    path.write_text(json.dumps(data))


def data_file(root: Path) -> Path:
    return next((root / "data").rglob("*.parquet"))


def episodes_file(root: Path) -> Path:
    return root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"


def edit_table(path: Path, fn, keep_schema: bool = False):
    table = pq.read_table(path)
    columns = table.to_pydict()
    fn(columns)
    pq.write_table(pa.table(columns, schema=table.schema) if keep_schema else pa.table(columns), path)


def set_column(path: Path, name: str, values):
    edit_table(path, lambda c: c.__setitem__(name, values))


def set_cell(path: Path, name: str, row: int, value, keep_schema: bool = True):
    edit_table(path, lambda c: c[name].__setitem__(row, value), keep_schema)


def big_png(root: Path):
    import cv2

    blob = cv2.imencode(".png", np.zeros((4000, 4000, 3), np.uint8))[1].tobytes()
    set_cell(data_file(root), "observation.images.wrist_image", 0, {"bytes": blob, "path": None})


def ragged_state(root: Path):
    def fn(c):
        c["observation.state"][0] = [0.0] * 9
        c["observation.state"][1] = [0.0] * 7
    edit_table(data_file(root), fn, keep_schema=True)


def parquet_bomb(root: Path):
    """One more list column whose first row holds 3e7 zeros: a few KB on disk, its footer says 3e7 values."""
    path, n = data_file(root), 30_000_000
    table = pq.read_table(path)
    offsets = pa.array(np.array([0] + [n] * len(table), np.int32))
    pad = pa.ListArray.from_arrays(offsets, pa.array(np.zeros(n, np.int8)))
    pq.write_table(table.append_column("pad", pad), path, compression="zstd")


def hub_snapshot(root: Path):
    """A hub cache: snapshots/<rev>/ holds symlinks into blobs/ (outside the dataset root)."""
    data = root.parent / "hub"
    (data / "blobs").mkdir(parents=True)
    snapshot = data / "snapshots" / "0123abcd"
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        blob = data / "blobs" / hashlib.sha256(path.read_bytes()).hexdigest()
        shutil.copyfile(path, blob)
        link = snapshot / path.relative_to(root)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(blob)
    shutil.rmtree(root)
    snapshot.rename(root)


def audio_only(path: Path):
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=8000)
        for i in range(4):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 8000, i * 1024
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def video_file(root: Path, cam: str = "observation.images.image") -> Path:
    return min(p for p in (root / "videos").rglob("*.mp4") if cam in str(p))  # v2.1: episode 0's


def rename_camera(root: Path, new: str):
    old = "observation.images.wrist_image"
    path = root / "meta" / "info.json"
    data = json.loads(path.read_text())
    data["features"][new] = data["features"].pop(old)
    path.write_text(json.dumps(data))
    edit_table(episodes_file(root), lambda c: [c.__setitem__(k.replace(old, new), c.pop(k)) for k in list(c)
                                               if old in k])


# name: (base, damage(root, outside), extra cache arguments, the error line's substrings; None: a valid input)
CASES = {
    # ---- original HDF5: data from outside the file ----
    "hdf5 external link": ("hdf5", lambda r, o: h5(r, lambda f: (f["data/demo_0"].__delitem__("actions"),
                           f["data/demo_0"].__setitem__("actions", h5py.ExternalLink(str(outside_hdf5(o)),
                                                                                     "/actions")))),
                           (), [TASK_FILE, "data/demo_0/actions: an HDF5 external link"]),
    "hdf5 external group": ("hdf5", lambda r, o: h5(r, lambda f: (f["data"].__delitem__("demo_1"),
                            f["data"].__setitem__("demo_1", h5py.ExternalLink(str(outside_hdf5(o)), "/demo")))),
                            (), ["data/demo_1: an HDF5 external link"]),
    "hdf5 external storage": ("hdf5", lambda r, o: h5(r, lambda f: external_storage(f, o)), (),
                              ["data/demo_0/actions: external storage"]),
    "hdf5 virtual dataset": ("hdf5", lambda r, o: h5(r, lambda f: virtual(f, o)), (),
                             ["data/demo_0/actions: a virtual dataset"]),
    # ---- original HDF5: sizes declared past the limits (nothing allocated) ----
    "hdf5 declares 1e11 steps": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0"], "actions", shape=(10**11, 7), dtype="f8", chunks=(1024, 7))), (),
        ["data/demo_0/actions: 100000000000 is outside [1, 100000]"]),
    "hdf5 unwritten 4096px frames": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "agentview_rgb", shape=(4, 4096, 4096, 3), dtype="u1", chunks=(1, 256, 256, 3))), (),
        ["obs/agentview_rgb: declares 201326592 bytes but stores 0"]),
    "hdf5 zero-width frames": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "agentview_rgb", shape=(4, 0, SIZE, 3), dtype="u1")), (),
        ["obs/agentview_rgb: height: 0 is outside"]),
    # ---- original HDF5: values that would be cached wrong ----
    "hdf5 float64 1e300 action": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0"], "actions", data=np.full((4, 7), 1e300))), (),
        ["data/demo_0/actions: contains NaN or inf (or values beyond float32)"]),
    "hdf5 NaN state": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_1/obs"], "ee_states", data=np.full((5, 6), np.nan))), (), ["data/demo_1/obs/ee_states: contains"]),
    "hdf5 lengths differ": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "gripper_states", data=np.zeros((3, 2)))), (), ["data/demo_0: arrays of different"]),
    "hdf5 3-d actions": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0"], "actions", data=np.zeros((4, 7, 1)))), (), ["actions: shape (4, 7, 1), expected (T, 7)"]),
    "hdf5 compound actions": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0"], "actions", data=np.zeros((4, 7), [("a", "f4"), ("b", "i4")]))), (), ["actions: dtype"]),
    "hdf5 string states": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "ee_states", data=np.full((4, 6), b"x"))), (), ["obs/ee_states: dtype |S1"]),
    "hdf5 float frames": ("hdf5", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "eye_in_hand_rgb", data=np.zeros((4, SIZE, SIZE, 3), np.float32))), (),
        ["obs/eye_in_hand_rgb: dtype float32, expected uint8"]),
    # ---- original HDF5: structure and attributes ----
    "hdf5 data is a dataset": ("hdf5", lambda r, o: h5(r, lambda f: replace(f, "data", data=[1])), (),
                               ["data: expected a group"]),
    "hdf5 demo is a dataset": ("hdf5", lambda r, o: h5(r, lambda f: replace(f["data"], "demo_1", data=[1])), (),
                               ["data/demo_1: expected a group"]),
    "hdf5 no demos": ("hdf5", lambda r, o: h5(r, lambda f: [f["data"].__delitem__(k) for k in list(f["data"])]), (),
                      ["data: no demo_<i> groups"]),
    "hdf5 obs missing": ("hdf5", lambda r, o: h5(r, lambda f: f["data/demo_0"].__delitem__("obs")), (),
                         ["data/demo_0/obs: missing key"]),
    "hdf5 problem_info array": ("hdf5", lambda r, o: h5(r, lambda f: f["data"].attrs.__setitem__(
        "problem_info", np.arange(3))), (), ["attrs['problem_info']", "expected a string"]),
    "hdf5 problem_info JSON list": ("hdf5", lambda r, o: h5(r, lambda f: f["data"].attrs.__setitem__(
        "problem_info", "[1, 2]")), (), ["attrs['problem_info']: no language_instruction"]),
    "hdf5 instruction numbers": ("hdf5", lambda r, o: h5(r, lambda f: f["data"].attrs.__setitem__(
        "problem_info", json.dumps({"language_instruction": [1, 2]}))), (), ["expected text"]),
    "hdf5 convention array": ("hdf5", lambda r, o: h5(r, lambda f: f["data"].attrs.__setitem__(
        "macros_image_convention", np.arange(2))), (), ["attrs['macros_image_convention']", "expected a string"]),
    "hdf5 garbage": ("hdf5", lambda r, o: (r / TASK_FILE).write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 8),
                     (), [TASK_FILE, "cannot be read as HDF5"]),
    "hdf5 truncated": ("hdf5", lambda r, o: (r / TASK_FILE).write_bytes((r / TASK_FILE).read_bytes()[:30000]), (),
                       [TASK_FILE]),
    # ---- regenerated ("no_noops") HDF5 ----
    "regen valid": ("regen", lambda r, o: None, (), None),
    "regen external link frames": ("regen", lambda r, o: h5(r, lambda f: (
        f["data/demo_0/obs"].__delitem__("agentview_rgb"),
        f["data/demo_0/obs"].__setitem__("agentview_rgb", h5py.ExternalLink(str(outside_hdf5(o)), "/actions")))),
        (), ["obs/agentview_rgb: an HDF5 external link"]),
    "regen float64 1e39 state": ("regen", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_1/obs"], "ee_states", data=np.full((5, 6), 1e39))), (), ["ee_states: contains NaN or inf"]),
    "regen declares 1e6 frames": ("regen", lambda r, o: h5(r, lambda f: replace(
        f["data/demo_0/obs"], "eye_in_hand_rgb", shape=(10**6, SIZE, SIZE, 3), dtype="u1", chunks=(1, SIZE, SIZE, 3))),
        (), ["obs/eye_in_hand_rgb: 1000000 is outside [1, 100000]"]),
    # ---- LeRobot v3.0, PNG frames ----
    "v3-png valid": ("v3-png", lambda r, o: None, (), None),
    "v3-png hub snapshot of symlinks": ("v3-png", lambda r, o: hub_snapshot(r), (), None),
    "v3-png data_path ../": ("v3-png", lambda r, o: (shutil.copytree(r / "data", o / "data"), info(
        r, data_path="../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")), (),
        ["data_path", "leaves the dataset root"]),
    "v3-png data_path absolute": ("v3-png", lambda r, o: (shutil.copytree(r / "data", o / "data"), info(
        r, data_path=str(o / "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"))), (),
        ["leaves the dataset root"]),
    "v3-png template attribute": ("v3-png", lambda r, o: info(
        r, data_path="data/chunk-{chunk_index.real:03d}/file-{file_index:03d}.parquet"), (),
        ["info.json: data_path", "{chunk_index.real}; known fields"]),
    "v3-png template width": ("v3-png", lambda r, o: info(
        r, data_path="data/chunk-{chunk_index:>300000000}/file-{file_index:03d}.parquet"), (), ["of width at most 20"]),
    "v3-png template index": ("v3-png", lambda r, o: info(r, data_path="data/{0}/file.parquet"), (),
                              ["field {0}; known fields"]),
    "v3-png template unbalanced": ("v3-png", lambda r, o: info(r, data_path="data/{chunk_index"), (),
                                   ["info.json: data_path: template"]),
    "v3-png info.json a list": ("v3-png", lambda r, o: (r / "meta/info.json").write_text("[1, 2]"), (),
                                ["info.json: a JSON list, expected an object"]),
    "v3-png info.json garbage": ("v3-png", lambda r, o: (r / "meta/info.json").write_text("{not json"), (),
                                 ["info.json: not JSON"]),
    "v3-png fps NaN": ("v3-png", lambda r, o: info(r, fps=float("nan")), (), ["info.json: fps: nan"]),
    "v3-png fps 0": ("v3-png", lambda r, o: info(r, fps=0), (), ["info.json: fps: 0, expected a finite positive"]),
    "v3-png fps text": ("v3-png", lambda r, o: info(r, fps="10"), (), ["info.json: fps: '10'"]),
    "v3-png frame shape 1e5": ("v3-png", lambda r, o: feature(r, "observation.images.image", shape=[10**5, 10**5, 3]),
                               (), ["features['observation.images.image']['shape']: 100000 is outside"]),
    "v3-png state shape text": ("v3-png", lambda r, o: feature(r, "observation.state", shape="8"), (),
                                ["features['observation.state']['shape']: '8', expected a list"]),
    "v3-png ragged state rows": ("v3-png", lambda r, o: ragged_state(r), (),
                                 ["observation.state: frame 0 has 9 values, expected 8"]),
    "v3-png scalar state": ("v3-png", lambda r, o: set_column(data_file(r), "observation.state", [0.5] * 9), (),
                            ["observation.state: a double column, expected a list of 8 numbers"]),
    "v3-png float64 1e300 action": ("v3-png", lambda r, o: set_column(
        data_file(r), "action", [[1e300] * 7] * 9), (), ["action: contains NaN or inf (or values beyond float32)"]),
    "v3-png NaN timestamp": ("v3-png", lambda r, o: set_cell(data_file(r), "timestamp", 2, float("nan")), (),
                             ["timestamp: timestamps must be finite"]),
    "v3-png text frame_index": ("v3-png", lambda r, o: set_column(data_file(r), "frame_index",
                                                                  [str(i) for i in (*range(4), *range(5))]), (),
                                ["frame_index: a string column"]),
    "v3-png episode listed twice": ("v3-png", lambda r, o: edit_table(episodes_file(r), lambda c: [
        c[k].append(c[k][0]) for k in c] and c["tasks"].__setitem__(-1, ["another instruction"])), (),
        ["meta: episode_index 0 is listed twice"]),
    "v3-png dataset_to_index 1e15": ("v3-png", lambda r, o: set_cell(episodes_file(r), "dataset_to_index", 0, 10**15),
                                     (), ["row 0: dataset_from_index..dataset_to_index [0, 1000000000000000)"]),
    "v3-png float episode_index": ("v3-png", lambda r, o: set_column(episodes_file(r), "episode_index", [0.0, 1.0]),
                                   (), ["row 0: episode_index: 0.0 is not an integer"]),
    "v3-png negative length": ("v3-png", lambda r, o: set_cell(episodes_file(r), "length", 1, -3), (),
                               ["row 1: length: -3 is outside"]),
    "v3-png tasks text": ("v3-png", lambda r, o: set_column(episodes_file(r), "tasks", ["pick", "pick"]), (),
                          ["row 0: tasks 'pick'; a LIBERO episode has exactly one instruction"]),
    "v3-png 4000px PNG declared 32": ("v3-png", lambda r, o: big_png(r), (),
                                      ["frame 0: observation.images.wrist_image: a 4000x4000 frame, declared 32x32"]),
    "v3-png garbage PNG": ("v3-png", lambda r, o: set_cell(data_file(r), "observation.images.image", 1,
                                                           {"bytes": b"\x89PNG junk", "path": None}), (),
                           ["frame 1: observation.images.image: unreadable image"]),
    "v3-png garbage episodes parquet": ("v3-png", lambda r, o: episodes_file(r).write_bytes(b"PAR1" * 50), (),
                                        ["file-000.parquet: cannot be read as parquet"]),
    "v3-png garbage data parquet": ("v3-png", lambda r, o: data_file(r).write_bytes(b"PAR1 junk PAR1"), (),
                                    ["data/chunk-000/file-000.parquet: cannot be read as parquet"]),
    "v3-png parquet declaring 3e7 values": ("v3-png", lambda r, o: parquet_bomb(r), (), ["bytes but stores"]),
    # ---- LeRobot v3.0, video ----
    "v3-video valid": ("v3-video", lambda r, o: None, (), None),
    "v3-video video_path ../": ("v3-video", lambda r, o: info(r, video_path="../outside/{video_key}.mp4"), (),
                                ["video_path", "leaves the dataset root"]),
    "v3-video camera key ../": ("v3-video", lambda r, o: rename_camera(r, "../../outside/x"),
                                ("--camera-keys", "observation.images.image,../../outside/x"),
                                ["leaves the dataset root"]),
    "v3-video audio only": ("v3-video", lambda r, o: audio_only(video_file(r)), (), ["file-000.mp4: no video stream"]),
    "v3-video 256px frames declared 32": ("v3-video", lambda r, o: write_video(
        video_file(r), np.zeros((9, 256, 256, 3), np.uint8), LeRobotLayout(codec="libx264")), (),
        ["a 256x256 frame, declared 32x32"]),
    "v3-video NaN from_timestamp": ("v3-video", lambda r, o: set_cell(
        episodes_file(r), "videos/observation.images.image/from_timestamp", 1, float("nan")), (),
        ["row 1: videos/observation.images.image/from_timestamp: nan"]),
    "v3-video to before from": ("v3-video", lambda r, o: set_cell(
        episodes_file(r), "videos/observation.images.image/to_timestamp", 1, 0.1), (), ["is not after from_timestamp"]),
    "v3-video garbage mp4": ("v3-video", lambda r, o: video_file(r).write_bytes(b"\0\0\0\x18ftypmp42" + b"x" * 300),
                             (), ["file-000.mp4: cannot be decoded"]),
    # ---- LeRobot v2.1, PNG frames ----
    "v2-png valid": ("v2-png", lambda r, o: None, (), None),
    "v2-png episode listed twice": ("v2-png", lambda r, o: (r / "meta/episodes.jsonl").write_text(
        (r / "meta/episodes.jsonl").read_text() + json.dumps({"episode_index": 0, "tasks": ["other words"],
                                                              "length": 4}) + "\n"), (),
        ["meta: episode_index 0 is listed twice"]),
    "v2-png record a list": ("v2-png", lambda r, o: (r / "meta/episodes.jsonl").write_text("[0, 1]\n"), (),
                             ["episodes.jsonl: line 1: not an episode record"]),
    "v2-png length 1e300": ("v2-png", lambda r, o: (r / "meta/episodes.jsonl").write_text(
        json.dumps({"episode_index": 0, "tasks": ["pick"], "length": 1e300}) + "\n"), (),
        ["line 1: length: 1e+300 is not an integer"]),
    "v2-png chunks_size 0": ("v2-png", lambda r, o: info(r, chunks_size=0), (), ["chunks_size 0"]),
    "v2-png data_path ../ after the index": ("v2-png", lambda r, o: info(
        r, data_path="data/{episode_index:06d}/../../../outside/x.parquet"), (), ["leaves the dataset root"]),
    "v2-png episodes not UTF-8": ("v2-png", lambda r, o: (r / "meta/episodes.jsonl").write_bytes(b"\xff\xfe{}\n"),
                                  (), ["episodes.jsonl: cannot be read as text"]),
    # ---- LeRobot v2.1, video ----
    "v2-video valid": ("v2-video", lambda r, o: None, (), None),
    "v2-video 400 frames for 4 rows": ("v2-video", lambda r, o: write_video(
        video_file(r), np.zeros((400, SIZE, SIZE, 3), np.uint8), LeRobotLayout(codec="libx264")), (),
        ["more than 4 video frames in the file, but 4 rows"]),
    "v2-video video_path absolute": ("v2-video", lambda r, o: info(r, video_path="/etc/{video_key}.mp4"), (),
                                     ["leaves the dataset root"]),
}
PLAIN_PROCESS = "hdf5 external link"  # also run as a plain `worlddit` process


# ---- running the command -----------------------------------------------------------------------------------
def tree(root: Path) -> dict[str, str]:
    """Every entry under `root` but out/: file -> sha256, link -> its target, folder -> 'dir'."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if rel == "out" or rel.startswith("out/"):
            continue
        out[rel] = (f"-> {os.readlink(path)}" if path.is_symlink() else "dir" if path.is_dir()
                    else hashlib.sha256(path.read_bytes()).hexdigest())
    return out


def _rss_kb(field: str) -> int:
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith(field + ":"))
    return int(line.split()[1])


def drive(spec_path: str) -> None:
    """The driver subprocess: import the CLI once, then fork one child per case that runs it as `worlddit`
    would, with its stdout/stderr in files and its peak memory above its start measured."""
    import traceback

    from cli import app
    from pipeline import build, encoders, shard_runner  # noqa: F401  (what the command imports when it runs)
    from pipeline.sources.lerobot import task_names

    spec = json.loads(Path(spec_path).read_text())
    task_names([], None)  # the simulator's task lists
    encoders.load_text_encoder(spec["warm"]["text"])  # transformers' lazy imports: most of a build's start
    encoders.load_image_encoder("vit_micro_patch16_224", Path(spec["warm"]["image"]))
    results = {}
    for name, case in spec["cases"].items():
        log = Path(case["log"])
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                os.chdir(case["cwd"])
                for fd, suffix in ((1, "out"), (2, "err")):
                    os.dup2(os.open(f"{log}.{suffix}", os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
                Path("/proc/self/clear_refs").write_text("5")  # the peak counts from here
                start = _rss_kb("VmRSS")
                try:
                    app(case["argv"], prog_name="worlddit")
                    code = 0
                except SystemExit as e:
                    code = e.code if isinstance(e.code, int) else int(e.code is not None)
                except BaseException:  # what Python would print for an uncaught exception
                    traceback.print_exc()
                Path(f"{log}.peak").write_text(str(_rss_kb("VmHWM") - start))
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        results[name] = {"code": os.waitstatus_to_exitcode(status), "stdout": Path(f"{log}.out").read_text(),
                         "stderr": Path(f"{log}.err").read_text(),
                         "peak_mb": int(Path(f"{log}.peak").read_text()) / 1024 if Path(f"{log}.peak").exists()
                         else None}
    Path(spec_path).with_suffix(".results.json").write_text(json.dumps(results))


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "SVT_LOG": "1"}


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bases")
    raw = hdf5_base(root / "hdf5")
    out = {"hdf5": raw, "regen": regenerated_base(root / "regen", raw)}
    for name in BASES[2:]:
        version, frames = name.split("-")
        out[name] = lerobot_base(root / name, raw, {"v3": "v3.0", "v2": "v2.1"}[version],
                                 {"png": "image", "video": "video"}[frames])
    return out


@pytest.fixture(scope="module")
def outcomes(bases, tiny_encoders, tmp_path_factory) -> dict:
    """Every case built, snapshotted, run through the command; name -> (result, case dir, tree before)."""
    root, logs = tmp_path_factory.mktemp("cases"), tmp_path_factory.mktemp("logs")
    spec, before = {}, {}
    for i, (name, (base, damage, extra, _)) in enumerate(CASES.items()):
        case = root / f"case{i:02d}"
        data = case / "data"
        shutil.copytree(bases[base], data, symlinks=True)
        (case / "outside").mkdir()
        (case / "outside" / "keep.txt").write_text("a file the command must not touch")
        damage(data, case / "outside")
        before[name] = tree(case)
        spec[name] = {"argv": cache_args(data, case / "out", tiny_encoders, *extra), "cwd": str(case),
                      "log": str(logs / f"case{i:02d}")}
    spec_path = logs / "spec.json"
    spec_path.write_text(json.dumps({"cases": spec, "warm": {k: str(v) for k, v in tiny_encoders.items()}}))
    subprocess.run([sys.executable, __file__, str(spec_path)], check=True, env=_env(), cwd=root, timeout=1800)
    results = json.loads(spec_path.with_suffix(".results.json").read_text())
    return {name: (results[name], root / f"case{i:02d}", before[name]) for i, name in enumerate(CASES)}


def assert_clean_outcome(name: str, result: dict, case: Path, before: dict) -> None:
    expect = CASES[name][3]
    errors = [line for line in result["stderr"].splitlines() if line.startswith("worlddit: error:")]
    assert "Traceback" not in result["stderr"], result["stderr"]
    assert not [line for line in result["stderr"].splitlines() if "Warning:" in line], result["stderr"]
    if expect is None:
        assert result["code"] == 0 and not errors, result["stderr"]
        assert (case / "out" / "manifest.json").is_file()
    else:
        assert result["code"] == 1 and len(errors) == 1, result["stderr"]
        assert all(part in errors[0] for part in expect), (errors[0], expect)
        assert not (case / "out" / "manifest.json").exists()
    assert tree(case) == before, "something outside --out was created or changed"


@pytest.mark.parametrize("name", list(CASES))
def test_each_input_ends_in_one_line_or_a_cache(name, outcomes):
    result, case, before = outcomes[name]
    assert_clean_outcome(name, result, case, before)
    assert result["peak_mb"] is not None and result["peak_mb"] < PEAK_ABOVE_START_MB, result["peak_mb"]


def test_suite_counts(outcomes):
    """The numbers docs/SECURITY.md quotes: inputs tried, how many ended cleanly, the worst peak memory."""
    peaks = {name: r["peak_mb"] for name, (r, _, _) in outcomes.items()}
    worst = max(peaks, key=lambda n: peaks[n])
    print(f"\n[hostile sources] {len(CASES)} inputs, {sum(CASES[n][3] is not None for n in CASES)} refused, "
          f"{sum(CASES[n][3] is None for n in CASES)} valid; worst peak {peaks[worst]:.0f} MB above start ({worst})")
    assert len(CASES) >= 40


# Runs a command and prints its peak RSS in kB. A child forked straight from the test process would report the
# test process's own resident memory as its peak (Linux keeps the high-water mark across exec), so the command
# is started from this small interpreter instead.
PEAK_RSS_WRAPPER = """
import os, subprocess, sys
child = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)
_, status, usage = os.wait4(child.pid, 0)
print(usage.ru_maxrss)
sys.exit(os.waitstatus_to_exitcode(status))
"""


def test_a_plain_worlddit_process_behaves_like_the_driven_one(outcomes, tiny_encoders, tmp_path):
    _, case, before = outcomes[PLAIN_PROCESS]
    argv = cache_args(case / "data", case / "out", tiny_encoders, *CASES[PLAIN_PROCESS][2])
    worlddit = Path(sys.executable).parent / "worlddit"
    result = subprocess.run([sys.executable, "-c", PEAK_RSS_WRAPPER, str(worlddit), *argv], capture_output=True,
                            text=True, env=_env(), cwd=case, timeout=300)
    assert_clean_outcome(PLAIN_PROCESS, {"code": result.returncode, "stderr": result.stderr}, case, before)
    peak_mb = int(result.stdout.split()[-1]) / 1024
    assert peak_mb < 2048, peak_mb  # the whole process, imports included


# ---- fuzzers: the readers in-process, SourceFormatError or a valid result ------------------------------------
def assert_valid(demo) -> None:
    n = len(demo.actions)
    assert 1 <= n <= checks.MAX_STEPS
    for name, dim in checks.VECTOR_DIMS.items():
        x = getattr(demo, name)
        assert x.dtype == np.float32 and x.shape == (n, dim) and np.isfinite(x).all(), name
    for name in checks.FRAME_ARRAYS:
        x = getattr(demo, name)
        assert x.dtype == np.uint8 and x.ndim == 4 and len(x) == n and x.shape[3] == 3, name


def read_all(source_of) -> str:
    """'valid' or 'refused'; any other exception fails the fuzzer."""
    try:
        source = source_of()
        for ref in source.episodes():
            assert source.length(ref) >= 1
            assert_valid(source.load(ref))
        return "valid"
    except SourceFormatError:
        return "refused"


def test_fuzz_lerobot_metadata(bases, tmp_path):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    root, seen = shutil.copytree(bases["v2-png"], tmp_path / "set"), set()
    info0 = json.loads((root / "meta/info.json").read_text())
    records0 = [json.loads(line) for line in (root / "meta/episodes.jsonl").read_text().splitlines()]
    keep = st.just("KEEP")
    weird = st.one_of(st.none(), st.booleans(), st.integers(-3, 10**16), st.floats(allow_nan=True),
                      st.text(max_size=4), st.lists(st.integers(-1, 9), max_size=3))
    templates = st.sampled_from(["data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                                 "../data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                                 "/data/{episode_index}", "data/{episode_index:>99}", "data/{x}", "{0}", "{",
                                 "data/{episode_index.real}", "data/chunk-000/episode_{episode_index:06d}.parquet"])
    changes = st.fixed_dictionaries({
        "fps": st.one_of(keep, weird), "codebase_version": st.one_of(keep, st.sampled_from(["v2.0", "v3.0", "x"])),
        "data_path": st.one_of(keep, templates, st.text(max_size=12)), "chunks_size": st.one_of(keep, weird),
        "state_shape": st.one_of(keep, weird), "image_shape": st.one_of(keep, weird, st.lists(
            st.integers(0, 5000), min_size=3, max_size=3)),
        "records": st.lists(st.fixed_dictionaries({"episode_index": st.one_of(keep, weird),
                                                   "length": st.one_of(keep, weird, st.integers(0, 6)),
                                                   "tasks": st.one_of(keep, weird, st.lists(st.text(max_size=5)))}),
                            min_size=0, max_size=3)})

    @settings(max_examples=200, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(changes)
    def check(c):
        info = json.loads(json.dumps(info0))
        for key in ("fps", "codebase_version", "data_path", "chunks_size"):
            if c[key] != "KEEP":
                info[key] = c[key]
        for key, feature_name in (("state_shape", "observation.state"), ("image_shape", "observation.images.image")):
            if c[key] != "KEEP":
                info["features"][feature_name]["shape"] = c[key]
        records = [dict(r) for r in records0]
        for i, r in enumerate(c["records"]):
            target = records[i] if i < len(records) else records.append(dict(records0[0])) or records[-1]
            target.update({k: v for k, v in r.items() if v != "KEEP"})
        (root / "meta/info.json").write_text(json.dumps(info))
        (root / "meta/episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        seen.add(read_all(lambda: LeRobotSource(root)))

    check()
    assert seen == {"valid", "refused"}  # both outcomes exercised


HDF5_DAMAGE = ["none", "missing", "shape", "dtype", "nan", "huge", "short", "group", "external", "empty", "3d"]


def test_fuzz_hdf5_layout(bases, tmp_path):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    paths = {"actions": "actions", **{k: f"obs/{k}" for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_states",
                                                               "gripper_states", "joint_states")}}
    layout = st.fixed_dictionaries({
        "arrays": st.dictionaries(st.sampled_from(sorted(paths)), st.sampled_from(HDF5_DAMAGE), max_size=3),
        "attrs": st.sampled_from(["keep", "none", "bad convention", "array info", "list info"]),
        "demo": st.sampled_from(["demo_0", "demo_1"])})
    outside, root, seen = outside_hdf5(tmp_path / "outside"), tmp_path / "suite", set()

    @settings(max_examples=200, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(layout)
    def check(c):
        shutil.rmtree(root, ignore_errors=True)
        shutil.copytree(bases["hdf5"], root)
        with h5py.File(root / TASK_FILE, "a") as f:
            group = f[f"data/{c['demo']}"]
            n = len(group["actions"])
            for name, damage in c["arrays"].items():
                parent, key = (group, name) if name == "actions" else (group["obs"], name)
                shape = group[paths[name]].shape
                del parent[key]
                make = {"none": lambda: parent.create_dataset(key, data=np.zeros(shape, np.uint8 if len(shape) == 4
                                                                                  else np.float64)),
                        "missing": lambda: None,
                        "shape": lambda: parent.create_dataset(key, data=np.zeros((n, 5))),
                        "dtype": lambda: parent.create_dataset(key, data=np.full(shape, b"x")),
                        "nan": lambda: parent.create_dataset(key, data=np.full(shape, np.nan if len(shape) == 2
                                                                               else 0, np.float64)),
                        "huge": lambda: parent.create_dataset(key, shape=(10**9, *shape[1:]), dtype="f8",
                                                              chunks=(64, *shape[1:])),
                        "short": lambda: parent.create_dataset(key, data=np.zeros((n - 1, *shape[1:]))),
                        "group": lambda: parent.create_group(key),
                        "external": lambda: parent.__setitem__(key, h5py.ExternalLink(str(outside), "/actions")),
                        "empty": lambda: parent.create_dataset(key, data=np.zeros((0, *shape[1:]))),
                        "3d": lambda: parent.create_dataset(key, data=np.zeros((n, 7, 1)))}[damage]
                make()
            attrs = f["data"].attrs
            if c["attrs"] == "none":
                for k in list(attrs):
                    del attrs[k]
            elif c["attrs"] == "bad convention":
                attrs["macros_image_convention"] = "sideways"
            elif c["attrs"] == "array info":
                attrs["problem_info"] = np.arange(4)
            elif c["attrs"] == "list info":
                attrs["problem_info"] = "[]"
        seen.add(read_all(lambda: LiberoSuite(root)))

    check()
    assert seen == {"valid", "refused"}


if __name__ == "__main__":
    drive(sys.argv[1])
