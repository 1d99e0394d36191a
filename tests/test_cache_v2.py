"""Cache format v2 and training from memory: exact uint8 targets, float16 and int8 tokens against the
docs/DESIGN.md reference, the trainer's device-side decoding, preloaded == streamed weights, the disk checks
(projected-size refusal, ENOSPC mid-build and its resume) and `worlddit inspect`'s bytes per frame. CPU only."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import cache_args, tree_bytes
from safetensors.torch import load_file
from typer.testing import CliRunner

from cache_schemas import CacheError, open_cache, v2
from cli import app
from common.errors import UserError
from pipeline.build import CacheConfig, DiskSpaceError, build_cache
from pipeline.encoders import load_image_encoder
from pipeline.sources.libero_hdf5 import LiberoFile
from pipeline.preprocess import TARGET_ROWS, preprocess_frames, rgb_targets
from pipeline.shard_writer import DiskFullError
from training import TrainConfig, Trainer, train
from training.data import Geometry, WindowBatches, WindowIndex
from training.loader import EpisodeFrames, micro_batches
from training.order import DataOrder


def config(raw: Path, out: Path, enc: dict, **overrides) -> CacheConfig:
    return CacheConfig(**{**dict(raw_dir=raw, suite="custom", out=out, image_encoder="vit_micro_patch16_224",
                                 image_weights=enc["image"], text_encoder=str(enc["text"]), device="cpu",
                                 dtype="float32", batch_size=16, episodes_per_shard=3, val_fraction=0.2),
                          **overrides})


@pytest.fixture(scope="module")
def caches(raw_suite, tiny_encoders, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("v2")
    return {dtype: build_cache(config(raw_suite, root / dtype, tiny_encoders, token_dtype=dtype))
            for dtype in v2.TOKEN_DTYPES}


def rel_rms(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(((x - ref) ** 2).sum() / (ref ** 2).sum()))


# ---- values ----------------------------------------------------------------------------------------------
def test_targets_are_the_exact_resized_pixels_and_read_back_as_version_1s(caches, raw_suite):
    cache = open_cache(caches["float16"])
    frames = LiberoFile(sorted(raw_suite.glob("*.hdf5"))[0]).load("demo_0").eye_in_hand_rgb
    resized = cv2.resize(frames[5][::-1, ::-1].copy(), (224, 224), interpolation=cv2.INTER_CUBIC)
    patches = [resized[16 * r:16 * r + 16, 16 * c:16 * c + 16].reshape(-1) for r in TARGET_ROWS for c in TARGET_ROWS]
    stored = cache.raw_frames(0, "rgb_target/wrist", 5, 6)[0]
    assert stored.dtype == np.uint8
    np.testing.assert_array_equal(stored, np.stack(patches))  # exactly the 8-bit patches
    # Cache.frames: what version 1 stored, the float16 of stage one's float32 normalization
    v1_values = rgb_targets(preprocess_frames(frames, "opengl")).to(torch.float16).numpy()
    read = cache.frames(0, "rgb_target/wrist", 0, len(frames))
    assert read.dtype == np.float16
    np.testing.assert_allclose(read.astype(np.float32), v1_values.astype(np.float32), rtol=0, atol=2e-3)
    assert np.mean(read == v1_values) > 0.99


def test_int8_tokens_stay_within_one_percent_of_the_encoder(caches, raw_suite, tiny_encoders):
    f16, int8 = open_cache(caches["float16"]), open_cache(caches["int8"])
    assert (f16.token_dtype, int8.token_dtype) == ("float16", "int8")
    demo = LiberoFile(sorted(raw_suite.glob("*.hdf5"))[0]).load("demo_1")
    encoder = load_image_encoder("vit_micro_patch16_224", weights=tiny_encoders["image"], dtype="float32")
    direct = encoder.encode(preprocess_frames(demo.agentview_rgb, "opengl")).numpy()
    stored = int8.raw_frames(1, "image_tokens/primary", 0, 14)
    scales = int8.raw_frames(1, "image_token_scales/primary", 0, 14)
    assert stored.dtype == np.int8 and scales.shape == (14, 64 + 197) and scales.dtype == np.float16
    read = int8.frames(1, "image_tokens/primary", 0, 14)
    assert read.dtype == np.float16 and read.shape == direct.shape
    assert rel_rms(read.astype(np.float32), direct) < 0.01
    assert rel_rms(f16.frames(1, "image_tokens/primary", 0, 14).astype(np.float32), direct) < 1e-3
    # the RGB targets do not depend on the token format
    np.testing.assert_array_equal(int8.raw_frames(1, "rgb_target/wrist", 0, 14),
                                  f16.raw_frames(1, "rgb_target/wrist", 0, 14))


def test_int8_scales_survive_outlier_channels_and_tokens():
    """Real ViT features have a few channels, and a few tokens, far larger than the rest: a per-token absmax
    alone spends the 8 bits on the outlier channels, a per-channel absmax alone on the outlier tokens. Both
    scales keep the error small, on the small channels too."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 197, 768, generator=g)
    x[..., [5, 300, 701]] *= 60.0
    x[:, [0, 17]] *= 6.0
    q, scales = v2.quantize_tokens(x)
    back = v2.dequantize_tokens(q, scales)
    assert rel_rms(back.numpy(), x.numpy()) < 0.01
    small = [d for d in range(768) if d not in (5, 300, 701)]
    assert rel_rms(back[..., small].numpy(), x[..., small].numpy()) < 0.01  # not only the outliers kept
    per_token = x.abs().amax(-1, keepdim=True) / 127
    token_only = torch.round(x / per_token) * per_token
    assert rel_rms(token_only[..., small].numpy(), x[..., small].numpy()) > 0.05
    per_channel = x.abs().amax(1, keepdim=True) / 127
    channel_only = torch.round(x / per_channel) * per_channel
    assert rel_rms(channel_only.numpy(), x.numpy()) > 0.01


