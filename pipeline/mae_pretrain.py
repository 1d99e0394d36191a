"""`worlddit pretrain-encoder`: pretrain a timm ViT as a masked autoencoder (He et al. 2022) on simulator
frames, so a small frozen image encoder can be had without a download. Its weights are saved in timm's layout
as a safetensors file and then used like any other encoder (`worlddit cache --image-weights FILE`), with the
checksum recorded in the manifest.

The images are exactly what stage one feeds the encoder (`preprocess_frames`), and the reconstruction target
is the per-patch normalized patchify of `pipeline.preprocess` over all 196 patches (norm_pix_loss)."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from common.progress import progress

from common.devices import resolve_device
from common.files import atomic_write
from pipeline.sources.libero_hdf5 import FRAME_KEYS, FRAMES_SUFFIX, LiberoFile, read_frames_file
from pipeline.preprocess import TARGET_PATCH_DIM, normalize_patches, patchify, preprocess_frames
from pipeline.tiny_encoders import TINY_VIT


@dataclass
class MAEConfig:
    sources: list[Path]           # directories of raw task files (*_demo.hdf5) and/or frames files (*_frames.hdf5)
    out: Path                     # the encoder's safetensors file
    encoder: str = TINY_VIT       # any timm ViT with patch 16 at 224
    steps: int = 3000             # optimizer steps
    batch_size: int = 64          # images per step
    lr: float = 1e-3              # peak AdamW learning rate (linear warmup, cosine decay)
    weight_decay: float = 0.05
    warmup_steps: int = 100
    mask_ratio: float = 0.75      # share of patches hidden from the encoder (MAE)
    decoder_dim: int = 64         # the light decoder, dropped after pretraining
    decoder_depth: int = 2
    decoder_heads: int = 2
    frame_stride: int = 2         # every n-th frame of every demo, both cameras (frames files: all their frames)
    seed: int = 0                 # initialization, masks and batch order
    device: str = "auto"          # common.devices: auto | cpu | cuda | cuda:N


class MaskedAutoencoder(nn.Module):
    """A timm ViT encoder over the visible 25% of patches + a light decoder that predicts the masked ones."""

    def __init__(self, encoder: nn.Module, decoder_dim: int, decoder_depth: int, decoder_heads: int):
        from timm.models.vision_transformer import Block

        super().__init__()
        self.encoder = encoder
        n = encoder.patch_embed.num_patches
        self.decoder_embed = nn.Linear(encoder.embed_dim, decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, decoder_dim))
        self.decoder_pos = nn.Parameter(torch.zeros(1, 1 + n, decoder_dim))
        self.decoder = nn.Sequential(*[Block(decoder_dim, decoder_heads, mlp_ratio=4.0) for _ in range(decoder_depth)])
        self.decoder_norm = nn.LayerNorm(decoder_dim)
        self.decoder_pred = nn.Linear(decoder_dim, TARGET_PATCH_DIM)
        nn.init.normal_(self.mask_token, std=0.02)
        nn.init.trunc_normal_(self.decoder_pos, std=0.02)

    def forward(self, images: torch.Tensor, mask_ratio: float, generator: torch.Generator | None = None):
        """(B, 3, 224, 224) -> mean squared error on the masked patches' normalized pixels."""
        enc = self.encoder
        x = enc._pos_embed(enc.patch_embed(images))  # (B, 1 + N, D): CLS first, position embeddings added
        b, n = x.shape[0], x.shape[1] - 1
        keep = int(round(n * (1 - mask_ratio)))
        # drawn on the generator's device (a CPU generator seeds CPU and CUDA runs alike), then moved
        noise = torch.rand(b, n, generator=generator, device=generator.device if generator else x.device)
        order = noise.to(x.device).argsort(dim=1)
        visible = order[:, :keep]
        x = torch.cat([x[:, :1], x[:, 1:].gather(1, visible[..., None].expand(-1, -1, x.shape[-1]))], dim=1)
        x = enc.norm(enc.blocks(enc.norm_pre(x)))
        y = self.decoder_embed(x)
        full = self.mask_token.expand(b, n, -1).clone()
        full.scatter_(1, visible[..., None].expand(-1, -1, y.shape[-1]), y[:, 1:])
        y = torch.cat([y[:, :1], full], dim=1) + self.decoder_pos
        pred = self.decoder_pred(self.decoder_norm(self.decoder(y)))[:, 1:]  # (B, N, 768)
        target = normalize_patches(patchify(images))
        masked = torch.ones(b, n, device=x.device, dtype=torch.bool)
        masked.scatter_(1, visible, False)
        return ((pred - target) ** 2).mean(-1)[masked].mean()


