"""WorldDiTPolicy: the network plus the normalization statistics it was trained with.

Stage two calls `compute_loss(batch)`, stage three `predict_action_chunk(obs)`; both take raw physical values
(docs/ARCHITECTURE.md, "Observation / batch contract") and the policy normalizes them.
"""

from __future__ import annotations

import json
from typing import Any, Optional

import torch
from torch import nn

from .config import WorldDiTConfig
from .flow import draw, flow_matching_loss, sample_actions
from .batch import ACTIONS, CAMERAS, RGB_TARGET, STATE_EE, STATES, TEXT_EMBEDS
from .worlddit import WorldDiT

STD_FLOOR = 1e-2  # a (near-)constant dimension would otherwise blow up to huge normalized values
NORMALIZED = ("action", *STATES)


class Standardize(nn.Module):
    """x -> (x - mean) / max(std, STD_FLOOR) and back; the statistics are buffers, so they travel with weights."""

    def __init__(self, mean: list[float], std: list[float]):
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).clamp_min(STD_FLOOR))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.to(self.mean) - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.mean) * self.std + self.mean


class WorldDiTPolicy(nn.Module):
    def __init__(self, config: WorldDiTConfig, stats: dict[str, Any]):
        super().__init__()
        missing = [k for k in NORMALIZED if k not in stats]
        if missing:
            raise KeyError(f"normalization stats lack {missing}; expected the cache manifest's 'stats'")
        self.config = config
        self.stats = json.loads(json.dumps(stats))  # a plain-JSON copy: it is saved beside the weights
        self.normalizers = nn.ModuleDict(
            {k: Standardize(stats[k]["mean"], stats[k]["std"]) for k in NORMALIZED})
        self.net = WorldDiT(config)

    def normalize_obs(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw obs -> network inputs: states standardized, everything cast to the network's dtype and device."""
        cfg, ref = self.config, self.net.text_proj.weight
        for name in CAMERAS:
            if tuple(obs[name].shape[-2:]) != (1 + cfg.num_patches, cfg.token_dim):
                raise ValueError(f"{name} has shape {tuple(obs[name].shape)}; the config expects "
                                 f"(B, C, {1 + cfg.num_patches}, {cfg.token_dim}) (num_patches, token_dim)")
        out = {name: obs[name].to(ref) for name in (*CAMERAS, TEXT_EMBEDS)}
        for name in STATES:
            out[name] = self.normalizers[name](obs[name]).to(ref)
        return out

    def compute_loss(self, batch: dict[str, torch.Tensor],
                     generator: Optional[torch.Generator] = None) -> dict[str, torch.Tensor]:
        """Flow-matching loss on a raw batch: {"loss", "loss_action", "loss_rgb"} (scalars)."""
        obs = self.normalize_obs(batch)
        if self.training and self.config.state_noise > 0:  # a regularizer, like dropout: off in eval()
            for name in STATES:
                obs[name] = obs[name] + self.config.state_noise * draw(torch.randn, obs[name].shape, obs[name],
                                                                       generator)
        ref = obs[STATE_EE]
        actions = self.normalizers["action"](batch[ACTIONS]).to(ref)
        rgb = batch[RGB_TARGET].to(ref) if self.config.use_rgb else None
        return flow_matching_loss(self.net, obs, actions, rgb, generator)

    def forward(self, batch: dict[str, torch.Tensor],
                generator: Optional[torch.Generator] = None) -> dict[str, torch.Tensor]:
        """= compute_loss, so that a DDP-wrapped policy, `ddp(batch)`, syncs its gradients."""
        return self.compute_loss(batch, generator)

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, torch.Tensor], num_steps: Optional[int] = None,
                             generator: Optional[torch.Generator] = None,
                             noise: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Raw obs -> raw action chunk (B, H, 7), float32, via the context-cached Euler sampler (from `noise`,
        the normalized x_0 (B, H, 7), when given)."""
        x = sample_actions(self.net, self.normalize_obs(obs), num_steps or self.config.num_flow_steps, generator,
                           noise=noise)
        return self.normalizers["action"].inverse(x)
