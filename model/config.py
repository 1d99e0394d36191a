"""The network's typed configuration and its presets (`paper`, `tiny`, `demo`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from common.errors import ConfigError
from common.window import CONTEXT_STEPS, HORIZON

# How a flow-matching term reduces its squared errors: "mean" over all elements (each term's scale independent
# of its size), or "sum" per sample then mean over the batch (the paper's squared norms ||v - u||^2).
LOSS_REDUCTIONS = ("mean", "sum")


@dataclass
class WorldDiTConfig:
    # conditioning inputs (widths come from the cache's encoders, never hard-coded elsewhere)
    token_dim: int = 768              # D: image token width of the frozen image encoder
    num_patches: int = 196            # P: patch tokens per frame after the CLS token
    text_dim: int = 512               # E: width of the text encoder's text_embeds
    # DiT backbone
    hidden: int = 1024
    depth: int = 4
    heads: int = 16
    mlp_ratio: float = 4.0
    num_registers: int = 4
    # window
    context_steps: int = CONTEXT_STEPS  # C
    horizon: int = HORIZON              # H: action chunk length
    action_dim: int = 7
    # world objective (RGB patches of both cameras at step i + H)
    rgb_patches_per_camera: int = 64
    rgb_patch_dim: int = 768
    # Perceiver Resampler (shared by both cameras)
    num_latents: int = 6              # K
    resampler_depth: int = 3
    resampler_heads: int = 8
    resampler_head_dim: int = 64
    # flow matching
    num_flow_steps: int = 20
    w_action: float = 0.1
    w_rgb: float = 0.001
    loss_reduction: str = "mean"      # LOSS_REDUCTIONS; "sum" scales L_action by H x 7 and L_rgb by 128 x 768
    # training only: std of Gaussian noise added to the standardized state inputs. With few demonstrations the
    # exact eef position identifies where a demonstration was, so an unregularized network can imitate from the
    # state alone and ignore the cameras (docs/DEMO_RESULTS.md).
    state_noise: float = 0.0
    use_rgb: bool = True              # world objective on/off (ablations); off drops the RGB modules

    def __post_init__(self) -> None:
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if self.loss_reduction not in LOSS_REDUCTIONS:
            raise ValueError(f"loss_reduction {self.loss_reduction!r}: choose from {LOSS_REDUCTIONS}")

    @property
    def context_tokens(self) -> int:
        """Registers, text, then per context step [state, 2 cameras x (CLS + K latents)]."""
        return self.num_registers + 1 + self.context_steps * (1 + 2 * (1 + self.num_latents))

    @property
    def rgb_tokens(self) -> int:
        return 2 * self.rgb_patches_per_camera

    @classmethod
    def paper(cls, **overrides: Any) -> "WorldDiTConfig":
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> "WorldDiTConfig":
        """Same token structure as the paper, narrow widths: for tests and CPU smoke runs. Encoder widths
        default to those of the tiny random test encoders (64, 32); pass the cache's real values."""
        small = dict(token_dim=64, text_dim=32, hidden=64, depth=2, heads=4, num_latents=2, resampler_depth=1,
                     resampler_heads=2, resampler_head_dim=16)
        return cls(**{**small, **overrides})

    @classmethod
    def demo(cls, **overrides: Any) -> "WorldDiTConfig":
        """The CPU demo's network: tiny widths, but the paper's K = 6 latents per image and 3 blocks, so the
        context can say where the objects are (with tiny's K = 2 it does not locate them well enough to grasp)."""
        return cls.tiny(**{"num_latents": 6, "depth": 3, **overrides})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "WorldDiTConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown WorldDiTConfig fields {sorted(unknown)}: written by another version of this "
                              f"code")
        return cls(**data)


# name -> factory taking overrides, e.g. PRESETS["tiny"](token_dim=192)
PRESETS = {"paper": WorldDiTConfig.paper, "tiny": WorldDiTConfig.tiny, "demo": WorldDiTConfig.demo}