def test_batches_are_decoded_on_the_device_into_the_contract(caches, tmp_path):
    for dtype, root in caches.items():
        trainer = Trainer(TrainConfig.preset("tiny", caches=[root], out=tmp_path / dtype, device="cpu"))
        raw = next(micro_batches(trainer.order, 0, 0))
        assert raw["rgb_target"].dtype == torch.uint8
        assert raw["primary_tokens"].dtype == getattr(torch, dtype)
        assert ("primary_tokens_scales" in raw) == (dtype == "int8")
        batch = trainer._to_device(raw)
        assert set(batch) == set(raw) - {"primary_tokens_scales", "wrist_tokens_scales"}
        assert batch["rgb_target"].dtype == batch["primary_tokens"].dtype == torch.float16
        # the decoded batch is what a reader by hand gets (WindowBatches' contract batches, Cache.frames)
        windows = trainer.order.window_stream(0)[:trainer.cfg.batch_size]
        contract = WindowBatches(trainer.index).fill(windows)
        assert all(torch.equal(batch[k], contract[k]) for k in contract)
        assert torch.isfinite(trainer.train_step(micro_batches(trainer.order, 0, 0))).all()


# ---- training from memory ----------------------------------------------------------------------------
@pytest.mark.parametrize("pad_start", [False, True])
def test_preloaded_batches_equal_streamed_ones(caches, pad_start, monkeypatch):
    index = WindowIndex([open_cache(caches["int8"])], Geometry(pad_start=pad_start))
    for mode in ("window", "episode", "episode by index"):
        if mode == "episode by index":  # episode mode's buffers gathered as on a GPU, here on the CPU
            mode = "episode"
            monkeypatch.setattr(EpisodeFrames, "gather", lambda self, windows, pin=False: self.index_gather(windows))
        order = DataOrder(index, mode, batch_size=3, grad_accum=2, seed=5, shuffle_episodes=2)
        store = EpisodeFrames(index, order.episodes, torch.device("cpu"), workers=2)
        assert EpisodeFrames.nbytes(index, order.episodes) == sum(t.numel() * t.element_size()
                                                                  for t in store.store.values())
        for start in (0, 3):  # from an epoch's start, and resumed mid-epoch
            if mode == "window":
                windows = order.window_stream(1)
            else:  # buffers of 2 episodes, the micro-batches of 3 windows spanning two of them at times
                groups = order.episode_groups(1)
                windows = np.concatenate([w for _, w in groups])
                assert any(n % 3 for n in np.cumsum([len(w) for _, w in groups])[:-1])
            windows = windows[start * 3:order.steps_per_epoch * 6]
            # read window by window from the files: the reference for streaming and preloaded alike
            read = [WindowBatches(index, raw=True).fill(windows[i:i + 3]) for i in range(0, len(windows), 3)]
            streamed = list(micro_batches(order, 1, start, workers=2))
            gathered = list(micro_batches(order, 1, start, workers=2, preload=store))
            assert len(read) == len(streamed) == len(gathered) == order.steps_per_epoch * 2 - start
            for a, b, c in zip(read, streamed, gathered, strict=True):
                for other in (b, c):
                    assert set(a) == set(other) and all(a[k].dtype == other[k].dtype and torch.equal(a[k], other[k])
                                                        for k in a)
        # the GPU's path (by index on the store's device), here on the CPU store: the same batch
        windows = order.window_stream(0)[:8] if mode == "window" else order.episode_groups(0)[0][1][:8]
        a, b = WindowBatches(index, raw=True).fill(windows), store.index_gather(windows)
        assert set(a) == set(b) and all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("shuffle", ["window", "episode"])
