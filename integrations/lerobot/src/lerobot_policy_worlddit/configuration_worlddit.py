"""LeRobot's config of a WorldDiT policy (`"type": "worlddit"`), as `worlddit export-lerobot` writes it.

The network settings, normalization statistics and encoders' identity are the exported checkpoint's; the rest
says how LeRobot's observations map onto this project's inputs. Inference settings can be overridden on
LeRobot's command line (`--policy.ensemble_k=0.05`, `--policy.device=cpu`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PreTrainedConfig

from evaluation.export_lerobot import (
    LEROBOT_IMAGE_CONVENTION, POLICY_TYPE, PRIMARY_IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY,
)
from simulator.protocol import ENSEMBLE_K, EXECUTED_ACTIONS

IMAGE_CONVENTIONS = ("opengl", "opencv")  # pipeline.preprocess.upright: upside down, upright
TRAIN_WITH = ("WorldDiT trains from its own cache, not through LeRobot: use `worlddit train`, then "
              "`worlddit export-lerobot` for a folder LeRobot loads")


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class WorldDiTConfig(PreTrainedConfig):
    """A WorldDiT policy under LeRobot: one observation per call; the policy keeps its own context window."""

    network: dict[str, Any] = field(default_factory=dict)  # the network's config (model.config.WorldDiTConfig)
    stats: dict[str, Any] = field(default_factory=dict)  # the normalization statistics it was trained with
    encoders: dict[str, Any] = field(default_factory=dict)  # frozen encoders: files in the folder, checksums
    instructions: dict[str, str] = field(default_factory=dict)  # LeRobot's task text -> the instruction trained on
    ensemble_k: float = ENSEMBLE_K  # temporal ensembling weights exp(-k i), i = 0 the oldest prediction
    seed: int = 0  # the run's seed of the sampler noise (one generator per episode), as `worlddit eval --seed`
    # The LIBERO suite lerobot-eval runs (the same as --env.task): each episode's noise is then seeded as
    # `worlddit eval` seeds it, by (seed, suite, task, init state); None: seeds drawn from `seed` in start order.
    suite: str | None = None
    image_convention: str = LEROBOT_IMAGE_CONVENTION  # how the frames arrive: 'opencv' upright, 'opengl' flipped
    primary_image_key: str = PRIMARY_IMAGE_KEY  # the agentview camera (B, 3, H, W), float in [0, 1]
    wrist_image_key: str = WRIST_IMAGE_KEY  # the eye-in-hand camera
    state_key: str = STATE_KEY  # (B, 8): eef position (3), axis-angle (3), finger positions (2)
    source: dict[str, Any] = field(default_factory=dict)  # the worlddit checkpoint exported (provenance only)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.image_convention not in IMAGE_CONVENTIONS:
            raise ValueError(f"image_convention {self.image_convention!r}: expected one of "
                             f"{', '.join(IMAGE_CONVENTIONS)}")
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps {self.n_obs_steps}: the policy takes one observation per call and "
                             f"keeps its own context of {self.network.get('context_steps')} steps")

    @property
    def chunk_size(self) -> int:
        """Actions per predicted chunk (the network's horizon)."""
        return int(self.network["horizon"])

    @property
    def n_action_steps(self) -> int:
        """Actions executed before replanning; every executed action is the ensemble over the chunks covering it."""
        return EXECUTED_ACTIONS

    def validate_features(self) -> None:
        want = {self.primary_image_key: FeatureType.VISUAL, self.wrist_image_key: FeatureType.VISUAL,
                self.state_key: FeatureType.STATE}
        got = {key: ft.type for key, ft in (self.input_features or {}).items()}
        wrong = [f"{key} ({kind.name})" for key, kind in want.items() if got.get(key) is not kind]
        if wrong:
            raise ValueError(f"a WorldDiT policy needs the inputs {', '.join(wrong)}; the config has "
                             f"{', '.join(sorted(got)) or 'none'} (LeRobot's --rename_map maps other names)")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError(TRAIN_WITH)

    def get_scheduler_preset(self):
        raise NotImplementedError(TRAIN_WITH)
