"""WorldDiT: the trainable network. Frozen image/text features + robot state in, flow velocities out.

Token groups, in attention order (see dit.py; each attends to itself and the groups before it):
  context  4 registers, text, then per context step [state, primary CLS, primary latents, wrist CLS, wrist
           latents]                                                     conditioned on a learned "clean" vector
  actions  H noisy action tokens                                        conditioned on the action flow time
  rgb      2 x 64 noisy RGB patch tokens (training only)                conditioned on the RGB flow time
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from .config import WorldDiTConfig
from .dit import KV, DiTBlock, FinalLayer, TimestepEmbedder
from .resampler import PerceiverResampler
from .batch import CAMERAS, STATE_EE, STATE_GRIPPER, TEXT_EMBEDS
from .state_encoder import StateEncoder


@dataclass
class Conditioning:
    """One token group's adaLN modulations: per block (N, 6H) and its head's (N, 2H) (None for the context).
    N = B, or 1 when shared by the whole batch (the clean context; a sampler step)."""
    blocks: list[torch.Tensor]
    head: Optional[torch.Tensor] = None

    def __getitem__(self, i: int) -> "Conditioning":
        """Row i, kept as a batch of 1: the step i of a schedule conditioned all at once."""
        return Conditioning([m[i:i + 1] for m in self.blocks], None if self.head is None else self.head[i:i + 1])


class WorldDiT(nn.Module):
    """Inputs are normalized: obs per docs/ARCHITECTURE.md (states standardized), x_* the noisy targets."""

    def __init__(self, config: WorldDiTConfig):
        super().__init__()
        self.config = cfg = config
        h = cfg.hidden
        # context encoders
        self.resampler = PerceiverResampler(cfg.token_dim, cfg.resampler_depth, cfg.resampler_heads,
                                            cfg.resampler_head_dim, cfg.num_latents)
        self.cls_proj = nn.Linear(cfg.token_dim, h)
        self.latent_proj = nn.Linear(cfg.token_dim, h)
        self.state_encoder = StateEncoder(h)
        self.text_proj = nn.Linear(cfg.text_dim, h)
        self.registers = nn.Parameter(torch.zeros(cfg.num_registers, h))
        self.step_embed = nn.Parameter(torch.zeros(cfg.context_steps, 1, h))  # shared by a step's tokens
        self.slot_embed = nn.Parameter(torch.zeros(1 + cfg.num_latents, h))   # CLS, latent 0..K-1 of a camera
        self.camera_embed = nn.Parameter(torch.zeros(2, 1, h))                # primary, wrist (context and RGB)
        self.clean_embed = nn.Parameter(torch.zeros(1, h))                    # conditioning of context tokens
        # noisy inputs, flow time, heads
        self.action_in = nn.Linear(cfg.action_dim, h)
        self.action_pos = nn.Parameter(torch.zeros(cfg.horizon, h))
        self.t_embedder = TimestepEmbedder(h)
        self.blocks = nn.ModuleList(DiTBlock(h, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.action_head = FinalLayer(h, cfg.action_dim)
        if cfg.use_rgb:
            self.rgb_in = nn.Linear(cfg.rgb_patch_dim, h)
            self.rgb_pos = nn.Parameter(torch.zeros(cfg.rgb_patches_per_camera, h))  # plus camera_embed
            self.rgb_head = FinalLayer(h, cfg.rgb_patch_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT init: xavier linears, small embeddings, zero adaLN modulation and heads (blocks start as identity)."""
        def basic(m: nn.Module) -> None:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        self.apply(basic)
        rgb = self.config.use_rgb
        for p in [self.registers, self.step_embed, self.slot_embed, self.camera_embed, self.clean_embed,
                  self.action_pos, self.resampler.latents] + ([self.rgb_pos] if rgb else []):
            nn.init.normal_(p, std=0.02)
        for m in self.t_embedder.mlp[::2]:
            nn.init.normal_(m.weight, std=0.02)
        heads = [self.action_head] + ([self.rgb_head] if rgb else [])
        zeroed = [block.adaLN_modulation[-1] for block in self.blocks]
        zeroed += [layer for head in heads for layer in (head.adaLN_modulation[-1], head.linear)]
        for m in zeroed:
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    # ---- tokens ----------------------------------------------------------------------------------------
    def context_tokens(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs -> (B, Nc, H) context tokens, Nc = config.context_tokens."""
        tokens = torch.stack([obs[name] for name in CAMERAS], dim=1)                  # (B, 2, C, 1 + P, D)
        b, _, c = tokens.shape[:3]
        latents = self.resampler(tokens[..., 1:, :].flatten(0, 2)).unflatten(0, (b, 2, c))  # (B, 2, C, K, D)
        cams = torch.cat([self.cls_proj(tokens[..., :1, :]), self.latent_proj(latents)], dim=3)
        cams = cams + self.slot_embed + self.camera_embed[:, None]                    # (B, 2, C, 1 + K, H)
        state = self.state_encoder(obs[STATE_EE], obs[STATE_GRIPPER])[:, :, None]  # (B, C, 1, H)
        steps = torch.cat([state, cams[:, 0], cams[:, 1]], dim=2) + self.step_embed[:c]  # (B, C, 15, H)
        text = self.text_proj(obs[TEXT_EMBEDS])[:, None]                              # (B, 1, H)
        return torch.cat([self.registers.expand(b, -1, -1), text, steps.flatten(1, 2)], dim=1)

    def action_tokens(self, x_action: torch.Tensor) -> torch.Tensor:
        """(B, H, 7) noisy normalized actions -> (B, H, hidden)."""
        return self.action_in(x_action) + self.action_pos

    def rgb_tokens(self, x_rgb: torch.Tensor) -> torch.Tensor:
        """(B, 2 * 64, 768) noisy RGB patches, primary then wrist -> (B, 128, hidden)."""
        pos = (self.rgb_pos + self.camera_embed).flatten(0, 1)                        # (2 * 64, H)
        return self.rgb_in(x_rgb) + pos

    # ---- passes ----------------------------------------------------------------------------------------
    def forward(self, obs: dict[str, torch.Tensor], x_action: torch.Tensor, tau_action: torch.Tensor,
                x_rgb: Optional[torch.Tensor] = None, tau_rgb: Optional[torch.Tensor] = None,
                ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """Training pass: encoders, then the whole sequence. tau_* (B,) in [0, 1].
        Returns action velocity (B, H, 7) and RGB velocity (B, 128, 768), or None without x_rgb."""
        return self.denoise(self.context_tokens(obs), x_action, tau_action, x_rgb, tau_rgb)

    def conditioning(self, c: torch.Tensor, head: Optional[FinalLayer] = None) -> Conditioning:
        """Conditioning vectors (N, H) -> every block's (and the head's) modulation, once per (sample, group)."""
        return Conditioning([block.adaLN_modulation(c) for block in self.blocks],
                            None if head is None else head.adaLN_modulation(c))

    def action_conditioning(self, tau: torch.Tensor) -> Conditioning:
        """Action flow times (N,) -> modulations; the sampler conditions its whole schedule at once."""
        return self.conditioning(self.t_embedder(tau), self.action_head)

    def denoise(self, context: torch.Tensor, x_action: torch.Tensor, tau_action: torch.Tensor,
                x_rgb: Optional[torch.Tensor] = None, tau_rgb: Optional[torch.Tensor] = None,
                ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """The DiT over the whole sequence [context (B, Nc, H), actions, rgb?]: the reference the cache is
        tested against."""
        xs = [context, self.action_tokens(x_action)]
        conds = [self.conditioning(self.clean_embed), self.action_conditioning(tau_action)]
        if x_rgb is not None:
            xs.append(self.rgb_tokens(x_rgb))
            conds.append(self.conditioning(self.t_embedder(tau_rgb), self.rgb_head))
        for i, block in enumerate(self.blocks):
            xs, _ = block(xs, [cond.blocks[i] for cond in conds])
        v_rgb = self.rgb_head(xs[2], conds[2].head) if x_rgb is not None else None
        return self.action_head(xs[1], conds[1].head), v_rgb

    def context_cache(self, context: torch.Tensor) -> list[KV]:
        """Runs the context group (B, Nc, H) alone: its per-layer K/V do not depend on the flow state, so they
        are computed once per control step."""
        xs, cond, cache = [context], self.conditioning(self.clean_embed), []
        for block, mod in zip(self.blocks, cond.blocks):
            xs, kv = block(xs, [mod], prefix=None)
            cache.append(kv)
        return cache

    def action_velocity(self, cache: list[KV], x_action: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        """Action tokens (B, H, 7) only, attending to the cached context K/V; cond from `action_conditioning`.
        Returns the (B, H, 7) velocity (once per Euler step)."""
        xs = [self.action_tokens(x_action)]
        for block, kv, mod in zip(self.blocks, cache, cond.blocks):
            xs, _ = block(xs, [mod], prefix=kv)
        return self.action_head(xs[0], cond.head)
