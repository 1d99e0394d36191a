"""Datasets written by LeRobot's own writer (LeRobotDataset.create / add_frame / save_episode / finalize, v3.0)
go through `worlddit cache` as they are: PNG frames give exactly the cache of the raw HDF5 they were made from;
video frames give exactly the cache of the frames LeRobot itself decodes from that video."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from typer.testing import CliRunner

from cache_schemas import open_cache
from cli import app
from pipeline.synthetic import synthetic_demo, write_task
from simulator import list_tasks

LENGTHS = [[9, 8], [10]]  # demos of two libero_spatial tasks
SIZE, FPS = 64, 20
CAMERAS = {"observation.images.image": "agentview_rgb", "observation.images.wrist_image": "eye_in_hand_rgb"}
ARRAYS = ("image_tokens/primary", "image_tokens/wrist", "rgb_target/primary", "rgb_target/wrist", "state/ee",
          "state/gripper", "action")


@pytest.fixture(scope="module")
def demos() -> list[tuple[str, list]]:
    """(task, demos) of two libero_spatial tasks; raw frames upside down, as LIBERO stores them."""
    rng = np.random.default_rng(0)
    return [(task, [synthetic_demo(rng, n, SIZE) for n in lengths])
            for task, lengths in zip(list_tasks("libero_spatial"), LENGTHS)]


def write_raw(root: Path, demos) -> Path:
    root.mkdir(parents=True)
    for task, task_demos in demos:
        write_task(root / f"{task.name}_demo.hdf5", task_demos, task.language)
    return root


def write_lerobot(root: Path, demos, video: bool) -> Path:
    """The demos through LeRobot's writer, frames upright (as LeRobot's LIBERO sets hold them)."""
    image = {"dtype": "video" if video else "image", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channel"]}
    features = {**{key: image for key in CAMERAS}, "observation.state": {"dtype": "float32", "shape": (8,),
                                                                        "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None}}
    dataset = LeRobotDataset.create(repo_id="local/worlddit_test", fps=FPS, features=features, root=root,
                                    use_videos=video)
    for task, task_demos in demos:
        for demo in task_demos:
            state = np.concatenate([demo.ee_states, demo.gripper_states], axis=1).astype(np.float32)
            for t in range(len(demo.actions)):
                dataset.add_frame({**{key: getattr(demo, name)[t][::-1, ::-1].copy() for key, name in CAMERAS.items()},
                                   "observation.state": state[t], "action": demo.actions[t].astype(np.float32),
                                   "task": task.language})
            dataset.save_episode(parallel_encoding=False)  # no fork of this multi-threaded process
    dataset.finalize()
    return root


def lerobot_decoded(root: Path, demos) -> list:
    """The demos with their frames as LeRobot decodes them from its video (turned back upside down)."""
    dataset = LeRobotDataset("local/worlddit_test", root=root)
    out, index = [], 0
    for task, task_demos in demos:
        decoded = []
        for demo in task_demos:
            frames = {name: [] for name in CAMERAS.values()}
            for _ in range(len(demo.actions)):
                item = dataset[index]
                for key, name in CAMERAS.items():
                    pixels = (item[key].numpy() * 255).round().clip(0, 255).astype(np.uint8)
                    frames[name].append(pixels.transpose(1, 2, 0)[::-1, ::-1])
                index += 1
            decoded.append(replace(demo, **{name: np.stack(f) for name, f in frames.items()}))
        out.append((task, decoded))
    assert index == len(dataset)
    return out


def cached(source: Path, out: Path, enc: dict):
    result = CliRunner().invoke(app, [
        "cache", str(source), "--suite", "custom", "--out", str(out), "--image-encoder", "vit_micro_patch16_224",
        "--image-weights", str(enc["image"]), "--text-encoder", str(enc["text"]), "--device", "cpu",
        "--dtype", "float32", "--val-fraction", "0"])
    assert result.exit_code == 0, result.output
    return open_cache(out)


def assert_same_cache(got, want) -> None:
    assert list(got.episodes["length"]) == list(want.episodes["length"])
    assert got.instructions == want.instructions
    for ep in map(int, want.episodes["episode_index"]):
        n = want.episode(ep)[2]
        for name in ARRAYS:
            np.testing.assert_array_equal(got.raw_frames(ep, name, 0, n), want.raw_frames(ep, name, 0, n),
                                          err_msg=f"episode {ep} {name}")


def test_lerobot_png_gives_the_raw_files_cache(demos, tiny_encoders, tmp_path):
    want = cached(write_raw(tmp_path / "raw", demos), tmp_path / "raw_cache", tiny_encoders)
    got = cached(write_lerobot(tmp_path / "set", demos, video=False), tmp_path / "set_cache", tiny_encoders)
    assert got.manifest["source"]["format"] == "lerobot" and got.manifest["source"]["version"] == "v3.0"
    assert_same_cache(got, want)


def test_lerobot_video_gives_the_cache_of_lerobots_own_decode(demos, tiny_encoders, tmp_path):
    root = write_lerobot(tmp_path / "set", demos, video=True)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert {info["features"][key]["info"]["video.codec"] for key in CAMERAS} == {"av1"}
    got = cached(root, tmp_path / "set_cache", tiny_encoders)
    decoded = lerobot_decoded(root, demos)
    want = cached(write_raw(tmp_path / "decoded", decoded), tmp_path / "decoded_cache", tiny_encoders)
    assert_same_cache(got, want)
    lossy = [np.abs(d.agentview_rgb.astype(int) - o.agentview_rgb).max() for (_, ds), (_, os_) in
             zip(decoded, demos) for d, o in zip(ds, os_)]
    assert max(lossy) > 0  # a real (lossy) video: the equality above is LeRobot's decode, not the written frames
