"""Temporal ensembling of overlapping action chunks (receding-horizon control, ACT-style weights)."""

from __future__ import annotations

import numpy as np

from simulator.protocol import GRIPPER_CLOSE, GRIPPER_OPEN


class TemporalEnsembler:
    """Holds the chunks predicted for one episode and averages every prediction made for a given step.

    A chunk predicted at step s covers steps s .. s + H - 1. The action for step t is the weighted mean of
    all predictions covering t, weights exp(-k * i) with i = 0 the oldest prediction.
    """

    def __init__(self, k: float):
        self.k = float(k)
        self._chunks: list[tuple[int, np.ndarray]] = []  # (start step, (H, A)), oldest first

    def add(self, start: int, chunk: np.ndarray) -> None:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2:
            raise ValueError(f"expected an (H, A) chunk, got shape {chunk.shape}")
        if self._chunks and start <= self._chunks[-1][0]:
            raise ValueError(f"chunks must be added in step order: {start} after {self._chunks[-1][0]}")
        self._chunks.append((start, chunk))

    def action(self, step: int) -> np.ndarray:
        """The ensembled action for `step`; chunks that end before it are dropped (steps only move forward)."""
        self._chunks = [(s, c) for s, c in self._chunks if s + len(c) > step]
        preds = [c[step - s] for s, c in self._chunks if s <= step]
        if not preds:
            raise LookupError(f"no prediction covers step {step}")
        weights = np.exp(-self.k * np.arange(len(preds)))
        return weights @ np.stack(preds) / weights.sum()


def binarize_gripper(action: np.ndarray) -> np.ndarray:
    """Last dimension (gripper) -> GRIPPER_CLOSE if > 0 else GRIPPER_OPEN; the arm dimensions unchanged."""
    out = np.array(action, dtype=np.float64)
    out[..., -1] = np.where(out[..., -1] > 0, GRIPPER_CLOSE, GRIPPER_OPEN)
    return out
