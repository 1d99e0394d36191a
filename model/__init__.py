"""The WorldDiT network: config presets, resampler, state encoder, DiT over token groups, flow matching,
the context-cached sampler, the policy (normalization + loss + actions) and its checkpoint I/O.
Pure torch/timm: nothing of the pipeline, trainer or evaluator."""

from .config import PRESETS, WorldDiTConfig
from .io import load_policy, save_policy
from .policy import WorldDiTPolicy
from .worlddit import WorldDiT

__all__ = ["PRESETS", "WorldDiT", "WorldDiTConfig", "WorldDiTPolicy", "load_policy", "save_policy"]
