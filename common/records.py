"""Comparing what a run recorded with what a new command asks for, for messages that name each difference."""

from __future__ import annotations

from typing import Any

SHOWN = 5  # differences listed in a message; the rest are counted


def _flatten(value: Any, prefix: str, out: dict[str, Any]) -> dict[str, Any]:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        for i, v in enumerate(value):
            _flatten(v, f"{prefix}[{i}]", out)
    else:
        out[prefix] = value
    return out


def differences(recorded: dict, requested: dict) -> list[str]:
    """'key.sub: recorded X, now Y' for every leaf that differs (nested dicts and lists of dicts flattened)."""
    old, new = _flatten(recorded, "", {}), _flatten(requested, "", {})

    def shown(values: dict, key: str) -> str:
        return repr(values[key]) if key in values else "(none)"

    return [f"{k}: recorded {shown(old, k)}, now {shown(new, k)}"
            for k in sorted(set(old) | set(new)) if k not in old or k not in new or old[k] != new[k]]


def describe_differences(recorded: dict, requested: dict) -> str:
    """The first few differences as one clause, the rest counted."""
    diff = differences(recorded, requested)
    more = f"; and {len(diff) - SHOWN} more" if len(diff) > SHOWN else ""
    return "; ".join(diff[:SHOWN]) + more
