"""Shared fixtures: tiny LIBERO-format raw files and tiny random encoders, all made here, nothing downloaded."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import pytest

from pipeline.synthetic import make_raw_suite, synthetic_demo, write_task  # noqa: F401  (re-exported to tests)


@pytest.fixture(scope="session")
def tiny_encoders(tmp_path_factory) -> dict:
    from pipeline.tiny_encoders import save_tiny_encoders

    return save_tiny_encoders(tmp_path_factory.mktemp("encoders"))


@pytest.fixture(scope="session")
def raw_suite(tmp_path_factory) -> Path:
    """Two tasks: 12 demos of 10-15 steps (demo_0 .. demo_11, so numeric order matters), and 2 demos."""
    return make_raw_suite(tmp_path_factory.mktemp("raw"), [[12, 14, 10, 11, 12, 13, 12, 10, 11, 15, 12, 10], [13, 12]])


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under `root` (relative POSIX path -> bytes): two builds compared byte for byte."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def cache_args(raw: Path, out: Path, enc: dict, *extra: str) -> list[str]:
    return ["cache", str(raw), "--suite", "custom", "--out", str(out), "--image-encoder",
            "vit_micro_patch16_224", "--image-weights", str(enc["image"]), "--text-encoder", str(enc["text"]),
            "--device", "cpu", "--dtype", "float32", "--batch-size", "16", "--episodes-per-shard", "3",
            "--val-fraction", "0.2", *extra]


TRAIN_LENGTHS = [[16, 18, 14, 20], [15, 17, 19]]  # two tasks: 4 and 3 episodes of 14 to 20 steps


def build_train_cache(raw: Path, out: Path, enc: dict) -> Path:
    """A cache of `raw` as the training tests use it: shards of 3 episodes, a val split of about a fifth."""
    from pipeline.build import CacheConfig, build_cache

    build_cache(CacheConfig(raw_dir=raw, suite="custom", out=out, image_encoder="vit_micro_patch16_224",
                            image_weights=enc["image"], text_encoder=str(enc["text"]), device="cpu",
                            dtype="float32", batch_size=32, episodes_per_shard=3, val_fraction=0.2))
    return out


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory, tiny_encoders) -> Path:
    """The training tests' cache (TRAIN_LENGTHS), built once per session."""
    root = tmp_path_factory.mktemp("train_cache")
    return build_train_cache(make_raw_suite(root / "raw", TRAIN_LENGTHS), root / "cache", tiny_encoders)
