"""The data order: a pure function of (seed, epoch, rank, world), so a resumed run skips ahead to its exact
position and every rank reads a disjoint part of each epoch.

Step s of an epoch consumes, on each rank, micro-batches k = 0 .. grad_accum-1, micro-batch k being positions
[(s * grad_accum + k) * batch_size, ...) of that rank's stream. In window mode the global batch of step s is
the same windows whatever the world size (micro-batch j = k * world + rank of it), which is what makes one
process with accumulation and several DDP processes agree. In episode mode the ranks take disjoint episodes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError

from training.data import WindowIndex


def rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(list(key)))


def noise_seed(seed: int, step: int, micro_batch: int, stream: int = 0) -> int:
    """Seed of the flow-matching noise of global micro-batch `micro_batch` of optimizer step `step` (stream 0:
    training; other streams, e.g. validation, draw noise independent of it)."""
    return int(np.random.SeedSequence([seed, step, micro_batch, stream]).generate_state(1)[0])


@dataclass
class DataOrder:
    index: WindowIndex
    mode: str                 # "window" | "episode"
    batch_size: int           # per rank micro-batch
    grad_accum: int
    seed: int
    rank: int = 0
    world: int = 1
    shuffle_episodes: int = 16

    def __post_init__(self) -> None:
        self.windows = self.index.windows("train")
        self.episodes = self.index.episodes_of("train")
        if len(self.windows) == 0:
            raise ConfigError("the train split has no full windows (episodes too short for C + H steps?)")
        if self.steps_per_epoch < 1:
            raise ConfigError(f"{len(self.windows)} train windows are fewer than one global batch "
                              f"({self.batch_size} x {self.grad_accum} x {self.world} ranks): lower --batch-size or "
                              f"--global-batch")

    @property
    def per_rank_step(self) -> int:
        return self.batch_size * self.grad_accum

    @property
    def steps_per_epoch(self) -> int:
        n = len(self.windows)
        if self.mode == "window":
            return n // (self.per_rank_step * self.world)
        # greedy dealing keeps every rank within one episode's windows of the others: a bound that holds
        # for every permutation, so the epoch length is a constant
        most = int(self.index.windows_per_episode[self.episodes].max())
        return max(0, n - (self.world - 1) * most) // self.world // self.per_rank_step

    def micro_batch_id(self, k: int) -> int:
        return k * self.world + self.rank

    def window_stream(self, epoch: int) -> np.ndarray:
        """Window mode: this rank's windows of the epoch in consumption order."""
        steps, world = self.steps_per_epoch, self.world
        perm = self.windows[rng(self.seed, epoch).permutation(len(self.windows))]
        perm = perm[:steps * self.per_rank_step * world]
        return perm.reshape(steps, self.grad_accum, world, self.batch_size)[:, :, self.rank].ravel()

    def episode_groups(self, epoch: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Episode mode: this rank's (episodes, windows in consumption order) per buffer, truncated to the
        epoch length. Windows are shuffled within a buffer of `shuffle_episodes` whole episodes."""
        counts = self.index.windows_per_episode
        load, mine = np.zeros(self.world, np.int64), []
        for ep in self.episodes[rng(self.seed, epoch).permutation(len(self.episodes))]:
            r = int(np.argmin(load))
            load[r] += counts[ep]
            if r == self.rank:
                mine.append(ep)
        left, groups = self.steps_per_epoch * self.per_rank_step, []
        order = rng(self.seed, epoch, self.rank + 1)
        start_of = np.concatenate([[0], np.cumsum(counts)])  # windows are stored episode by episode
        for g in range(0, len(mine), self.shuffle_episodes):
            if left <= 0:
                break
            eps = np.array(mine[g:g + self.shuffle_episodes])
            windows = np.concatenate([np.arange(start_of[e], start_of[e + 1]) for e in eps])
            windows = windows[order.permutation(len(windows))][:left]
            left -= len(windows)
            groups.append((eps, windows))
        return groups
