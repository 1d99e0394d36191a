"""The network, flow matching, sampler and policy . Tiny preset, fixed seeds, CPU."""

from __future__ import annotations

import json
import os

import pytest
import torch

from model import WorldDiT, WorldDiTConfig, WorldDiTPolicy, load_policy, save_policy
from model.config import PRESETS
from model.flow import euler_sample, euler_taus, sample_actions

B = 3
CFG = WorldDiTConfig.tiny(token_dim=32, text_dim=16)


def make_obs(cfg: WorldDiTConfig = CFG, batch: int = B, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    c, t = cfg.context_steps, 1 + cfg.num_patches
    return {"primary_tokens": torch.randn(batch, c, t, cfg.token_dim, generator=g),
            "wrist_tokens": torch.randn(batch, c, t, cfg.token_dim, generator=g),
            "state_ee": torch.randn(batch, c, 6, generator=g),
            "state_gripper": torch.randn(batch, c, 2, generator=g),
            "text_embeds": torch.randn(batch, cfg.text_dim, generator=g)}


def make_batch(cfg: WorldDiTConfig = CFG, batch: int = B, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed + 1)
    return make_obs(cfg, batch, seed) | {
        "actions": torch.randn(batch, cfg.horizon, cfg.action_dim, generator=g),
        "rgb_target": torch.randn(batch, cfg.rgb_tokens, cfg.rgb_patch_dim, generator=g)}


def make_stats() -> dict:
    return {"action": {"mean": [0.1] * 7, "std": [0.5] * 7, "min": [-1.0] * 7, "max": [1.0] * 7},
            "state_ee": {"mean": [0.0] * 6, "std": [1.0] * 6},
            "state_gripper": {"mean": [0.02, -0.02], "std": [0.0, 0.01]},  # a constant dim: floored
            "state_joint": {"mean": [0.0] * 7, "std": [1.0] * 7}}


def randomized(net: WorldDiT, seed: int = 0) -> WorldDiT:
    """DiT init zeroes the modulation and heads (velocity == 0 everywhere): randomize every weight so the
    invariants are tested on a network whose outputs depend on all its inputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return net.eval()


def noisy(cfg: WorldDiTConfig = CFG, batch: int = B, seed: int = 2):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, cfg.horizon, cfg.action_dim, generator=g), torch.rand(batch, generator=g),
            torch.randn(batch, cfg.rgb_tokens, cfg.rgb_patch_dim, generator=g), torch.rand(batch, generator=g))


def test_config_presets_and_dict_round_trip():
    paper = PRESETS["paper"]()
    assert (paper.hidden, paper.depth, paper.heads, paper.num_registers, paper.num_latents) == (1024, 4, 16, 4, 6)
    assert (paper.context_steps, paper.horizon, paper.rgb_tokens, paper.context_tokens) == (3, 7, 128, 50)
    assert PRESETS["tiny"](token_dim=192).token_dim == 192
    demo = PRESETS["demo"](token_dim=64)
    assert (demo.hidden, demo.depth, demo.context_tokens) == (64, 3, paper.context_tokens)  # the paper's layout
    assert WorldDiTConfig.from_dict(json.loads(json.dumps(CFG.to_dict()))) == CFG
    with pytest.raises(ValueError, match="unknown"):
        WorldDiTConfig.from_dict({**CFG.to_dict(), "bogus": 1})


def test_shapes():
    torch.manual_seed(0)
    net = randomized(WorldDiT(CFG))
    obs = make_obs()
    x_a, tau_a, x_r, tau_r = noisy()
    assert net.context_tokens(obs).shape == (B, CFG.context_tokens, CFG.hidden)
    v_a, v_r = net(obs, x_a, tau_a, x_r, tau_r)
    assert v_a.shape == (B, CFG.horizon, CFG.action_dim)
    assert v_r.shape == (B, CFG.rgb_tokens, CFG.rgb_patch_dim)
    assert net(obs, x_a, tau_a)[1] is None
    cache = net.context_cache(net.context_tokens(obs))
    head_dim = CFG.hidden // CFG.heads
    assert len(cache) == CFG.depth
    assert all(k.shape == v.shape == (B, CFG.heads, CFG.context_tokens, head_dim) for k, v in cache)
    policy = WorldDiTPolicy(CFG, make_stats())
    assert policy.predict_action_chunk(obs).shape == (B, CFG.horizon, CFG.action_dim)
    assert set(policy.compute_loss(make_batch())) == {"loss", "loss_action", "loss_rgb"}


def test_modulation_computed_once_per_sample_and_modality():
    net = randomized(WorldDiT(CFG))
    seen = []
    net.blocks[0].adaLN_modulation.register_forward_hook(lambda m, inp, out: seen.append(tuple(inp[0].shape)))
    x_a, tau_a, x_r, tau_r = noisy()
    net(make_obs(), x_a, tau_a, x_r, tau_r)
    assert seen == [(1, CFG.hidden), (B, CFG.hidden), (B, CFG.hidden)]  # context (shared clean), actions, rgb


def test_action_velocity_is_unchanged_by_rgb_tokens():
    """Invariant (a): actions never attend to RGB tokens, so deployment may drop them."""
    net = randomized(WorldDiT(CFG))
    obs = make_obs()
    x_a, tau_a, x_r, tau_r = noisy()
    with torch.no_grad():
        with_rgb, _ = net(obs, x_a, tau_a, x_r, tau_r)
        without_rgb, _ = net(obs, x_a, tau_a)
        other_rgb, _ = net(obs, x_a, tau_a, -x_r, 1 - tau_r)
    assert with_rgb.abs().mean() > 1e-3  # a non-trivial velocity
    assert (with_rgb - without_rgb).abs().max() <= 1e-6
    assert (with_rgb - other_rgb).abs().max() <= 1e-6


def test_inference_graph_has_no_rgb_path():
    policy = WorldDiTPolicy(CFG, make_stats())
    calls = []
    for module in (policy.net.rgb_in, policy.net.rgb_head):
        module.register_forward_hook(lambda m, inp, out: calls.append(m))
    policy.predict_action_chunk(make_obs())
    assert calls == []
    policy.compute_loss(make_batch())
    assert len(calls) == 2


def test_cached_sampler_matches_full_recompute():
    """Invariant (b): the context K/V computed once per control step serve every Euler step."""
    net = randomized(WorldDiT(CFG))
    obs = make_obs()
    x_a, tau_a, _, _ = noisy()
    with torch.no_grad():
        context = net.context_tokens(obs)
        cached_v = net.action_velocity(net.context_cache(context), x_a, net.action_conditioning(tau_a))
        step = cached_v - net.denoise(context, x_a, tau_a)[0]
        assert step.abs().max() <= 1e-6
        cached = sample_actions(net, obs, 20, torch.Generator().manual_seed(5), use_cache=True)
        full = sample_actions(net, obs, 20, torch.Generator().manual_seed(5), use_cache=False)
    assert cached.abs().mean() > 1e-3
    assert (cached - full).abs().max() <= 1e-5


def test_loss_at_init_is_finite_with_expected_scale():
    """Zero-initialized heads predict v = 0, so each modality's loss is E|y - eps|^2 = var(y) + 1."""
    torch.manual_seed(0)
    policy = WorldDiTPolicy(CFG, make_stats())
    batch = make_batch(batch=8)
    batch["actions"] = 0.1 + 0.5 * batch["actions"]  # raw actions whose normalized values are N(0, 1)
    out = policy.compute_loss(batch, torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in out.values())
    assert 1.5 < out["loss_action"].item() < 2.5
    assert 1.5 < out["loss_rgb"].item() < 2.5
    expected = CFG.w_action * out["loss_action"] + CFG.w_rgb * out["loss_rgb"]
    assert torch.allclose(out["loss"], expected)


def test_tiny_model_overfits_one_fixed_batch():
    torch.manual_seed(0)
    policy = WorldDiTPolicy(CFG, make_stats())
    batch = make_batch(batch=4)
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    losses = []
    for _ in range(80):
        out = policy.compute_loss(batch, torch.Generator().manual_seed(1))  # same noise and tau every step
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss_action"].item())
    assert losses[0] / losses[-1] >= 100, (losses[0], losses[-1])


def test_euler_integrates_constant_velocity_exactly():
    x0 = torch.randn(4, 7, 7, generator=torch.Generator().manual_seed(0))
    v = torch.randn(4, 7, 7, generator=torch.Generator().manual_seed(1))
    steps = []

    def velocity(x, i):
        steps.append(i)
        return v

    x1 = euler_sample(velocity, x0, 20)
    assert torch.allclose(x1, x0 + v, atol=1e-6)
    assert steps == list(range(20))
    assert euler_taus(20, x0).tolist() == pytest.approx([i / 20 for i in range(20)])


def test_seeded_sampling_is_deterministic():
    torch.manual_seed(0)
    policy = WorldDiTPolicy(CFG, make_stats())
    randomized(policy.net)
    obs = make_obs()
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    b = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    c = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    batch = make_batch()
    l1 = policy.compute_loss(batch, torch.Generator().manual_seed(7))["loss"]
    l2 = policy(batch, torch.Generator().manual_seed(7))["loss"]  # forward = compute_loss (for DDP)
    assert torch.equal(l1, l2)


def test_policy_normalizes_and_floors_std():
    policy = WorldDiTPolicy(CFG, make_stats())
    assert policy.normalizers["state_gripper"].std.tolist() == pytest.approx([1e-2, 1e-2])
    raw = torch.tensor([[[0.6] * 7]])
    assert torch.allclose(policy.normalizers["action"](raw), torch.ones(1, 1, 7))
    assert torch.allclose(policy.normalizers["action"].inverse(torch.ones(1, 1, 7)), raw)
    with pytest.raises(KeyError, match="state_ee"):
        WorldDiTPolicy(CFG, {"action": make_stats()["action"]})
    with pytest.raises(ValueError, match="token_dim"):
        policy.predict_action_chunk(make_obs(WorldDiTConfig.tiny(token_dim=48, text_dim=16)))


def test_state_noise_perturbs_the_training_inputs_only():
    clean = WorldDiTPolicy(CFG, make_stats())
    randomized(clean.net)
    noisy_policy = WorldDiTPolicy(WorldDiTConfig.tiny(token_dim=32, text_dim=16, state_noise=0.5), make_stats())
    noisy_policy.load_state_dict(clean.state_dict())
    batch = make_batch()
    g = torch.Generator().manual_seed(7)
    loss = noisy_policy.compute_loss(batch, g)["loss"]
    # The same loss as the clean policy's on states moved by the noise it drew first (in physical units).
    g = torch.Generator().manual_seed(7)
    shifted = dict(batch)
    for name in ("state_ee", "state_gripper"):
        std = clean.normalizers[name].std
        shifted[name] = batch[name] + 0.5 * std * torch.randn(batch[name].shape, generator=g)
    expected = clean.compute_loss(shifted, g)["loss"]
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    unperturbed = clean.compute_loss(batch, torch.Generator().manual_seed(7))["loss"]
    assert not torch.allclose(loss, unperturbed)
    noisy_policy.eval()  # validation: no noise
    assert torch.equal(noisy_policy.compute_loss(batch, torch.Generator().manual_seed(7))["loss"], unperturbed)
    obs = make_obs()  # sampling never adds it
    assert torch.equal(noisy_policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1)),
                       clean.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1)))


