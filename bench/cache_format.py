"""Benchmark of the cache format at the paper's token width (D = 768): bytes per frame and per window of
version 1 (computed from its layout: it is no longer written), version 2 (float16 tokens) and version 2 with
int8 tokens (both measured on caches the cache command writes), the size of a suite, and the int8 tokens'
relative RMS error against float16 on a random ViT-B/16, on ViT-B/16 features given outlier channels and
tokens (as real ViT features have), and on a tiny MAE pretrained here, for the stored scheme and the
alternatives it was chosen over. Also whether float16 tokens compress. Ends with `RESULT {json}`.

Goals: v2 <= 660 KB per frame, v2 + int8 <= 360 KB, int8 error <= 1%.

The RGB targets' compression depends on the images: pass `--frames DIR` (the output of `worlddit demo-frames`,
rendered LIBERO scenes) for numbers that mean something; without it, synthetic smooth frames stand in."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import zstandard

sys.path.insert(0, str(Path(__file__).parent))
from train_throughput import BENCH_VIT  # noqa: E402  (registers the 0-block ViT-B-width encoder)

from cache_schemas import open_cache, v1, v2  # noqa: E402
from cache_schemas.inspect import _bytes_per_frame  # noqa: E402
from pipeline.build import CacheConfig, build_cache  # noqa: E402
from pipeline.encoders import load_image_encoder  # noqa: E402
from pipeline.sources.libero_hdf5 import FRAMES_SUFFIX, read_frames_file  # noqa: E402
from pipeline.preprocess import preprocess_frames, upright  # noqa: E402
from pipeline.synthetic import synthetic_demo, write_task  # noqa: E402
from pipeline.tiny_encoders import save_tiny_encoders  # noqa: E402

# Frames without no-op filtering: libero_90 from the paper-scale estimate (about 574k), libero_spatial from
# its version-1 size (about 50 GB at 802 KB per frame). Other suites scale with their frame counts.
SUITE_FRAMES = {"libero_90": 574_000, "libero_spatial": 62_000}
LIBERO_MEAN_LENGTH = 127  # libero_90: frames per demonstration
CONTEXT, HORIZON = 3, 7


def upright_frames(frames_dir: Path | None, length: int, episodes: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(primary, wrist) upright uint8 frames per episode: rendered ones, or synthetic."""
    if frames_dir is None:
        rng = np.random.default_rng(0)
        return [(upright(d.agentview_rgb, "opengl"), upright(d.eye_in_hand_rgb, "opengl"))
                for d in (synthetic_demo(rng, length) for _ in range(episodes))]
    views = [[], []]
    for path in sorted(Path(frames_dir).glob(f"*{FRAMES_SUFFIX}")):
        frames, convention = read_frames_file(path)
        views[0].append(upright(frames["agentview_rgb"], convention))
        views[1].append(upright(frames["eye_in_hand_rgb"], convention))
    primary, wrist = np.concatenate(views[0]), np.concatenate(views[1])
    cut = range(0, len(primary) - length + 1, length)
    return [(primary[i:i + length], wrist[i:i + length]) for i in cut][:episodes]


