"""Windows over per-frame data. docs/DESIGN.md, "Window": context steps u .. u+C-1, current step i = u+C-1,
action chunk a_i .. a_{i+H-1}, RGB targets at i+H. Only full windows: N = C + H steps."""

from __future__ import annotations

import numpy as np

from common.window import CONTEXT_STEPS, HORIZON


def window_span(context_steps: int = CONTEXT_STEPS, horizon: int = HORIZON) -> int:
    return context_steps + horizon


def window_starts(length: int, context_steps: int = CONTEXT_STEPS, horizon: int = HORIZON) -> np.ndarray:
    """Start steps u of the full windows of an episode of `length` steps: max(0, T - N + 1) of them."""
    return np.arange(max(0, length - window_span(context_steps, horizon) + 1), dtype=np.int64)


def window_constants() -> dict:
    return {"context_steps": CONTEXT_STEPS, "horizon": HORIZON, "span": window_span(),
            "full_windows_only": True, "current_step": "u + context_steps - 1", "target_step": "u + span - 1"}