def test_world_objective_off_drops_rgb_path():
    cfg = WorldDiTConfig.tiny(token_dim=32, text_dim=16, use_rgb=False)
    policy = WorldDiTPolicy(cfg, make_stats())
    assert not any(name.startswith(("rgb_in", "rgb_pos", "rgb_head")) for name, _ in policy.net.named_parameters())
    out = policy.compute_loss(make_batch(cfg))
    assert out["loss_rgb"].item() == 0.0
    assert torch.allclose(out["loss"], cfg.w_action * out["loss_action"])


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = WorldDiTPolicy(CFG, make_stats())
    randomized(policy.net)
    save_policy(policy, tmp_path / "ckpt", extra={"step": 12})
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors"]
    modes = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "ckpt").iterdir()}
    assert modes["model.safetensors"] == modes["config.json"] == 0o666 & ~_umask(), modes  # not safetensors' 0600
    loaded, meta = load_policy(tmp_path / "ckpt")
    assert (meta["format"], meta["version"], meta["step"]) == ("worlddit-policy", 1, 12)
    assert meta["stats"] == make_stats() and WorldDiTConfig.from_dict(meta["model"]) == CFG
    obs = make_obs()
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_params_json_cli_paper_preset():
    from typer.testing import CliRunner

    from cli import app

    result = CliRunner().invoke(app, ["params", "--preset", "paper", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert {"trainable", "frozen", "total", "modules"} <= set(report)
    assert report["total"] == report["trainable"] + report["frozen"]
    assert sum(report["modules"].values()) == report["total"]
    assert report["modules"]["image_encoder (vit_base_patch16_224.mae)"] == 85_798_656
    assert report["modules"]["text_encoder (CLIP ViT-B/32 text + projection)"] == 63_428_096
    with torch.device("meta"):
        assert report["trainable"] == sum(p.numel() for p in WorldDiT(WorldDiTConfig.paper()).parameters())