def test_preload_trains_the_same_weights_as_streaming(caches, tmp_path, shuffle):
    common = dict(max_steps=6, batch_size=2, grad_accum=2, shuffle=shuffle, shuffle_episodes=2, val_every=100,
                  save_every=100, workers=2)
    runs = {}
    for preload in ("none", "host", "device"):  # device on a CPU run: the same store, on the CPU
        cfg = TrainConfig.preset("tiny", caches=[caches["float16"]], out=tmp_path / preload, device="cpu",
                                 preload=preload, **common)
        runs[preload] = load_file(str(train(cfg) / "model.safetensors"))
    for preload in ("host", "device"):
        assert all(torch.equal(runs["none"][k], runs[preload][k]) for k in runs["none"]), preload


def test_preload_auto_says_what_it_chose(caches, tmp_path, capsys):
    trainer = Trainer(TrainConfig.preset("tiny", caches=[caches["float16"]], out=tmp_path / "r", device="cpu",
                                         preload="auto"))
    assert trainer.preload is not None  # a tiny split fits any host
    assert "preload auto: host" in capsys.readouterr().out
    with pytest.raises(ValueError, match="preload 'disk'"):
        TrainConfig.preset("tiny", preload="disk")


def test_a_preload_that_does_not_fit_host_memory_is_refused_or_not_chosen(caches, tmp_path, capsys, monkeypatch):
    import training.loader

    monkeypatch.setattr(training.loader, "host_available", lambda: 1 << 20)  # 1 MB: less than the tiny split
    cfg = dict(caches=[caches["float16"]], out=tmp_path / "r", device="cpu")
    with pytest.raises(UserError, match=r"--preload host: the train split takes .* GB .*--preload none"):
        Trainer(TrainConfig.preset("tiny", preload="host", **cfg)).preload
    trainer = Trainer(TrainConfig.preset("tiny", preload="auto", **cfg))
    assert trainer.preload is None and "preload auto: none" in capsys.readouterr().out


# ---- the disk ------------------------------------------------------------------------------------------
def test_too_little_free_space_is_refused_before_anything_is_written(raw_suite, tiny_encoders, tmp_path,
                                                                      monkeypatch, capsys):
    import pipeline.build

    real = shutil.disk_usage
    monkeypatch.setattr(pipeline.build.shutil, "disk_usage", lambda p: real(p)._replace(free=10 << 20))
    out = tmp_path / "c"
    with pytest.raises(DiskSpaceError, match="10.5 MB free.*--force"):
        build_cache(config(raw_suite, out, tiny_encoders))
    assert not out.exists()
    per_frame = v2.bytes_per_frame("float16", {"T": 197, "D": 64, "R": 64, "Q": 768, "E": 32, "S": 261})
    assert f"167 frames still to write x {per_frame} bytes per frame" in capsys.readouterr().out
    build_cache(config(raw_suite, out, tiny_encoders, force=True))
    assert open_cache(out).manifest["counts"]["frames"] == 167
    result = CliRunner().invoke(app, cache_args(raw_suite, tmp_path / "d", tiny_encoders))
    assert result.exit_code != 0 and "--force" in result.output and "Traceback" not in result.output


def test_a_full_disk_mid_build_leaves_no_valid_shard_and_the_same_command_resumes(caches, raw_suite,
                                                                                   tiny_encoders, tmp_path,
                                                                                   monkeypatch):
    import zarr

    calls, original = [0], zarr.Array.__setitem__

    def setitem(self, key, value):
        calls[0] += 1
        if calls[0] == 11:  # 8 arrays per shard: inside the second shard
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, key, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", setitem)
    out = tmp_path / "full"
    with pytest.raises(DiskFullError, match="disk is full.*00001.zarr.*run the same command again"):
        build_cache(config(raw_suite, out, tiny_encoders))
    shards = out / "shards"
    assert (shards / "00000.zarr").is_dir() and not (shards / "00001.zarr").exists()
    assert not list(shards.glob(".*tmp-*"))  # the partial shard's bytes are freed
    with pytest.raises(CacheError, match="did not finish"):
        open_cache(out)
    monkeypatch.setattr(zarr.Array, "__setitem__", original)  # space freed
    build_cache(config(raw_suite, out, tiny_encoders))
    assert tree_bytes(out) == tree_bytes(caches["float16"])


