"""Stage one from every source: openvla's regenerated HDF5 and LeRobot v2.1 / v3.0 sets (PNG or video) give the
cache of the raw HDF5 they were made from; each bad input is refused naming its file and place."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cache_schemas import open_cache
from cli import app
from conftest import cache_args
from pipeline.sources.libero_hdf5 import LiberoFile, instruction_from_file_name
from pipeline.sources.lerobot import LeRobotFormatError, LeRobotSource
from pipeline.lerobot_write import LeRobotLayout, write_lerobot_dataset, write_video
from pipeline.plan import noop_keep_mask
from pipeline.sources import open_source
from pipeline.synthetic import synthetic_demo, write_task
from simulator.tasks import list_tasks

os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's banner: errors only
runner = CliRunner()
SIZE = 64  # raw frames; the regenerated file's are 256
LENGTHS = [[12, 11, 13], [12, 12]]  # two libero_spatial tasks
TOKENS = ("image_tokens/primary", "image_tokens/wrist")
TARGETS = ("rgb_target/primary", "rgb_target/wrist")
LOW_DIM = ("state/ee", "state/gripper", "action")


def moving_demo(rng, length: int, size: int = SIZE):
    """A synthetic demo whose frames slide 3 px a step: every frame differs clearly from its neighbours, so a
    cache one frame off cannot pass for the right one."""
    demo = synthetic_demo(rng, length, size)
    for name in ("agentview_rgb", "eye_in_hand_rgb"):
        base = cv2.resize(rng.integers(0, 256, (8, 8, 3)).astype(np.uint8), (size, size),
                          interpolation=cv2.INTER_CUBIC)
        setattr(demo, name, np.stack([np.roll(base, 3 * t, axis=1) for t in range(length)]))
    return demo


def build(src: Path, out: Path, enc: dict, *extra: str):
    return runner.invoke(app, cache_args(src, out, enc, "--val-fraction", "0", *extra))


def built(src: Path, out: Path, enc: dict, *extra: str):
    result = build(src, out, enc, *extra)
    assert result.exit_code == 0, result.output
    return open_cache(out)


def episodes_of(raw: Path) -> list:
    out = []
    for path in sorted(raw.glob("*_demo.hdf5")):
        f = LiberoFile(path)
        out += [(f.instruction, f.load(key), f.image_convention) for key in f.demo_keys]
    return out


@pytest.fixture(scope="module")
def spatial():
    return list_tasks("libero_spatial")


@pytest.fixture(scope="module")
def raw(tmp_path_factory, spatial) -> Path:
    """Raw HDF5 of two libero_spatial tasks, instructed (problem_info) in LIBERO's file-name wording."""
    rng, root = np.random.default_rng(0), tmp_path_factory.mktemp("raw")
    for task, lengths in zip(spatial, LENGTHS):
        write_task(root / f"{task.name}_demo.hdf5", [moving_demo(rng, n) for n in lengths], task.language)
    return root


@pytest.fixture(scope="module")
def raw_cache(raw, tiny_encoders, tmp_path_factory):
    return built(raw, tmp_path_factory.mktemp("c") / "raw", tiny_encoders)


def lerobot(raw: Path, root: Path, **layout) -> Path:
    return write_lerobot_dataset(root, episodes_of(raw), LeRobotLayout(**layout))


def frame_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame RMS difference relative to the RMS of `b`."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.sqrt(((a - b) ** 2).mean(axis=tuple(range(1, a.ndim)))) / np.sqrt((b ** 2).mean())


def assert_same_frames(got, want, episode: int, tolerance: float) -> None:
    """Every frame of `got` is within `tolerance` of the same step of `want`, and closer to it than to the
    steps before and after it: a cache one frame off fails."""
    for name in (*TOKENS, *TARGETS):
        _, _, n = want.episode(episode)
        g, w = got.frames(episode, name, 0, n), want.frames(episode, name, 0, n)
        same = frame_error(g, w)
        assert same.max() < tolerance, (name, same)
        assert (same[1:] < frame_error(g[1:], w[:-1])).all() and (same[:-1] < frame_error(g[:-1], w[1:])).all(), name


