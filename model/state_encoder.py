"""Robot-state encoder: one token per context step from the arm (eef pose) and gripper states."""

from __future__ import annotations

import torch
from torch import nn


class StateEncoder(nn.Module):
    """Arm and gripper are embedded separately (different units and scales), concatenated, projected."""

    def __init__(self, hidden: int, arm_dim: int = 6, gripper_dim: int = 2):
        super().__init__()
        self.arm = nn.Linear(arm_dim, hidden)
        self.gripper = nn.Linear(gripper_dim, hidden)
        # the nonlinearity keeps the two linear stages from collapsing into one Linear(8 -> H)
        self.proj = nn.Sequential(nn.SiLU(), nn.Linear(2 * hidden, hidden))

    def forward(self, arm: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
        """arm (..., 6), gripper (..., 2) normalized -> (..., H)."""
        return self.proj(torch.cat([self.arm(arm), self.gripper(gripper)], dim=-1))
