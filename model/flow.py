"""Rectified-flow matching: the per-modality loss and the Euler sampler (tau = 0 noise -> tau = 1 data)."""

from __future__ import annotations

from typing import Callable, Optional

import torch

from .batch import STATE_EE
from .worlddit import WorldDiT

Velocity = Callable[[torch.Tensor, int], torch.Tensor]  # (x at tau = i / num_steps, step i) -> v


def draw(sample: Callable, shape: tuple[int, ...], like: torch.Tensor,
          generator: Optional[torch.Generator]) -> torch.Tensor:
    """torch.randn / torch.rand on the generator's device, then moved to `like`'s device and dtype: a CPU
    generator seeds CPU and CUDA runs alike."""
    device = generator.device if generator is not None else like.device
    return sample(shape, generator=generator, device=device).to(like)


def noisy_pair(y: torch.Tensor, generator: Optional[torch.Generator] = None,
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """y (B, ...) -> x_tau = (1 - tau) eps + tau y, tau (B,) ~ U[0, 1], target velocity y - eps."""
    eps = draw(torch.randn, y.shape, y, generator)
    tau = draw(torch.rand, y.shape[:1], y, generator)
    t = tau.view(-1, *([1] * (y.dim() - 1)))
    return (1 - t) * eps + t * y, tau, y - eps


def squared_error(v: torch.Tensor, target: torch.Tensor, reduction: str) -> torch.Tensor:
    """Mean of (v - target)^2 over all elements ("mean"), or its sum over each sample's elements averaged
    over the batch ("sum": the mean times the elements per sample, exactly)."""
    err = (v.float() - target.float()).square()
    return err.mean() if reduction == "mean" else err.flatten(1).sum(1).mean()


def flow_matching_loss(net: WorldDiT, obs: dict[str, torch.Tensor], actions: torch.Tensor,
                       rgb_target: Optional[torch.Tensor],
                       generator: Optional[torch.Generator] = None) -> dict[str, torch.Tensor]:
    """Normalized actions (B, H, 7) and RGB targets (B, 128, 768), each with its own tau.
    Returns {"loss": w_action * L_action + w_rgb * L_rgb, "loss_action", "loss_rgb"} (L_rgb = 0 without RGB),
    each L reduced as config.loss_reduction says."""
    config = net.config
    x_a, tau_a, target_a = noisy_pair(actions, generator)
    if config.use_rgb:
        x_r, tau_r, target_r = noisy_pair(rgb_target, generator)
        v_a, v_r = net(obs, x_a, tau_a, x_r, tau_r)
        loss_rgb = squared_error(v_r, target_r, config.loss_reduction)
    else:
        v_a, _ = net(obs, x_a, tau_a)
        loss_rgb = torch.zeros((), device=actions.device)
    loss_action = squared_error(v_a, target_a, config.loss_reduction)
    return {"loss": config.w_action * loss_action + config.w_rgb * loss_rgb,
            "loss_action": loss_action, "loss_rgb": loss_rgb}


def euler_taus(num_steps: int, like: torch.Tensor) -> torch.Tensor:
    """The flow times of the Euler steps, 0, dt, ..., 1 - dt: (num_steps,)."""
    return torch.arange(num_steps, device=like.device, dtype=torch.float32) / num_steps


def euler_sample(velocity: Velocity, x0: torch.Tensor, num_steps: int) -> torch.Tensor:
    """Integrates dx/dtau = v(x, tau) from tau = 0 to 1 in num_steps Euler steps: x += dt * v."""
    dt = 1.0 / num_steps
    x = x0
    for i in range(num_steps):
        x = x + dt * velocity(x, i)
    return x


def sample_actions(net: WorldDiT, obs: dict[str, torch.Tensor], num_steps: int,
                   generator: Optional[torch.Generator] = None, use_cache: bool = True,
                   noise: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Normalized action chunk (B, H, 7) from x_0 ~ N(0, I); action path only (no RGB tokens or head).
    The encoders run once per control step. use_cache: the context K/V, and the time conditioning of the whole
    schedule, are computed once and reused by every Euler step; False runs the DiT over the whole sequence
    each step (the reference the cache is tested against). noise: x_0 (B, H, 7) itself, drawn by the caller
    (the evaluator draws each row from its own episode's generator), instead of from `generator`."""
    like = obs[STATE_EE]
    batch = like.shape[0]
    x0 = noise.to(like) if noise is not None else draw(
        torch.randn, (batch, net.config.horizon, net.config.action_dim), like, generator)
    taus = euler_taus(num_steps, like)
    context = net.context_tokens(obs)
    if use_cache:
        cache, schedule = net.context_cache(context), net.action_conditioning(taus)
        return euler_sample(lambda x, i: net.action_velocity(cache, x, schedule[i]), x0, num_steps)
    return euler_sample(lambda x, i: net.denoise(context, x, taus[i].expand(batch))[0], x0, num_steps)