def assert_same_low_dim(got, want) -> None:
    for ep in range(want.num_episodes):
        _, _, n = want.episode(ep)
        for name in LOW_DIM:
            np.testing.assert_array_equal(got.frames(ep, name, 0, n), want.frames(ep, name, 0, n))


# ---- regenerated ("no_noops") HDF5 -------------------------------------------------------------------------
def regenerate(raw_file: Path, out_file: Path, keep_demos: list[str]) -> None:
    """openvla's regenerated layout from a raw file: no attributes anywhere, some demos gone (failed replays),
    no-op steps dropped, ee_pos / ee_ori kept beside ee_states."""
    with h5py.File(raw_file, "r") as src, h5py.File(out_file, "w") as dst:
        data = dst.create_group("data")
        for key in keep_demos:
            demo = src[f"data/{key}"]
            keep = noop_keep_mask(demo["actions"][()])
            group = data.create_group(key)
            for name in ("actions", "states", "robot_states", "rewards", "dones"):
                group.create_dataset(name, data=demo[name][()][keep])
            for name in demo["obs"]:
                group.create_dataset(f"obs/{name}", data=demo[f"obs/{name}"][()][keep])


def test_regenerated_hdf5_gives_the_raw_files_cache(tmp_path, tiny_encoders, spatial):
    rng, task = np.random.default_rng(1), spatial[2]
    raw, regen = tmp_path / "raw", tmp_path / "regen"
    raw.mkdir(), regen.mkdir()
    demos = [moving_demo(rng, n, size=256) for n in (12, 13, 12)]
    for d in demos:  # a few no-ops, as the released data has
        d.actions[4:6, :6], d.actions[4:6, 6] = 0.0, d.actions[3, 6]
    write_task(raw / f"{task.name}_demo.hdf5", demos, task.language)
    regenerate(raw / f"{task.name}_demo.hdf5", regen / f"{task.name}_demo.hdf5", ["demo_0", "demo_2"])
    f = LiberoFile(regen / f"{task.name}_demo.hdf5")
    assert (f.variant, f.demo_keys, f.image_convention) == ("regenerated", ["demo_0", "demo_2"], "opengl")
    assert f.instruction == task.language and f.instruction_from == "file name"

    want = built(raw, tmp_path / "c_raw", tiny_encoders, "--drop-noops")
    got = built(regen, tmp_path / "c_regen", tiny_encoders)
    assert list(got.episodes["demo_key"]) == ["demo_0", "demo_2"]
    assert list(got.episodes["length"]) == [10, 10]
    for g, w in ((0, 0), (1, 2)):  # demo_2 is the raw cache's episode 2
        for name in (*TOKENS, *TARGETS, *LOW_DIM, "state/joint"):
            np.testing.assert_array_equal(got.frames(g, name, 0, 10), want.frames(w, name, 0, 10))
    np.testing.assert_array_equal(got.text_embeds, want.text_embeds)
    assert got.manifest["source"]["version"] == "regenerated"
    assert got.manifest["source"]["tasks"][0]["instruction_from"] == "file name"
    assert want.manifest["source"]["tasks"][0]["instruction_from"] == "problem_info"
    assert json.loads(got.episodes["origin"][1]) == {"file": f.path.name, "demo_key": "demo_2",
                                                     "variant": "regenerated"}


def test_file_name_instruction_is_libero_rule():
    from libero.libero.benchmark import grab_language_from_filename

    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"):
        for task in list_tasks(suite):
            words = instruction_from_file_name(f"{task.name}_demo.hdf5")
            assert words == grab_language_from_filename(task.name + ".bddl") == task.language, task.name


# ---- LeRobot -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", [dict(version="v3.0", frames="image"), dict(version="v3.0", frames="video"),
                                    dict(version="v2.1", frames="video", codec="libx264")],
                         ids=["v3.0-png", "v3.0-av1", "v2.1-h264"])