def test_a_full_disk_while_writing_the_manifest_ends_in_one_error_and_the_same_command_finishes(
        caches, raw_suite, tiny_encoders, tmp_path, monkeypatch):
    import pipeline.build as build

    original = build.atomic_write_json

    def write(path, data, **kwargs):
        if Path(path).name == "manifest.json":
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(path, data, **kwargs)

    monkeypatch.setattr(build, "atomic_write_json", write)
    out = tmp_path / "full"
    with pytest.raises(DiskFullError, match="disk is full .writing the tables and the manifest.*run the same command"):
        build_cache(config(raw_suite, out, tiny_encoders))
    with pytest.raises(CacheError, match="did not finish"):
        open_cache(out)
    monkeypatch.setattr(build, "atomic_write_json", original)  # space freed
    build_cache(config(raw_suite, out, tiny_encoders))
    assert tree_bytes(out) == tree_bytes(caches["float16"])


def test_inspect_prints_bytes_per_frame_per_array(caches):
    result = CliRunner().invoke(app, ["inspect", str(caches["int8"])])
    assert result.exit_code == 0, result.output
    rows = {line.split()[0]: line.split()[1:] for line in result.output.splitlines() if line.startswith("  ")}
    assert rows["image_tokens/primary"][1:] == ["int8"] and rows["rgb_target/wrist"][1:] == ["uint8,", "zstd"]
    tokens = float(rows["image_tokens/primary"][0].replace(",", ""))
    assert 197 * 64 < tokens < 1.1 * 197 * 64  # int8, one byte a value, plus chunk checksums and the index
    on_disk = sum(p.stat().st_size for p in (caches["int8"] / "shards").rglob("*") if p.is_file())
    frames = open_cache(caches["int8"]).manifest["counts"]["frames"]
    total = float(rows["total"][2].replace(",", ""))  # the frame arrays: all of the shards but their metadata
    assert 0.97 * on_disk / frames < total < on_disk / frames


def test_the_commands_take_the_format_and_preload_options(raw_suite, tiny_encoders, tmp_path):
    out = tmp_path / "c"
    result = CliRunner().invoke(app, cache_args(raw_suite, out, tiny_encoders, "--token-dtype", "int8",
                                                "--max-episodes", "6"))
    assert result.exit_code == 0, result.output
    assert "projected size" in result.output and open_cache(out).token_dtype == "int8"
    result = CliRunner().invoke(app, ["train", "--cache", str(out), "--out", str(tmp_path / "run"), "--preset", "tiny",
                                      "--device", "cpu", "--max-steps", "2", "--preload", "host",
                                      "--shuffle", "episode", "--shuffle-episodes", "2"])
    assert result.exit_code == 0, result.output
    assert "preload host: train split" in result.output
    recorded = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert (recorded["shuffle"], recorded["shuffle_episodes"]) == ("episode", 2)
    result = CliRunner().invoke(app, cache_args(raw_suite, tmp_path / "d", tiny_encoders, "--token-dtype", "int4"))
    assert result.exit_code != 0 and "'int4' is not one of float16, int8" in result.output


def test_two_preloaded_ranks_train_as_one_streaming_process(caches, tmp_path):
    """Every rank holds the whole train split: 2 gloo processes with --preload host reach the weights of one
    process streaming with 2 accumulated micro-batches (global batch 4 either way)."""
    one = train(TrainConfig.preset("tiny", caches=[caches["int8"]], out=tmp_path / "one", device="cpu",
                                   max_steps=3, batch_size=2, grad_accum=2, val_every=100))
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "cli", "train", "--cache", str(caches["int8"]), "--out", str(tmp_path / "two"),
                           "--preset", "tiny", "--max-steps", "3", "--batch-size", "2", "--grad-accum", "1",
                           "--device", "cpu", "--val-every", "100", "--workers", "0", "--preload", "host"],
                          cwd=Path(__file__).parents[1], env={**os.environ, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    a, b = load_file(str(one / "model.safetensors")), load_file(str(tmp_path / "two" / "checkpoints" / "last" /
                                                                  "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
