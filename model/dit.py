"""DiT building blocks (after facebookresearch/DiT models.py) over *token groups*.

The sequence is a list of groups in attention order, e.g. [context, actions, rgb]. Group g attends to groups
0..g only, so every group's output is independent of the groups after it: the action path never sees RGB
tokens, and the context never sees the noisy tokens, which makes its keys/values cacheable across flow steps.
Each group attends through its own maskless `scaled_dot_product_attention` call (fused kernels stay usable),
and carries one conditioning vector per sample, so each block's adaLN modulation is computed once per
(sample, group), by the caller, and broadcast over the group's tokens.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from timm.layers import Mlp
from torch import nn

KV = tuple[torch.Tensor, torch.Tensor]  # keys, values: (B, heads, N, head_dim) each


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class TimestepEmbedder(nn.Module):
    """Flow time tau in [0, 1] -> (B, H): sinusoidal features, then a 2-layer MLP (as DiT)."""

    def __init__(self, hidden: int, freq_dim: int = 256, scale: float = 1000.0):
        super().__init__()
        self.freq_dim = freq_dim
        self.scale = scale  # tau * 1000 spreads [0, 1] over the sinusoid periods DiT's timesteps use
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
        args = (self.scale * tau.float())[:, None] * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        return self.mlp(emb.to(self.mlp[0].weight.dtype))


class GroupAttention(nn.Module):
    """Multi-head self-attention where group g attends to [prefix, group 0, ..., group g]."""

    def __init__(self, hidden: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.proj = nn.Linear(hidden, hidden)

    def forward(self, xs: list[torch.Tensor], prefix: Optional[KV] = None) -> tuple[list[torch.Tensor], KV]:
        """xs: groups (B, N_g, H); prefix: cached K/V of earlier groups.
        Returns the groups' outputs and the K/V of prefix + all groups (the cache entry for a context pass)."""
        k_all, v_all = prefix if prefix is not None else (None, None)
        outs = []
        for x in xs:
            q, k, v = self.qkv(x).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)
            k_all = k if k_all is None else torch.cat([k_all, k], dim=2)
            v_all = v if v_all is None else torch.cat([v_all, v], dim=2)
            outs.append(self.proj(F.scaled_dot_product_attention(q, k_all, v_all).transpose(1, 2).flatten(2)))
        return outs, (k_all, v_all)


class DiTBlock(nn.Module):
    """adaLN-Zero transformer block over token groups."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = GroupAttention(hidden, heads)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio), act_layer=lambda: nn.GELU(approximate="tanh"))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(self, xs: list[torch.Tensor], mods: list[torch.Tensor],
                prefix: Optional[KV] = None) -> tuple[list[torch.Tensor], KV]:
        """xs: groups (B, N_g, H); mods: per group this block's `adaLN_modulation` output (B or 1, 6H), computed
        by the caller once per (sample, group), broadcast here over the group's tokens."""
        mods = [m.unsqueeze(1).chunk(6, dim=-1) for m in mods]  # 6 x (B or 1, 1, H) per group
        attn_out, kv = self.attn([modulate(self.norm1(x), m[0], m[1]) for x, m in zip(xs, mods)], prefix)
        out = []
        for x, a, (_, _, gate_msa, shift_mlp, scale_mlp, gate_mlp) in zip(xs, attn_out, mods):
            x = x + gate_msa * a
            out.append(x + gate_mlp * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp)))
        return out, kv


class FinalLayer(nn.Module):
    """adaLN-modulated norm, then the linear velocity head: (B, N, H) -> (B, N, out_dim)."""

    def __init__(self, hidden: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden))
        self.linear = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """mod: this layer's `adaLN_modulation` output (B or 1, 2H)."""
        shift, scale = mod.unsqueeze(1).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))