def load_frames(sources: list[Path], stride: int) -> torch.Tensor:
    """Both cameras' frames, preprocessed once: (N, 3, 224, 224) float16. From each source directory, every
    `stride`-th frame of every demo of its `*_demo.hdf5` files and every frame of its `*_frames.hdf5` files
    (`worlddit demo-frames`, already rendered at a stride)."""
    out = []
    for source in map(Path, sources):
        demo_files, frame_files = sorted(source.glob("*_demo.hdf5")), sorted(source.glob(f"*{FRAMES_SUFFIX}"))
        if not demo_files and not frame_files:
            raise FileNotFoundError(f"{source}: no *_demo.hdf5 or *{FRAMES_SUFFIX} files to pretrain on")
        for path in progress(frame_files, desc=f"loading frames of {source}", unit="file", disable=not frame_files):
            frames, convention = read_frames_file(path)
            out += [preprocess_frames(frames[key][i:i + 256], convention).to(torch.float16)  # bounded float32
                    for key in FRAME_KEYS for i in range(0, len(frames[key]), 256)]
        for f in progress([LiberoFile(p) for p in demo_files], desc=f"loading demos of {source}", unit="file",
                      disable=not demo_files):
            for key in f.demo_keys:
                demo = f.load(key, keys=FRAME_KEYS)
                for frames in (demo.agentview_rgb[::stride], demo.eye_in_hand_rgb[::stride]):
                    out.append(preprocess_frames(frames, f.image_convention).to(torch.float16))
    return torch.cat(out)


def pretrain_encoder(cfg: MAEConfig) -> Path:
    import timm
    from safetensors.torch import save_file

    out = Path(cfg.out)
    settings = json.loads(json.dumps(asdict(cfg), default=str))
    record = out.with_suffix(".json")
    if out.is_file() and record.is_file() and json.loads(record.read_text()).get("settings") == settings:
        # A rerun (make demo after a crash) keeps the weights: caches and checkpoints name them by checksum.
        print(f"[pretrain-encoder] {out} was pretrained with these settings ({record.name}); nothing to do")
        return out
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    images = load_frames(cfg.sources, cfg.frame_stride)
    encoder = timm.create_model(cfg.encoder, pretrained=False, num_classes=0)
    mae = MaskedAutoencoder(encoder, cfg.decoder_dim, cfg.decoder_depth, cfg.decoder_heads).to(device)
    decay = [p for n, p in mae.named_parameters() if p.ndim >= 2 and "pos" not in n and "token" not in n]
    rest = [p for n, p in mae.named_parameters() if not (p.ndim >= 2 and "pos" not in n and "token" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0}],
                            lr=cfg.lr, betas=(0.9, 0.95))
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / cfg.warmup_steps) * 0.5 * (
        1 + math.cos(math.pi * min(1.0, s / cfg.steps))))
    gen = torch.Generator().manual_seed(cfg.seed)
    bar = progress(range(cfg.steps), desc=f"MAE pretraining {cfg.encoder} on {len(images)} frames", unit="step")
    start, losses = time.perf_counter(), []
    for step in bar:
        idx = torch.randint(len(images), (cfg.batch_size,), generator=gen)
        batch = images[idx].to(device, torch.float32, non_blocking=True)
        loss = mae(batch, cfg.mask_ratio, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        schedule.step()
        losses.append(loss.item())
        if step % 20 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    atomic_write(out, lambda tmp: save_file(tensors, str(tmp)))
    summary = {"settings": settings, "frames": len(images), "first_loss": float(np.mean(losses[:20])),
               "final_loss": float(np.mean(losses[-20:])), "seconds": round(time.perf_counter() - start, 1)}
    record.write_text(json.dumps(summary, indent=1))
    print(f"[pretrain-encoder] {out}: loss {summary['first_loss']:.4f} -> {summary['final_loss']:.4f} "
          f"in {summary['seconds']} s; use: --image-encoder {cfg.encoder} --image-weights {out}")
    return out
