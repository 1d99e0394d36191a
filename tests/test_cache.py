"""Stage one end to end on tiny LIBERO-format files and tiny encoders: values, layout, resume, refusals."""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cache_schemas import CacheError, open_cache
from cache_schemas import v1, v2
from cli import app
from conftest import cache_args, tree_bytes
from pipeline.synthetic import make_raw_suite, synthetic_demo, write_task
from pipeline.encoders import load_image_encoder
from pipeline.sources.libero_hdf5 import LiberoFile
from pipeline.plan import noop_keep_mask, split_of
from pipeline.preprocess import TARGET_PATCH_INDICES, preprocess_frames

runner = CliRunner()


def build(raw, out, enc, *extra):
    result = runner.invoke(app, cache_args(raw, out, enc, *extra))
    return result


@pytest.fixture(scope="module")
def built(raw_suite, tiny_encoders, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "c"
    result = build(raw_suite, out, tiny_encoders)
    assert result.exit_code == 0, result.output
    return out


def error_line(result) -> str:
    """The one line a refused command ends with (no traceback)."""
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("worlddit: error: ") and "Traceback" not in result.output, result.output
    return last


def test_demos_in_numeric_order_and_tables(built, raw_suite):
    cache = open_cache(built)
    keys = [k for k, t in zip(cache.episodes["demo_key"], cache.episodes["task_index"]) if t == 0]
    assert keys == [f"demo_{i}" for i in range(12)]  # demo_2 before demo_10
    assert len(cache.instructions) == 2 and cache.instructions[1] == "pick up thing 1 and place it"
    lengths = cache.episodes["length"]
    assert list(lengths) == [12, 14, 10, 11, 12, 13, 12, 10, 11, 15, 12, 10, 13, 12]
    # Full windows only: max(0, T - 9) per episode, starts 0 .. T-10.
    per_ep = np.bincount(cache.windows["episode_index"], minlength=len(lengths))
    assert list(per_ep) == [max(0, t - 9) for t in lengths]
    ep0 = cache.windows["start"][cache.windows["episode_index"] == 1]
    assert list(ep0) == list(range(14 - 9))
    # Shards of 3 episodes, frames back to back.
    assert list(cache.episodes["shard"]) == [i // 3 for i in range(14)]
    assert list(cache.episodes["offset"][:3]) == [0, 12, 26]


def test_tokens_equal_direct_encoder_forward(built, raw_suite, tiny_encoders):
    cache = open_cache(built)
    f = LiberoFile(sorted(raw_suite.glob("*.hdf5"))[0])
    demo = f.load("demo_1")
    encoder = load_image_encoder("vit_micro_patch16_224", weights=tiny_encoders["image"], dtype="float32")
    for camera, frames in (("primary", demo.agentview_rgb), ("wrist", demo.eye_in_hand_rgb)):
        direct = encoder.encode(preprocess_frames(frames, "opengl")).numpy()
        cached = cache.frames(1, f"image_tokens/{camera}", 0, len(frames)).astype(np.float32)
        assert cached.shape == (14, 197, 64)
        np.testing.assert_allclose(cached, direct, rtol=2e-3, atol=2e-3)  # fp16 storage


def test_rgb_targets_match_independent_computation(built, raw_suite):
    cache = open_cache(built)
    frame = LiberoFile(sorted(raw_suite.glob("*.hdf5"))[0]).load("demo_0").eye_in_hand_rgb[5]
    import cv2

    img = cv2.resize(frame[::-1, ::-1].copy(), (224, 224), interpolation=cv2.INTER_CUBIC) / 255.0
    img = (img - [0.48145466, 0.4578275, 0.40821073]) / [0.26862954, 0.26130258, 0.27577711]  # (224, 224, 3)
    expected = []
    for r in (0, 2, 4, 6, 7, 9, 11, 13):
        for c in (0, 2, 4, 6, 7, 9, 11, 13):
            patch = img[16 * r:16 * r + 16, 16 * c:16 * c + 16, :].reshape(-1)  # (row, col, channel) order
            expected.append((patch - patch.mean()) / np.sqrt(patch.var(ddof=1) + 1e-6))
    cached = cache.frames(0, "rgb_target/wrist", 5, 6)[0].astype(np.float64)
    np.testing.assert_allclose(cached, np.array(expected), atol=4e-3)
    assert TARGET_PATCH_INDICES[:3] == (0, 2, 4) and TARGET_PATCH_INDICES[8] == 28


def test_manifest_records_everything(built, raw_suite, tiny_encoders):
    cache = open_cache(built)
    m = cache.manifest
    assert m["schema_version"] == v2.SCHEMA_VERSION and m["suite"] == "custom"
    assert m["encoders"]["image"]["source"] == "file" and m["encoders"]["image"]["token_dim"] == 64
    assert m["encoders"]["text"]["dim"] == 32 and m["encoders"]["compute_dtype"] == "float32"
    assert m["preprocessing"]["rgb_target"]["patch_indices"] == list(TARGET_PATCH_INDICES)
    assert m["windows"]["context_steps"] == 3 and m["windows"]["horizon"] == 7
    assert [s["file"] for s in m["sources"]] == sorted(p.name for p in raw_suite.glob("*.hdf5"))
    assert all(s["checksum"].startswith("sha256:") for s in m["sources"])
    c = m["counts"]
    assert (c["episodes"], c["frames"], c["tasks"]) == (14, 167, 2)
    assert c["windows"] == int(sum(max(0, t - 9) for t in cache.episodes["length"]))
    # Statistics over the train split only, equal to a direct computation from the raw files.
    train = [(src, key) for src, key, s in zip(cache.episodes["source_file"], cache.episodes["demo_key"],
                                                cache.episodes["split"]) if s == "train"]
    assert 0 < len(train) < 14
    actions = np.concatenate([LiberoFile(raw_suite / src).actions(key) for src, key in train])
    np.testing.assert_allclose(m["stats"]["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m["stats"]["action"]["std"], actions.std(0), rtol=1e-4)
    text = cache.text_embeds
    assert text.shape == (2, 32) and not np.allclose(text[0], text[1])


def test_split_is_deterministic_per_episode():
    assert split_of("A_demo.hdf5/demo_3", 0.5) == split_of("A_demo.hdf5/demo_3", 0.5)
    frac = np.mean([split_of(f"A_demo.hdf5/demo_{i}", 0.2) == "val" for i in range(2000)])
    assert 0.17 < frac < 0.23
    assert split_of("A_demo.hdf5/demo_3", 0.0) == "train"


def test_noop_mask():
    a = np.zeros((5, 7), np.float32)
    a[:, 6] = [-1, -1, 1, 1, 1]
    a[3, 0] = 0.5
    # step 0: nothing kept before it (kept); 1: no-op; 2: gripper changes (kept); 3: moves; 4: no-op
    assert noop_keep_mask(a).tolist() == [True, False, True, True, False]


def test_drop_noops_shortens_episodes(tmp_path, tiny_encoders):
    rng = np.random.default_rng(1)
    demo = synthetic_demo(rng, 14)
    demo.actions[3:6, :6] = 0.0
    demo.actions[3:6, 6] = demo.actions[2, 6]
    raw = tmp_path / "raw"
    raw.mkdir()
    write_task(raw / "T_demo.hdf5", [demo], "do it")
    result = build(raw, tmp_path / "c", tiny_encoders, "--drop-noops")
    assert result.exit_code == 0, result.output
    cache = open_cache(tmp_path / "c")
    assert list(cache.episodes["length"]) == [11]
    np.testing.assert_array_equal(cache.frames(0, "action", 3, 4)[0], demo.actions[6].astype(np.float32))


def test_reader_refuses_other_version_and_missing_files(built, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    manifest = json.loads((copy / v1.MANIFEST).read_text())
    manifest["schema_version"] = 1  # version 1 caches are refused: rebuild them (docs/CACHE_SCALE.md)
    (copy / v1.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match="schema version 1, this code reads version 2; rebuild the cache"):
        open_cache(copy)
    result = runner.invoke(app, ["train", "--cache", str(copy), "--out", str(tmp_path / "run"), "--preset", "tiny",
                                 "--device", "cpu", "--dry-run"])
    (line,) = result.output.strip().splitlines()  # one line, no traceback
    assert result.exit_code != 0 and line.startswith("worlddit: error:") and "rebuild the cache" in line
    manifest["schema_version"] = 2
    (copy / v1.MANIFEST).write_text(json.dumps(manifest))
    chunk = next((copy / "shards" / "00001.zarr" / "image_tokens" / "wrist").rglob("c/*/*/*"))
    chunk.unlink()  # Zarr would silently read zeros here
    with pytest.raises(CacheError, match="data file missing"):
        open_cache(copy)


def test_inspect_reports_and_detects_flipped_bytes(built, tmp_path):
    import shutil

    result = runner.invoke(app, ["inspect", str(built)])
    assert result.exit_code == 0, result.output
    assert "episodes       14" in result.output and "valid" in result.output and "per frame" in result.output
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    chunk = next((copy / "shards" / "00000.zarr" / "rgb_target" / "primary").rglob("c/*/*/*"))
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    result = runner.invoke(app, ["inspect", str(copy)])
    assert result.exit_code == 1 and "checksum" in result.output.lower()


def test_mismatched_configuration_refused_unless_overwrite(built, raw_suite, tiny_encoders, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    result = build(raw_suite, copy, tiny_encoders)  # same configuration: nothing to do, still valid
    assert result.exit_code == 0 and "14 already complete" not in result.output
    assert "(5 already complete)" in result.output
    result = build(raw_suite, copy, tiny_encoders, "--drop-noops")
    assert result.exit_code != 0 and "another configuration" in error_line(result)
    assert "options.drop_noops: recorded False, now True" in error_line(result)
    result = build(raw_suite, copy, tiny_encoders, "--drop-noops", "--overwrite")
    assert result.exit_code == 0, result.output
    assert open_cache(copy).manifest["build"]["drop_noops"] is True


KILL_ON_WRITE = """
import os, signal, sys, zarr
calls = [0]
original = zarr.Array.__setitem__
def setitem(self, key, value):
    calls[0] += 1
    if calls[0] == int(os.environ["KILL_AT_WRITE"]):
        os.kill(os.getpid(), signal.SIGKILL)
    return original(self, key, value)
zarr.Array.__setitem__ = setitem
from cli import app
app(sys.argv[1:])
"""


def test_sigkill_then_rerun_gives_identical_cache(raw_suite, tiny_encoders, built, tmp_path):
    out = tmp_path / "killed"
    args = cache_args(raw_suite, out, tiny_encoders)
    env = {**os.environ, "KILL_AT_WRITE": "11"}  # 8 arrays per shard: dies inside the second shard
    proc = subprocess.run([sys.executable, "-c", KILL_ON_WRITE, *args], env=env, capture_output=True, text=True,
                          cwd=Path(__file__).parents[1])
    assert proc.returncode == -9, proc.stderr
    assert (out / "shards" / "00000.zarr").is_dir() and not (out / "shards" / "00001.zarr").exists()
    assert list((out / "shards").glob(".00001.zarr.tmp-*"))  # the partial shard is only a temporary
    with pytest.raises(CacheError, match="did not finish"):
        open_cache(out)
    result = build(raw_suite, out, tiny_encoders)
    assert result.exit_code == 0, result.output
    assert "(1 already complete)" in result.output
    assert tree_bytes(out) == tree_bytes(built)


def test_two_workers_give_identical_cache(raw_suite, tiny_encoders, built, tmp_path):
    result = build(raw_suite, tmp_path / "w2", tiny_encoders, "--workers", "2")
    assert result.exit_code == 0, result.output
    assert tree_bytes(tmp_path / "w2") == tree_bytes(built)


def _corrupt(path: Path, demo: str, key: str, fn) -> None:
    with h5py.File(path, "a") as f:
        fn(f[f"data/{demo}"], key)


def _replace(value):
    def fn(group, key):
        del group[key]
        group.create_dataset(key, data=value)
    return fn


BAD_INPUTS = {
    "missing key": (lambda g, k: g["obs"].__delitem__("joint_states"), "obs/joint_states: missing key"),
    "wrong shape": (lambda g, k: _replace(np.zeros((12, 5)))(g["obs"], "ee_states"), "obs/ee_states: shape (12, 5)"),
    "wrong dtype": (lambda g, k: _replace(np.zeros((12, 128, 128, 3), np.float32))(g["obs"], "agentview_rgb"),
                    "obs/agentview_rgb: dtype float32, expected uint8"),
    "lengths": (lambda g, k: _replace(np.zeros((11, 2)))(g["obs"], "gripper_states"), "different lengths"),
    "nan": (lambda g, k: _replace(np.full((12, 7), np.nan))(g, "actions"), "actions: contains NaN or inf"),
    "empty": (lambda g, k: _replace(np.zeros((0, 7)))(g, "actions"), "actions: empty demo"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_fails_clearly_and_leaves_no_complete_shard(case, tmp_path, tiny_encoders):
    raw = make_raw_suite(tmp_path / "raw", [[12, 12], [12]])
    bad = sorted(raw.glob("*.hdf5"))[1]
    corrupt, message = BAD_INPUTS[case]
    _corrupt(bad, "demo_0", "", corrupt)
    result = build(raw, tmp_path / "c", tiny_encoders, "--episodes-per-shard", "1")
    assert result.exit_code != 0
    text = error_line(result)
    assert bad.name in text and "demo_0" in text and message in text, text
    shards = tmp_path / "c" / "shards"
    complete = sorted(p.name for p in shards.glob("*.zarr")) if shards.exists() else []
    assert "00002.zarr" not in complete  # the bad demo's shard never looks complete
    assert not (tmp_path / "c" / v1.MANIFEST).exists()


@pytest.mark.parametrize("damage", ["truncated", "not hdf5"])
def test_unreadable_file_fails_clearly(damage, tmp_path, tiny_encoders):
    raw = make_raw_suite(tmp_path / "raw", [[12]])
    path = next(raw.glob("*.hdf5"))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"hello" * 100)
    result = build(raw, tmp_path / "c", tiny_encoders)
    assert result.exit_code != 0 and path.name in error_line(result)


def test_random_weights_are_recorded_and_reproducible(raw_suite, tiny_encoders, tmp_path):
    args = ["--random-weights", "--max-episodes", "2"]
    out = tmp_path / "r"
    result = runner.invoke(app, [a for a in cache_args(raw_suite, out, tiny_encoders, *args)
                                 if a != str(tiny_encoders["image"]) and a != "--image-weights"])
    assert result.exit_code == 0, result.output
    assert "RANDOM encoder weights" in result.output
    m = open_cache(out).manifest
    assert m["encoders"]["image"]["source"] == "random" and m["encoders"]["text"]["source"] == "random"
    again = load_image_encoder("vit_micro_patch16_224", random=True)
    assert again.identity["checksum"] == m["encoders"]["image"]["checksum"]
    assert m["counts"]["episodes"] == 2


def test_torchrun_ranks_write_disjoint_shards_identically(raw_suite, tiny_encoders, built, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "cli",
           *cache_args(raw_suite, out, tiny_encoders)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parents[1],
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert tree_bytes(out) == tree_bytes(built)


def test_each_torchrun_rank_encodes_on_its_own_gpu(monkeypatch):
    from common.devices import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # torch.device needs no GPU to be named
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda", 3)
    assert resolve_device("cuda:1") == torch.device("cuda", 1) and resolve_device("cpu") == torch.device("cpu")


def test_shard_reader_keeps_few_files_open(raw_suite, tiny_encoders, tmp_path, monkeypatch):
    """A libero_90 cache has ~16k data files; a reader over all of them must stay under `ulimit -n`."""
    from cache_schemas import shard_reader

    monkeypatch.setattr(v1, "FRAMES_PER_FILE", 4)
    assert build(raw_suite, tmp_path / "c", tiny_encoders, "--episodes-per-shard", "14").exit_code == 0
    files = shard_reader.OpenFiles(limit=3)
    monkeypatch.setattr(shard_reader, "OPEN_FILES", files)
    cache = open_cache(tmp_path / "c")
    arrays = [cache.array(0, name) for name in cache.specs]
    n = arrays[0].shape[0]
    first = [a[0:n] for a in arrays]  # every file of every array, 7 x ceil(n / 4) of them
    assert n > 8 and len(files) == 3
    for a in arrays[:4]:
        a._acquire(0)
    assert len(files) == 4  # a descriptor in use is never closed, even past the limit
    for a in arrays[:4]:
        files.release((a._reader, 0))
    assert len(files) == 3
    for a, frames in zip(arrays, first):  # read again through reopened descriptors: the same frames
        np.testing.assert_array_equal(a[0:n], frames)
    del cache, arrays, a
    gc.collect()
    assert len(files) == 0  # a reader that is gone closes its descriptors


def test_direct_shard_reader_equals_zarr_and_verifies_checksums(raw_suite, tiny_encoders, tmp_path, monkeypatch):
    import zarr

    from cache_schemas import shard_reader
    from cache_schemas.shard_reader import FrameArray, open_frame_array

    real_crc = shard_reader.crc32c.crc32c

    monkeypatch.setattr(v1, "FRAMES_PER_FILE", 8)  # several Zarr shard files per array, partial last one
    out = tmp_path / "c"
    assert build(raw_suite, out, tiny_encoders, "--episodes-per-shard", "14").exit_code == 0
    cache = open_cache(out)
    for name in cache.specs:
        path = cache.shard_dir(0) / name
        fast, slow = open_frame_array(path), zarr.open_array(path, mode="r")
        assert isinstance(cache.array(0, name), FrameArray) and fast.shape == slow.shape
        for a, b in [(0, 1), (3, 12), (7, 9), (0, slow.shape[0]), (slow.shape[0] - 2, slow.shape[0]), (5, 5)]:
            np.testing.assert_array_equal(fast[a:b], slow[a:b])
            into = np.full_like(slow[a:b], 7)
            assert fast.read_into(a, b, into) is into
            np.testing.assert_array_equal(into, slow[a:b])
    with pytest.raises(ValueError, match="C-contiguous"):
        fast.read_into(0, 2, np.empty((2, *fast.frame_shape), fast.dtype)[:, ::-1])
    checked = []  # each frame's checksum is computed the first time a reader reads it, not at every read
    monkeypatch.setattr(shard_reader.crc32c, "crc32c", lambda data: checked.append(1) or real_crc(data))
    reader = open_frame_array(cache.shard_dir(0) / "image_tokens" / "wrist")
    reader[0:4], reader[2:6], reader[0:6]
    assert len(checked) == 6 + 1  # and the shard file's index, once
    monkeypatch.setattr(shard_reader.crc32c, "crc32c", real_crc)
    # chunks not back to back (v1 never writes them so, the sharding spec allows it): read one by one
    ee = cache.shard_dir(0) / "state" / "ee"
    before = zarr.open_array(ee, mode="r")[0:8]
    file, size = ee / "c" / "0" / "0", open_frame_array(ee).frame_bytes + 4
    raw = file.read_bytes()
    body, index = bytearray(raw[:-(8 * 16 + 4)]), np.frombuffer(raw[-(8 * 16 + 4):-4], "<u8").reshape(8, 2).copy()
    (a0, _), (a1, _) = index[0], index[1]
    body[a0:a0 + size], body[a1:a1 + size] = body[a1:a1 + size], body[a0:a0 + size]
    index[[0, 1], 0] = a1, a0
    file.write_bytes(bytes(body) + index.tobytes() + real_crc(index.tobytes()).to_bytes(4, "little"))
    swapped = open_frame_array(ee)
    assert swapped._acquire(0)[1] is None  # irregular: no offset arithmetic
    shard_reader.OPEN_FILES.release((swapped._reader, 0))
    np.testing.assert_array_equal(swapped[0:8], before)
    np.testing.assert_array_equal(zarr.open_array(ee, mode="r")[0:8], before)
    path = cache.shard_dir(0) / "image_tokens" / "primary"
    chunk = path / "c" / "1" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[100] ^= 0x01  # inside frame 8's bytes
    chunk.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="frame 8: crc32c mismatch"):
        open_frame_array(path)[6:10]
    np.testing.assert_array_equal(open_frame_array(path)[0:8], zarr.open_array(path, mode="r")[0:8])
    (path / "c" / "2" / "0" / "0").unlink()
    with pytest.raises(CacheError, match="data file missing"):
        open_frame_array(path)[15:17]
    # a zstd chunk whose checksum matches but whose payload does not decode (written so by a faulty writer)
    targets = cache.shard_dir(0) / "rgb_target" / "primary"
    chunk = targets / "c" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    offset, length = (int(v) for v in np.frombuffer(data[-(8 * 16 + 4):-4], "<u8").reshape(8, 2)[0])
    payload = bytes(data[offset:offset + length - 4])
    body = payload[:len(payload) // 2] + bytes(len(payload) - len(payload) // 2)  # a zstd frame cut short
    data[offset:offset + length] = body + real_crc(body).to_bytes(4, "little")
    chunk.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="frame 0: cannot be decompressed"):
        open_frame_array(targets)[0:1]
    # and one that decodes to more bytes than a frame holds: refused, not cut to size
    from numcodecs import zstd
    big = zstd.compress(bytes(open_frame_array(targets).frame_bytes + 1), 3)
    big += real_crc(big).to_bytes(4, "little")
    raw = chunk.read_bytes()
    body, index = raw[:-(8 * 16 + 4)], np.frombuffer(raw[-(8 * 16 + 4):-4], "<u8").reshape(8, 2).copy()
    body = body[:offset] + big + body[offset + length:]
    later = (index[:, 0] > offset) & (index[:, 0] != np.uint64(2**64 - 1))
    index[later, 0] = (index[later, 0].astype(np.int64) + len(big) - length).astype(np.uint64)
    index[0, 1] = len(big)
    chunk.write_bytes(body + index.tobytes() + real_crc(index.tobytes()).to_bytes(4, "little"))
    with pytest.raises(CacheError, match="frame 0: cannot be decompressed"):
        open_frame_array(targets)[0:1]
    np.testing.assert_array_equal(open_frame_array(targets)[1:8], zarr.open_array(targets, mode="r")[1:8])
    assert open_frame_array(out / "text.zarr" / "text_embeds") is None  # not a frame array: Zarr reads it
