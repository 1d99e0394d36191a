"""MAE pretraining of the small image encoder: masking arithmetic, learning, and a loadable weights file."""

from __future__ import annotations

import timm
import torch
from typer.testing import CliRunner

from cli import app
from pipeline.encoders import load_image_encoder
from pipeline.mae_pretrain import MaskedAutoencoder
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
    assert loss.item() < 0.75 * first  # measured: 1.35 -> 0.88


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