def test_lerobot_gives_the_raw_files_cache(layout, raw, raw_cache, tiny_encoders, tmp_path):
    got = built(lerobot(raw, tmp_path / "set", **layout), tmp_path / "c", tiny_encoders)
    want = raw_cache
    assert list(got.episodes["length"]) == list(want.episodes["length"])
    assert got.instructions == want.instructions
    assert got.task_instructions == want.task_instructions  # eval finds each LIBERO task and its words
    np.testing.assert_array_equal(got.text_embeds, want.text_embeds)
    assert_same_low_dim(got, want)
    for ep in range(want.num_episodes):
        if layout["frames"] == "image":  # lossless: the same pixels, the same tokens
            for name in (*TOKENS, *TARGETS):
                np.testing.assert_array_equal(got.frames(ep, name, 0, 11), want.frames(ep, name, 0, 11))
        else:
            assert_same_frames(got, want, ep, tolerance=0.3)
    m = got.manifest["source"]
    assert (m["format"], m["version"]) == ("lerobot", layout["version"])
    assert m["joint_states"].startswith("absent") and not got.frames(0, "state/joint", 0, 11).any()
    origin = json.loads(got.episodes["origin"][3])
    assert origin["episode_index"] == 3 and origin["dataset"] == "set"
    files = [s["file"] for s in got.manifest["sources"]]  # every file read, checksummed
    assert files[0] == "meta/info.json" and files[1].startswith("meta/episodes") and "data/chunk-000" in files[2]
    assert any(f.endswith(".mp4") for f in files) == (layout["frames"] == "video")


def test_video_one_frame_off_is_caught(raw, raw_cache, tiny_encoders, tmp_path):
    """Episode 1's video span moved by one frame (to episode 2's first frame): timestamps and frame counts
    still agree, so only the frames themselves show it, and the comparison must."""
    root = lerobot(raw, tmp_path / "set")
    meta = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(meta).to_pydict()
    for cam in ("observation.images.image", "observation.images.wrist_image"):
        for edge in ("from", "to"):
            table[f"videos/{cam}/{edge}_timestamp"][1] += 0.1
    import pyarrow as pa

    pq.write_table(pa.table(table), meta)
    got = built(root, tmp_path / "c", tiny_encoders)
    assert_same_frames(got, raw_cache, 0, tolerance=0.3)
    with pytest.raises(AssertionError):
        assert_same_frames(got, raw_cache, 1, tolerance=0.3)


