"""`worlddit eval-merge SHARD_DIR... --out DIR`: the folders of the N jobs of one evaluation (`eval --shard I/N`,
one per machine) joined into the folder one unsharded run would have written: its results.jsonl in plan order,
eval_config.json and summary.json, and for a language probe its goals.jsonl and language_summary.json. Shards of
different checkpoints or settings, a shard twice, a missing shard, or episodes that overlap or are missing are
refused: the merged numbers must be those of one run."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Optional

from common.errors import ConfigError
from common.files import atomic_write_json, atomic_write_text
from common.records import describe_differences
from evaluation.language_probe import GOALS, InstructionProbe, read_goals
from evaluation.results import RESULTS, SETTINGS, SUMMARY, EpisodeResult, ResultsLog
from evaluation.runner import PLAN_KEYS, RESUME_KEYS, current_settings, plan_of, write_summary

_SHARED_KEYS = tuple(k for k in (*RESUME_KEYS, *PLAN_KEYS) if k != "shard_index")  # what every shard agrees on
SHOWN = 3  # missing or overlapping episodes named in a refusal


class ShardMismatch(ConfigError):
    """The folders given are not the complete, disjoint shards of one evaluation."""


def merge_shards(shards: list[Path], out: Path) -> dict:
    """Join the shard folders into `out`; returns the summary (also written to out/summary.json)."""
    shards, out = [Path(s) for s in shards], Path(out)
    settings = [current_settings(_read_json(s / SETTINGS, s)) for s in shards]
    first = settings[0]
    for shard, s in zip(shards[1:], settings[1:]):
        changed = describe_differences({k: first.get(k) for k in _SHARED_KEYS}, {k: s.get(k) for k in _SHARED_KEYS})
        if changed:
            raise ShardMismatch(f"{shard} is not a shard of the evaluation in {shards[0]} ({changed})")
    count = first.get("shard_count") or 1  # a folder from before sharding is its evaluation's one shard
    indices = [s["shard_index"] for s in settings]
    repeated = sorted({i for i in indices if indices.count(i) > 1})
    missing = sorted(set(range(count)) - set(indices))
    if repeated or missing:
        raise ShardMismatch(f"shards {'repeated' if repeated else 'missing'}: "
                            f"{', '.join(f'{i}/{count}' for i in repeated or missing)} (give each of 0..{count - 1} "
                            f"once)")
    if out.resolve() in {s.resolve() for s in shards} or (out / RESULTS).exists():
        raise ConfigError(f"{out} already holds results: choose an empty --out for the merged evaluation")

    plan = plan_of(first)
    results = _disjoint_results(shards, plan, [s.get("torch_threads") for s in settings])
    simulators = [_read_json(s / SUMMARY, s).get("simulator") or {} for s in shards]
    for shard, record in zip(shards[1:], simulators[1:]):
        if record.get("versions") != simulators[0].get("versions"):
            raise ShardMismatch(f"{shards[0]} and {shard} ran on different simulators ({simulators[0].get('versions')} "
                                f"and {record.get('versions')}): their results would mix")

    probe = InstructionProbe.from_record(first.get("probe"))
    goals = _disjoint_goals(shards, plan) if probe is not None else None

    order = {e.key: n for n, e in enumerate(plan)}
    results.sort(key=lambda r: order[r.key])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / RESULTS, "".join(json.dumps(asdict(r)) + "\n" for r in results))
    merged = {k: v for k, v in first.items() if k != "torch_threads"}  # each merged line carries its own
    atomic_write_json(out / SETTINGS, {**merged, "out": str(out), "shard_index": 0, "shard_count": 1,
                                       "merged_from": [str(s) for s in shards]})
    if goals is not None:
        atomic_write_text(out / GOALS, "".join(json.dumps(goals[e.task, e.init_index]) + "\n" for e in plan))
    return write_summary(out, plan, results, simulators[0], probe)


def _disjoint_results(shards: list[Path], plan: list, threads: list[Optional[int]]) -> list[EpisodeResult]:
    """Every planned episode's result, each from exactly one shard. `threads`: each shard's eval_config.json
    thread count, which a shard from before each episode recorded its own gives to its episodes' lines."""
    planned, seen, results = {e.key for e in plan}, {}, []
    for shard, count in zip(shards, threads):
        for r in ResultsLog(shard / RESULTS).read(count):
            if r.key not in planned:
                raise ShardMismatch(f"{shard} holds an episode outside the evaluation's plan: {_name(r.key)}")
            if r.key in seen:
                raise ShardMismatch(f"episode {_name(r.key)} is in both {seen[r.key]} and {shard}")
            seen[r.key] = shard
            results.append(r)
    missing = [_name(e.key) for e in plan if e.key not in seen]
    if missing:
        raise ShardMismatch(f"{len(missing)} planned episodes have no result ({_listed(missing)}): finish their shard "
                            f"with `worlddit eval ... --shard I/N --resume`")
    return results


def _disjoint_goals(shards: list[Path], plan: list) -> dict[tuple[int, int], dict]:
    """The probe's goals.jsonl lines by (task, init_index): every planned episode's, each from one shard (a
    finished shard logs an episode's goals before its result)."""
    planned, goals, seen = {(e.task, e.init_index) for e in plan}, {}, {}
    for shard in shards:
        for key, line in read_goals(shard / GOALS).items():
            if key not in planned:
                raise ShardMismatch(f"{shard / GOALS} holds an episode outside the evaluation's plan: task {key[0]} "
                                    f"init state {key[1]}")
            if key in seen:
                raise ShardMismatch(f"the goals of task {key[0]} init state {key[1]} are in both {seen[key]} and "
                                    f"{shard}")
            seen[key], goals[key] = shard, line
    missing = [f"task {e.task} init state {e.init_index}" for e in plan if (e.task, e.init_index) not in goals]
    if missing:
        raise ShardMismatch(f"{len(missing)} planned episodes have a result but no goals line ({_listed(missing)}): "
                            f"a language probe's shards are merged with their {GOALS}")
    return goals


def _listed(names: list[str]) -> str:
    """The first SHOWN names, and how many more."""
    more = f" and {len(names) - SHOWN} more" if len(names) > SHOWN else ""
    return ", ".join(names[:SHOWN]) + more


def _name(key: tuple[str, int, int]) -> str:
    suite, task, init = key
    return f"{suite} task {task} init state {init}"


def _read_json(path: Path, shard: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{shard}: no {path.name}: not the folder of a finished `worlddit eval`")
    return json.loads(path.read_text())