def raw_suite(root: Path, episodes: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    rng = np.random.default_rng(0)
    demos = [replace(synthetic_demo(rng, len(p), size=p.shape[1]), agentview_rgb=np.ascontiguousarray(p[:, ::-1, ::-1]),
                     eye_in_hand_rgb=np.ascontiguousarray(w[:, ::-1, ::-1])) for p, w in episodes]
    root.mkdir(parents=True)
    write_task(root / "BENCH_TASK_demo.hdf5", demos, "do the task")  # stored as 'opengl' (upside down)
    return root


def measured_bytes(raw: Path, work: Path, token_dtype: str) -> dict[str, float]:
    text = save_tiny_encoders(work / "enc")["text"]
    out = build_cache(CacheConfig(raw_dir=raw, suite="custom", out=work / token_dtype, image_encoder=BENCH_VIT,
                                  text_encoder=str(text), random_weights=True, device="cpu", dtype="float32",
                                  batch_size=32, episodes_per_shard=1000, val_fraction=0.0,
                                  token_dtype=token_dtype))
    return _bytes_per_frame(open_cache(out))


def v1_bytes(dims: dict) -> dict[str, float]:
    """Version 1's bytes per frame from its layout: float16 tokens and targets, float32 low-dim arrays, every
    frame chunk raw with a 4-byte crc32c and a 16-byte index entry."""
    t, d, r, q = dims["T"], dims["D"], dims["R"], dims["Q"]
    sizes = {f"image_tokens/{c}": t * d * 2 for c in v1.CAMERAS} | {f"rgb_target/{c}": r * q * 2 for c in v1.CAMERAS}
    sizes |= {"state/ee": 24, "state/gripper": 8, "state/joint": 28, "action": 28}
    return {k: float(n + 20) for k, n in sizes.items()}


def per_window(sizes: dict[str, float], mode: str) -> float:
    """Bytes read per window: window mode C token frames and 1 target frame per camera; episode mode every
    frame once, over a libero_90-length episode's windows."""
    tokens = sum(n for k, n in sizes.items() if k.startswith("image_tokens") or k.startswith("image_token_scales"))
    targets = sum(n for k, n in sizes.items() if k.startswith("rgb_target"))
    if mode == "window":
        return CONTEXT * tokens + targets
    windows = LIBERO_MEAN_LENGTH - CONTEXT - HORIZON + 1
    return (tokens * (windows + CONTEXT - 1) + targets * windows) / windows


# ---- int8 schemes ---------------------------------------------------------------------------------------
def per_token(x: torch.Tensor) -> torch.Tensor:
    s = x.abs().amax(-1, keepdim=True) / 127
    return torch.round(x / s).clamp(-127, 127) * s


def per_channel(x: torch.Tensor) -> torch.Tensor:
    s = x.abs().amax(1, keepdim=True) / 127
    return torch.round(x / s).clamp(-127, 127) * s


def channel_then_token(x: torch.Tensor) -> torch.Tensor:
    c = x.abs().amax(1, keepdim=True)
    y = x / c
    t = y.abs().amax(-1, keepdim=True) / 127
    return torch.round(y / t).clamp(-127, 127) * t * c


def stored(x: torch.Tensor) -> torch.Tensor:
    return v2.dequantize_tokens(*v2.quantize_tokens(x))


SCHEMES = {"per-token absmax": per_token, "per-channel absmax": per_channel,
           "channel then token absmax": channel_then_token, "stored (v2.quantize_tokens)": stored}


def rel_rms(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float(((x - ref) ** 2).sum().sqrt() / (ref ** 2).sum().sqrt())


def with_outliers(x: torch.Tensor) -> torch.Tensor:
    """ViT features as a trained network's final norm shapes them: per-channel gains (a few channels 40x
    the rest), biases, and a few tokens of several times the others' norm."""
    rng = np.random.default_rng(0)
    d, t = x.shape[-1], x.shape[1]
    gain = rng.lognormal(0, 0.5, d)
    gain[rng.choice(d, 4, replace=False)] *= 40
    y = x * torch.from_numpy(gain).float() + torch.from_numpy(rng.normal(0, 0.3, d)).float()
    y[:, rng.choice(t, 3, replace=False)] *= 8
    return y


def token_sets(images: torch.Tensor, frames_dir: Path | None, work: Path, mae_steps: int) -> dict[str, torch.Tensor]:
    vitb = load_image_encoder("vit_base_patch16_224.mae", random=True, dtype="float32")
    with torch.no_grad():
        base = vitb.encode(images).float()
    sets = {"random ViT-B/16": base, "ViT-B/16 + outlier channels/tokens": with_outliers(base)}
    if frames_dir is not None and mae_steps:
        from pipeline.mae_pretrain import MAEConfig, pretrain_encoder

        weights = pretrain_encoder(MAEConfig(sources=[frames_dir], out=work / "mae.safetensors", steps=mae_steps,
                                             batch_size=16, frame_stride=1, device="cpu"))
        mae = load_image_encoder("vit_micro_patch16_224", weights=weights, dtype="float32")
        with torch.no_grad():
            sets[f"tiny MAE ({mae_steps} steps on the frames)"] = mae.encode(images).float()
    return sets


def token_compression(tokens: torch.Tensor) -> dict[str, float]:
    """zstd (level 3) ratio of float16 token frames, plain and with the bytes of each value split apart."""
    frames = tokens.half().numpy()
    zstd = zstandard.ZstdCompressor(level=3)
    plain = np.mean([f.nbytes / len(zstd.compress(f.tobytes())) for f in frames])
    shuffled = np.mean([f.nbytes / len(zstd.compress(f.view(np.uint8).reshape(-1, 2).T.copy().tobytes()))
                        for f in frames])
    return {"float16_tokens_zstd_ratio": round(float(plain), 3),
            "float16_tokens_shuffled_zstd_ratio": round(float(shuffled), 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=Path, default=None, help="worlddit demo-frames output (rendered LIBERO frames)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--length", type=int, default=20)
    p.add_argument("--images", type=int, default=16, help="frames encoded for the int8 error")
    p.add_argument("--mae-steps", type=int, default=200, help="tiny MAE pretraining steps (0: skip)")
    args = p.parse_args()
    torch.manual_seed(0)
    work = Path(tempfile.mkdtemp(prefix="bench_format_"))
    try:
        episodes = upright_frames(args.frames, args.length, args.episodes)
        raw = raw_suite(work / "raw", episodes)
        start = time.perf_counter()
        sizes = {"v1": v1_bytes({"T": 197, "D": 768, "R": 64, "Q": 768}),
                 "v2": measured_bytes(raw, work, "float16"), "v2_int8": measured_bytes(raw, work, "int8")}
        build_s = time.perf_counter() - start
        frames = np.concatenate([p for p, _ in episodes] + [w for _, w in episodes])
        pick = np.linspace(0, len(frames) - 1, args.images).astype(int)
        images = preprocess_frames(np.ascontiguousarray(frames[pick][:, ::-1, ::-1]), "opengl")
        sets = token_sets(images, args.frames, work, args.mae_steps)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = {"frames": "rendered: " + str(args.frames) if args.frames else "synthetic", "build_s": round(build_s, 1)}
    print(f"\ncache format at D=768 ({result['frames']} frames)")
    print(f"  {'format':<10} {'KB/frame':>9} {'tokens':>9} {'targets':>9} {'KB/window (window)':>19} "
          f"{'KB/window (episode)':>20} " + " ".join(f"{s + ' GB':>16}" for s in SUITE_FRAMES))
    for name, s in sizes.items():
        total = sum(s.values())
        tokens = sum(n for k, n in s.items() if k.startswith("image_token"))
        targets = sum(n for k, n in s.items() if k.startswith("rgb_target"))
        row = {"bytes_per_frame": round(total), "token_bytes_per_frame": round(tokens),
               "target_bytes_per_frame": round(targets), "window_mode_bytes_per_window": round(per_window(s, "window")),
               "episode_mode_bytes_per_window": round(per_window(s, "episode"))}
        row |= {f"{suite}_gb": round(total * n / 1e9, 1) for suite, n in SUITE_FRAMES.items()}
        result[name] = row
        print(f"  {name:<10} {total / 1e3:9.1f} {tokens / 1e3:9.1f} {targets / 1e3:9.1f} "
              f"{row['window_mode_bytes_per_window'] / 1e3:19.1f} {row['episode_mode_bytes_per_window'] / 1e3:20.1f} "
              + " ".join(f"{row[f'{suite}_gb']:16.1f}" for suite in SUITE_FRAMES))
    print("  goals: v2 <= 660 KB, v2 + int8 <= 360 KB per frame")
    print("\nint8 tokens, relative RMS error against float (goal <= 1%)")
    errors = {}
    for set_name, tokens in sets.items():
        errors[set_name] = {k: round(rel_rms(fn(tokens), tokens), 5) for k, fn in SCHEMES.items()}
        print(f"  {set_name}")
        for k, e in errors[set_name].items():
            print(f"    {k:<30} {e:8.3%}")
    result["int8_relative_rms_error"] = errors
    result |= token_compression(sets["random ViT-B/16"])
    print(f"\nfloat16 ViT-B tokens under zstd -3: {result['float16_tokens_zstd_ratio']:.3f}x plain, "
          f"{result['float16_tokens_shuffled_zstd_ratio']:.3f}x with the bytes of each value split apart")
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
