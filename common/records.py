"""Comparing what a run recorded with what a new command asks for, for messages that name each difference."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from common.errors import ConfigError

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


def refuse_other_settings(recorded: Path, settings: dict, keys: tuple[str, ...],
                          current_form: Callable[[dict], dict] = lambda old: old) -> dict:
    """A run resumed in the folder of `recorded` (the JSON settings it was started with) must agree with it on
    `keys`, or its results would mix with the earlier ones: a ConfigError naming each difference. `current_form`
    brings the recorded settings to the form this version writes (a field added since takes its default).
    Returns the recorded settings in that form ({} where there are none)."""
    if not recorded.exists():
        return {}
    old = current_form(json.loads(recorded.read_text()))
    changed = describe_differences({k: old.get(k) for k in keys}, {k: settings[k] for k in keys})
    if changed:
        raise ConfigError(f"--resume: {recorded.parent} was run with other settings ({changed}); its results "
                          f"would mix with these: choose another --out")
    return old
