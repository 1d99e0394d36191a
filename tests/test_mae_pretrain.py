"""MAE pretraining of the small image encoder: masking arithmetic, learning, its frame sources (raw demos and
frames files), and a loadable weights file."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import timm
import torch
from typer.testing import CliRunner

from cli import app
from pipeline.encoders import load_image_encoder
from pipeline.sources.libero_hdf5 import (
    FRAME_KEYS, FRAMES_SUFFIX, LiberoFile, LiberoFormatError, find_task_files, read_frames_file, write_frames_file,
)
from pipeline.mae_pretrain import MaskedAutoencoder, load_frames
from pipeline.synthetic import make_raw_suite
from pipeline.tiny_encoders import TINY_VIT


def test_mae_learns_a_fixed_batch():
    torch.manual_seed(0)
    mae = MaskedAutoencoder(timm.create_model(TINY_VIT), decoder_dim=32, decoder_depth=1, decoder_heads=2)
    images = torch.nn.functional.interpolate(torch.randn(4, 3, 6, 6), size=224, mode="bicubic")  # smooth
    opt = torch.optim.AdamW(mae.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss = mae(images, 0.75, generator=torch.Generator().manual_seed(0))
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.75 * first


def test_pretrain_encoder_writes_weights_the_cache_can_load(tmp_path):
    raw = make_raw_suite(tmp_path / "raw", [[12]])
    out = tmp_path / "mae.safetensors"
    result = CliRunner().invoke(app, ["pretrain-encoder", str(raw), "--out", str(out), "--steps", "3",
                                      "--batch-size", "4", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    encoder = load_image_encoder(TINY_VIT, weights=out)
    assert encoder.identity["source"] == "file"
    assert encoder.identity["checksum"] != load_image_encoder(TINY_VIT, random=True).identity["checksum"]
    assert (tmp_path / "mae.json").is_file()
    # a rerun with the same settings keeps the weights (caches name them by checksum); other settings retrain
    weights = out.read_bytes()
    again = CliRunner().invoke(app, ["pretrain-encoder", str(raw), "--out", str(out), "--steps", "3",
                                     "--batch-size", "4", "--device", "cpu"])
    assert again.exit_code == 0 and "nothing to do" in again.output and out.read_bytes() == weights
    other = CliRunner().invoke(app, ["pretrain-encoder", str(raw), "--out", str(out), "--steps", "3",
                                     "--batch-size", "4", "--device", "cpu", "--seed", "1"])
    assert other.exit_code == 0 and "nothing to do" not in other.output and out.read_bytes() != weights


def test_frames_files_are_read_like_the_demos_they_hold_and_sources_add_up(tmp_path):
    raw = make_raw_suite(tmp_path / "raw", [[12]])
    demo = LiberoFile(find_task_files(raw)[0]).load("demo_0", keys=FRAME_KEYS)
    frames_dir = tmp_path / "frames"
    frames_dir.mkdir()
    # every 2nd raw frame, as `worlddit demo-frames --stride 2` would render it: the same images must come out
    write_frames_file(frames_dir / f"task{FRAMES_SUFFIX}", {k: getattr(demo, k)[::2] for k in FRAME_KEYS},
                      image_convention="opengl", attrs={"stride": 2})
    from_demos, from_frames = load_frames([raw], stride=2), load_frames([frames_dir], stride=2)
    assert from_demos.shape == (12, 3, 224, 224)  # 6 frames x 2 cameras
    torch.testing.assert_close(from_frames, from_demos, rtol=0, atol=0)
    assert len(load_frames([raw, frames_dir], stride=3)) == 8 + 12
    with pytest.raises(FileNotFoundError, match="no \\*_demo.hdf5 or \\*_frames.hdf5"):
        load_frames([tmp_path], stride=2)


def test_a_frames_file_with_cameras_of_different_lengths_is_refused(tmp_path):
    frame = np.zeros((1, 8, 8, 3), np.uint8)
    path = tmp_path / f"task{FRAMES_SUFFIX}"
    write_frames_file(path, {"agentview_rgb": np.repeat(frame, 3, 0), "eye_in_hand_rgb": np.repeat(frame, 2, 0)},
                      image_convention="opengl", attrs={})
    with pytest.raises(LiberoFormatError, match="different lengths"):
        read_frames_file(path)


def test_a_frames_file_of_a_type_numpy_cannot_hold_is_refused(tmp_path):
    frame = np.zeros((2, 8, 8, 3), np.uint8)
    path = tmp_path / f"task{FRAMES_SUFFIX}"
    write_frames_file(path, {k: frame for k in FRAME_KEYS}, image_convention="opengl", attrs={})
    with h5py.File(path, "a") as f:  # an HDF5 time type: h5py has no numpy dtype for it
        del f[FRAME_KEYS[0]]
        h5py.h5d.create(f.id, FRAME_KEYS[0].encode(), h5py.h5t.UNIX_D32LE, h5py.h5s.create_simple(frame.shape))
    with pytest.raises(LiberoFormatError, match="No NumPy equivalent"):
        read_frames_file(path)
