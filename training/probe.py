"""Which inputs does a trained policy act on? Swap one input group between windows and see how far the
predicted actions move.

For N windows and a fixed pairing j -> pi(j) (a shift by N // 2, so no window is paired with itself), the
sensitivity of group G is

    mean |a(obs with G taken from pi(j)) - a(obs)|  /  mean |label(pi(j)) - label(j)|

over the position dims of the whole predicted chunk, with the same sampling noise in both predictions. About 1:
the actions follow that input as far as the labels differ; about 0: the input is ignored. Swapping everything
gives the reference row. A policy that imitates from the state alone (which few demonstrations
allow) shows state ~1 and both cameras ~0.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from common.errors import ConfigError
from model.batch import ACTIONS, OBSERVATION, PRIMARY_TOKENS, STATES, WRIST_TOKENS
from training.checkpoint import load_checked
from training.data import Geometry, WindowBatches, WindowIndex, open_caches

GROUPS = {"primary camera": (PRIMARY_TOKENS,), "wrist camera": (WRIST_TOKENS,), "state": STATES,
          "all inputs": OBSERVATION}


def input_sensitivity(policy, batches: WindowBatches, windows: Sequence[int], seed: int = 0,
                      batch_size: int = 64) -> dict[str, float]:
    """{group: sensitivity} of `policy` (anything with predict_action_chunk(obs, generator=...)) on `windows`."""
    if len(windows) < 2:
        raise ConfigError("input_sensitivity needs at least 2 windows")
    pair = np.roll(np.arange(len(windows)), len(windows) // 2)
    moved = {g: 0.0 for g in GROUPS}
    label_gap = 0.0

    def predict(obs):  # the same sampling noise for every prediction
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(seed))[..., :3]

    for lo in range(0, len(windows), batch_size):
        mine = list(range(lo, min(lo + batch_size, len(windows))))
        batch = batches.fill([windows[j] for j in mine])
        partner = batches.fill([windows[pair[j]] for j in mine])
        obs = {k: batch[k] for k in OBSERVATION}
        base = predict(obs)
        for group, keys in GROUPS.items():
            swapped = {k: (partner[k] if k in keys else v) for k, v in obs.items()}
            moved[group] += (predict(swapped) - base).abs().sum().item()
        label_gap += (partner[ACTIONS][..., :3] - batch[ACTIONS][..., :3]).abs().sum().item()
    if label_gap == 0:
        raise ConfigError("the paired windows have identical action labels: nothing to compare against")
    return {g: m / label_gap for g, m in moved.items()}


def probe_checkpoint(checkpoint, caches: Sequence, split: str = "val", windows: int = 256,
                     seed: int = 0) -> dict[str, float]:
    """input_sensitivity of a checkpoint on up to `windows` evenly spaced windows of a split of `caches`."""
    opened = open_caches(caches)
    policy, _ = load_checked(checkpoint, opened[0].encoders)
    policy.eval()
    index = WindowIndex(opened, Geometry(policy.config.context_steps, policy.config.horizon))
    ids = index.windows(split)
    if len(ids) < 2 and split == "val":
        print(f"[probe] the val split has {len(ids)} windows: probing the train split instead", flush=True)
        split, ids = "train", index.windows("train")
    if len(ids) < 2:
        raise ConfigError(f"the {split} split of {[str(c) for c in caches]} has {len(ids)} windows; need 2")
    picked = ids[np.unique(np.linspace(0, len(ids) - 1, min(windows, len(ids))).astype(int))]
    return input_sensitivity(policy, WindowBatches(index), picked.tolist(), seed)
