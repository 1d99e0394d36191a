"""Rectified-flow matching: the per-modality loss and the Euler sampler (tau = 0 noise -> tau = 1 data)."""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn.functional as F

from .config import WorldDiTConfig
from .worlddit import WorldDiT

Velocity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x_tau, tau (B,)) -> v


def _draw(sample: Callable, shape: tuple[int, ...], like: torch.Tensor,
          generator: Optional[torch.Generator]) -> torch.Tensor:
    """torch.randn / torch.rand on the generator's device, then moved to `like`'s device and dtype: a CPU
    generator seeds CPU and CUDA runs alike."""
    device = generator.device if generator is not None else like.device
    return sample(shape, generator=generator, device=device).to(like)


def noisy_pair(y: torch.Tensor, generator: Optional[torch.Generator] = None):
    """y (B, ...) -> x_tau = (1 - tau) eps + tau y, tau (B,) ~ U[0, 1], target velocity y - eps."""
    eps = _draw(torch.randn, y.shape, y, generator)
    tau = _draw(torch.rand, y.shape[:1], y, generator)
    t = tau.view(-1, *([1] * (y.dim() - 1)))
    return (1 - t) * eps + t * y, tau, y - eps


def flow_matching_loss(net: WorldDiT, obs: dict[str, torch.Tensor], actions: torch.Tensor,
                       rgb_target: Optional[torch.Tensor], config: WorldDiTConfig,
                       generator: Optional[torch.Generator] = None) -> dict[str, torch.Tensor]:
    """Normalized actions (B, H, 7) and RGB targets (B, 128, 768), each with its own tau.
    Returns {"loss": w_action * L_action + w_rgb * L_rgb, "loss_action", "loss_rgb"} (L_rgb = 0 without RGB)."""
    x_a, tau_a, target_a = noisy_pair(actions, generator)
    if config.use_rgb:
        x_r, tau_r, target_r = noisy_pair(rgb_target, generator)
        v_a, v_r = net(obs, x_a, tau_a, x_r, tau_r)
        loss_rgb = F.mse_loss(v_r.float(), target_r.float())
    else:
        v_a, _ = net(obs, x_a, tau_a)
        loss_rgb = torch.zeros((), device=actions.device)
    loss_action = F.mse_loss(v_a.float(), target_a.float())
    return {"loss": config.w_action * loss_action + config.w_rgb * loss_rgb,
            "loss_action": loss_action, "loss_rgb": loss_rgb}


def euler_sample(velocity: Velocity, x0: torch.Tensor, num_steps: int) -> torch.Tensor:
    """Integrates dx/dtau = v(x, tau) from tau = 0 to 1 in num_steps Euler steps: x += dt * v."""
    dt = 1.0 / num_steps
    x = x0
    for i in range(num_steps):
        tau = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)
        x = x + dt * velocity(x, tau)
    return x


def sample_actions(net: WorldDiT, obs: dict[str, torch.Tensor], num_steps: int,
                   generator: Optional[torch.Generator] = None, use_cache: bool = True) -> torch.Tensor:
    """Normalized action chunk (B, H, 7) from x_0 ~ N(0, I); action path only (no RGB tokens or head).
    use_cache: context K/V computed once and reused by every Euler step; False recomputes the whole
    sequence each step (the reference the cache is tested against)."""
    like = obs["state_ee"]
    x0 = _draw(torch.randn, (like.shape[0], net.config.horizon, net.config.action_dim), like, generator)
    if use_cache:
        cache = net.context_cache(obs)
        return euler_sample(lambda x, tau: net.action_velocity(cache, x, tau), x0, num_steps)
    return euler_sample(lambda x, tau: net(obs, x, tau)[0], x0, num_steps)