def test_suite_keeps_its_tasks_and_says_what_it_skipped(raw, tiny_encoders, tmp_path):
    rng, other = np.random.default_rng(2), list_tasks("libero_object")[0]
    episodes = episodes_of(raw) + [(other.language, LiberoFile(write_task(
        tmp_path / f"{other.name}_demo.hdf5", [moving_demo(rng, 11)], other.language)).load("demo_0"), "opengl")]
    root = write_lerobot_dataset(tmp_path / "multi", episodes, LeRobotLayout(frames="image"))
    args = [a if a != "custom" else "libero_spatial" for a in cache_args(root, tmp_path / "c", tiny_encoders)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "skipped 1 episodes whose instruction is no libero_spatial task" in result.output
    assert open_cache(tmp_path / "c").num_episodes == 5
    with pytest.raises(LeRobotFormatError, match="none of its 6 episodes is a libero_goal task"):
        LeRobotSource(root, suite="libero_goal")
    assert len(LeRobotSource(root, suite="libero_object").episodes()) == 1


def test_workers_write_a_lerobot_cache_identically(raw, tiny_encoders, tmp_path):
    root = lerobot(raw, tmp_path / "set")
    one = built(root, tmp_path / "w1", tiny_encoders)
    two = built(root, tmp_path / "w2", tiny_encoders, "--workers", "2")
    for path in sorted(p.relative_to(one.root) for p in one.root.rglob("*") if p.is_file()):
        assert (one.root / path).read_bytes() == (two.root / path).read_bytes(), path


def test_source_detection_and_forcing(raw, tmp_path):
    root = lerobot(raw, tmp_path / "set", frames="image")
    assert type(open_source(root)).__name__ == "LeRobotSource"
    assert type(open_source(raw)).__name__ == "LiberoSuite"
    with pytest.raises(FileNotFoundError, match="no \\*_demo.hdf5 files"):
        open_source(root, "libero-hdf5")
    with pytest.raises(LeRobotFormatError, match="meta/info.json: missing"):
        open_source(raw, "lerobot")
    with pytest.raises(FileNotFoundError, match="neither LIBERO HDF5"):
        open_source(tmp_path)


def test_lerobot_split_does_not_depend_on_where_the_set_lies(raw, tmp_path):
    from pipeline.plan import plan_cache

    root = lerobot(raw, tmp_path / "set", frames="image")
    (tmp_path / "snapshots").mkdir()
    moved = root.rename(tmp_path / "snapshots" / "0123abcd")  # as a hub cache would name it
    splits = [ep.split for ep in plan_cache(LeRobotSource(moved), 2, val_fraction=0.5)]
    identities = [ref.identity for ref in LeRobotSource(moved).episodes()]
    assert all("0123abcd" not in i and "set" not in i.split("/")[0] for i in identities), identities
    assert "val" in splits and "train" in splits  # the fraction is exercised, not trivially one-sided
    shutil.copytree(moved, tmp_path / "elsewhere")
    assert [ep.split for ep in plan_cache(LeRobotSource(tmp_path / "elsewhere"), 2, val_fraction=0.5)] == splits


# ---- bad LeRobot input: one line naming the file and the place ---------------------------------------------
def _edit_json(path: Path, fn) -> None:
    path.write_text(json.dumps(fn(json.loads(path.read_text()))))


def _rename_cameras(info: dict) -> dict:
    f = info["features"]
    f["cam_a"], f["cam_b"] = f.pop("observation.images.image"), f.pop("observation.images.wrist_image")
    return info


def _unreadable_png(root: Path) -> None:
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path).to_pydict()
    table["observation.images.wrist_image"][3]["bytes"] = b"\x89PNG not really"
    import pyarrow as pa

    pq.write_table(pa.table(table, schema=pq.read_schema(path)), path)


def _short_video(root: Path) -> None:
    path = root / "videos" / "chunk-000" / "observation.images.image" / "episode_000001.mp4"
    import av

    with av.open(str(path)) as c:
        frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])])
    write_video(path, frames[:-1], LeRobotLayout(codec="libx264"))


def _late_timestamps(root: Path) -> None:
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path).to_pydict()
    table["timestamp"] = [t + 0.02 for t in table["timestamp"]]
    import pyarrow as pa

    pq.write_table(pa.table(table, schema=pq.read_schema(path)), path)


def _longer_episode(root: Path) -> None:
    path = root / "meta" / "episodes.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    lines[1]["length"] += 1
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))


BAD_LEROBOT = {  # name: (layout, damage, file the message names, what it says)
    "unknown version": ("v3.0-png", lambda r: _edit_json(r / "meta/info.json",
                                                         lambda i: {**i, "codebase_version": "v1.6"}),
                        "meta/info.json", "codebase_version 'v1.6'"),
    "cameras not found": ("v3.0-png", lambda r: _edit_json(r / "meta/info.json", _rename_cameras),
                          "meta/info.json", "are ['cam_a', 'cam_b']: pass --camera-keys PRIMARY,WRIST"),
    "missing mp4": ("v3.0-av1", lambda r: (r / "videos/observation.images.wrist_image/chunk-000/file-000.mp4").unlink(),
                    "observation.images.wrist_image/chunk-000/file-000.mp4",
                    "missing (episode 0: video of camera observation.images.wrist_image)"),
    "unreadable png": ("v3.0-png", _unreadable_png, "data/chunk-000/file-000.parquet",
                       "episode 0 frame 3: observation.images.wrist_image: unreadable image"),
    "video frame count": ("v2.1-h264", _short_video, "episode_000001.mp4",
                          "episode 1: 10 video frames in the file, but 11 rows"),
    "video timestamps": ("v2.1-h264", _late_timestamps, "episode_000001.mp4",
                         "episode 1: frame 0 should be at 0.0200s (from_timestamp + timestamp), the video's is "
                         "at 0.0000s"),
    "rows vs length": ("v2.1-h264", _longer_episode, "data/chunk-000/episode_000001.parquet",
                       "episode 1: 11 rows, but the episode metadata says length 12"),
    "no data path": ("v3.0-av1", lambda r: _edit_json(r / "meta/info.json",
                                                      lambda i: {k: v for k, v in i.items() if k != "data_path"}),
                     "meta/info.json", "no 'data_path'"),
    "bad chunk size": ("v2.1-h264", lambda r: _edit_json(r / "meta/info.json", lambda i: {**i, "chunks_size": "x"}),
                       "meta/info.json", "chunks_size 'x', expected a positive integer"),
}
LAYOUTS = {"v3.0-png": dict(version="v3.0", frames="image"), "v3.0-av1": dict(version="v3.0", frames="video"),
           "v2.1-h264": dict(version="v2.1", frames="video", codec="libx264")}


