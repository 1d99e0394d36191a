"""The deterministic plan of a cache build: which demos, which frames (no-op filtering), which split, which
shard. Every process computes the same plan, so shards can be written by any worker in any order."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.libero_hdf5 import LiberoFile, find_task_files

NOOP_THRESHOLD = 1e-4


@dataclass
class EpisodePlan:
    episode_index: int
    task_index: int
    source: Path
    demo_key: str
    keep: np.ndarray | None  # indices of kept steps (None: all)
    length: int
    split: str
    shard: int = -1
    offset: int = -1


def noop_keep_mask(actions: np.ndarray, threshold: float = NOOP_THRESHOLD) -> np.ndarray:
    """Drop an action when |a[:6]| < threshold and its gripper equals the previous kept action's.
    The first action has no previous kept action, so it is always kept."""
    keep = np.ones(len(actions), bool)
    prev_gripper = None
    for t, a in enumerate(actions):
        if prev_gripper is not None and np.linalg.norm(a[:6]) < threshold and a[6] == prev_gripper:
            keep[t] = False
        else:
            prev_gripper = a[6]
    return keep


def split_of(source_name: str, demo_key: str, val_fraction: float) -> str:
    """Per-episode split from a hash of its identity: stable across runs, machines and --max-episodes."""
    u = int.from_bytes(hashlib.sha256(f"{source_name}/{demo_key}".encode()).digest()[:8], "big") / 2.0 ** 64
    return "val" if u < val_fraction else "train"


def plan_cache(raw_dir: Path, episodes_per_shard: int, max_episodes: int | None = None, drop_noops: bool = False,
               val_fraction: float = 0.02) -> tuple[list[LiberoFile], list[EpisodePlan]]:
    """Task files (sorted by name = task order) and the episodes, assigned to shards in order."""
    if episodes_per_shard < 1:
        raise ValueError("--episodes-per-shard must be >= 1")
    tasks = [LiberoFile(p) for p in find_task_files(raw_dir)]
    episodes: list[EpisodePlan] = []
    for task_index, task in enumerate(tasks):
        for key in task.demo_keys:
            if max_episodes is not None and len(episodes) >= max_episodes:
                break
            actions = task.actions(key)
            keep = np.flatnonzero(noop_keep_mask(actions)) if drop_noops else None
            length = len(actions) if keep is None else len(keep)
            if length == 0:
                continue
            episodes.append(EpisodePlan(len(episodes), task_index, task.path, key, keep, length,
                                        split_of(task.path.name, key, val_fraction)))
    if not episodes:
        raise ValueError(f"{raw_dir}: no episodes to cache")
    _assign_shards(episodes, episodes_per_shard)
    return tasks, episodes


def _assign_shards(episodes: list[EpisodePlan], episodes_per_shard: int) -> None:
    """Consecutive episodes fill shards of `episodes_per_shard`, frames back to back."""
    offset = 0
    for ep in episodes:
        if ep.episode_index % episodes_per_shard == 0:
            offset = 0
        ep.shard, ep.offset = ep.episode_index // episodes_per_shard, offset
        offset += ep.length
