"""The deterministic plan of a cache build: which demos, which frames (no-op filtering), which split, which
shard. Every process computes the same plan, so shards can be written by any worker in any order."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError
from pipeline.sources import EpisodeRef, Source

NOOP_THRESHOLD = 1e-4


@dataclass
class EpisodePlan:
    episode_index: int
    task_index: int
    ref: EpisodeRef  # the episode in its source
    origin: dict  # where it came from (Source.origin), for the episodes table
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


def split_of(identity: str, val_fraction: float) -> str:
    """Per-episode split from a hash of its identity: stable across runs, machines and --max-episodes."""
    u = int.from_bytes(hashlib.sha256(identity.encode()).digest()[:8], "big") / 2.0 ** 64
    return "val" if u < val_fraction else "train"


def plan_cache(source: Source, episodes_per_shard: int, max_episodes: int | None = None, drop_noops: bool = False,
               val_fraction: float = 0.02) -> list[EpisodePlan]:
    """The source's episodes (in its task order), filtered and assigned to shards in order."""
    if episodes_per_shard < 1:
        raise ConfigError("--episodes-per-shard must be >= 1")
    episodes: list[EpisodePlan] = []
    for ref in source.episodes():
        if max_episodes is not None and len(episodes) >= max_episodes:
            break
        keep = np.flatnonzero(noop_keep_mask(source.actions(ref))) if drop_noops else None
        length = source.length(ref) if keep is None else len(keep)  # metadata only unless no-ops are dropped
        if length == 0:
            continue
        episodes.append(EpisodePlan(len(episodes), ref.task_index, ref, source.origin(ref), keep, length,
                                    split_of(ref.identity, val_fraction)))
    if not episodes:
        raise ConfigError(f"{source.root}: no episodes to cache (--max-episodes or --drop-noops left none)")
    _assign_shards(episodes, episodes_per_shard)
    return episodes


def _assign_shards(episodes: list[EpisodePlan], episodes_per_shard: int) -> None:
    """Consecutive episodes fill shards of `episodes_per_shard`, frames back to back."""
    offset = 0
    for ep in episodes:
        if ep.episode_index % episodes_per_shard == 0:
            offset = 0
        ep.shard, ep.offset = ep.episode_index // episodes_per_shard, offset
        offset += ep.length