@pytest.mark.parametrize("case", list(BAD_LEROBOT))
def test_bad_lerobot_input_is_refused_naming_file_and_place(case, raw, tiny_encoders, tmp_path):
    layout, damage, file, what = BAD_LEROBOT[case]
    root = lerobot(raw, tmp_path / "set", **LAYOUTS[layout])
    damage(root)
    result = build(root, tmp_path / "c", tiny_encoders, "--episodes-per-shard", "1")
    assert result.exit_code == 1
    message = result.output.strip().splitlines()[-1]
    assert file in message and what in message, message
    assert not (tmp_path / "c" / "manifest.json").exists()


def test_camera_keys_override(raw, tiny_encoders, tmp_path, raw_cache):
    root = lerobot(raw, tmp_path / "set", frames="image")
    _edit_json(root / "meta/info.json", _rename_cameras)
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.rename_columns([{"observation.images.image": "cam_a", "observation.images.wrist_image":
                                          "cam_b"}.get(c, c) for c in table.column_names]), path)
    got = built(root, tmp_path / "c", tiny_encoders, "--camera-keys", "cam_a,cam_b")
    np.testing.assert_array_equal(got.frames(2, TOKENS[1], 0, 13), raw_cache.frames(2, TOKENS[1], 0, 13))
    result = build(root, tmp_path / "d", tiny_encoders, "--camera-keys", "cam_a,cam_c")
    assert result.exit_code == 1 and "--camera-keys cam_c: not an image or video feature" in result.output
    assert "meta/info.json" in result.output
    result = build(raw, tmp_path / "e", tiny_encoders, "--camera-keys", "cam_a,cam_b")
    assert result.exit_code == 1 and "--camera-keys applies to LeRobot datasets only" in result.output


@pytest.mark.sim
def test_checkpoint_trained_on_a_lerobot_cache_evaluates_its_task(raw, tiny_encoders, tmp_path):
    """Stage two on a LeRobot-sourced cache, then one short `worlddit eval` episode: the checkpoint names the
    LIBERO task and the words it was trained on, and the evaluator instructs the task with them."""
    from model.io import load_policy
    from simulator import task_info

    root = lerobot(raw, tmp_path / "set", frames="image")
    args = [a if a != "custom" else "libero_spatial" for a in cache_args(root, tmp_path / "c", tiny_encoders)]
    for argv in (args, ["train", "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "run"), "--preset", "tiny",
                        "--max-steps", "2", "--device", "cpu"]):
        result = runner.invoke(app, argv)
        assert result.exit_code == 0, result.output
    checkpoint = tmp_path / "run" / "checkpoints" / "last"
    _, meta = load_policy(checkpoint, "cpu")
    task = task_info("libero_spatial", 0)
    assert meta["cache"]["instructions"][task.name] == task.language
    result = runner.invoke(app, ["eval", str(checkpoint), "--suite", "libero_spatial", "--tasks", "0",
                                 "--episodes-per-task", "1", "--max-steps", "3", "--device", "cpu",
                                 "--out", str(tmp_path / "eval")])
    assert result.exit_code == 0, result.output
    assert "no training instruction" not in result.output
    [line] = [json.loads(x) for x in (tmp_path / "eval" / "results.jsonl").read_text().splitlines()]
    assert line["task_name"] == task.name and line["error"] is None and line["steps"] == 3
