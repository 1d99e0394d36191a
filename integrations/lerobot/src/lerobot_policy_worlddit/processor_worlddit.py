"""LeRobot's pre- and post-processors of a WorldDiT policy: rename, batch and move to the device on the way in,
back to the CPU on the way out. No normalizer: the policy standardizes with the statistics in its own weights
(LeRobot's dataset statistics are not used), so LeRobot and `worlddit eval` feed the network the same values."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep, DeviceProcessorStep, PolicyAction, PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
)
from lerobot.processor.factory import make_policy_processor_pipelines

from lerobot_policy_worlddit.configuration_worlddit import WorldDiTConfig

Pipelines = tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
                  PolicyProcessorPipeline[PolicyAction, PolicyAction]]


def make_worlddit_pre_post_processors(config: WorldDiTConfig,
                                      dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None) -> Pipelines:
    """LeRobot passes `dataset_stats`; they are not used (the module docstring says why)."""
    return make_policy_processor_pipelines(
        input_steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
                     DeviceProcessorStep(device=config.device)],
        output_steps=[DeviceProcessorStep(device="cpu")])
