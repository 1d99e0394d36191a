"""Staged checkpoint selection, as in the paper's protocol: of each task's init states, the first
`selection_init_states` choose among a run's checkpoints by successive halving, and the chosen checkpoint alone
is then evaluated on the rest (held out). The paper's 500 episodes per suite (10 tasks x 50 init states) include
its 300 selection episodes, so its aggregate counts the chosen checkpoint's selection episodes too; the held-out
rate is the one selection did not see. Both are reported.

Halving: the selection init states are cut into R = ceil(log2(candidates)) consecutive blocks; every surviving
checkpoint plays the next block and the better half (by successes over all blocks so far; a tie goes to the later
checkpoint) survives, until one is left. Every (stage, checkpoint) is an ordinary `evaluate` run in its own
folder, so `resume` continues an interrupted selection exactly where it stopped.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

from common.distributed import Dist
from common.errors import ConfigError
from common.files import atomic_write_json
from common.records import refuse_other_settings
from evaluation.results import EpisodeResult, ResultsLog, format_rate
from evaluation.runner import EvalConfig, evaluate
from evaluation.stats import wilson_interval
from evaluation.workers import EnvFactory, SimulatorEnv
from model.io import CHECKPOINTS, CONFIG
from simulator.protocol import ENSEMBLE_K

SELECTION_INIT_STATES = 30  # per task: the paper's 300 of its 500 episodes on a 10-task suite
STAGES, HELD_OUT, SETTINGS, REPORT = "selection", "held_out", "selection_config.json", "selection.json"
# What fixes the meaning of a selection's results: a resumed one must agree on them.
_RESUME_KEYS = ("candidates", "suite", "tasks", "selection_init_states", "held_out_init_states", "max_steps",
                "ensemble_k", "seed")


@dataclass
class SelectionConfig:
    checkpoints: list[Path]                   # checkpoint folders, or run folders (all their checkpoints)
    suite: str                                # LIBERO suite
    out: Path                                 # selection/, held_out/, selection.json
    selection_init_states: int = SELECTION_INIT_STATES  # the first init states of each task, for selection
    held_out_init_states: Optional[int] = None  # the next ones, for the chosen checkpoint; None: all the rest
    tasks: Optional[list[int]] = None         # default: every task of the suite
    num_envs: int = 1                         # simulator worker processes
    max_steps: Optional[int] = None           # default: the suite's protocol limit
    device: str = "auto"                      # common.devices: auto | cpu | cuda | cuda:N
    resume: bool = False                      # continue the selection in out
    ensemble_k: float = ENSEMBLE_K            # temporal ensembling weights exp(-k i)
    seed: int = 0                             # the sampler's noise (evaluation.runner.EvalConfig.seed)


def candidates(paths: list[Path]) -> list[Path]:
    """The checkpoints to choose from, in the order given; a run folder stands for its checkpoints, oldest first
    (its `last` link is one of them)."""
    out: list[Path] = []
    for path in map(Path, paths):
        if (path / CHECKPOINTS).is_dir():
            found = sorted({p.resolve() for p in (path / CHECKPOINTS).iterdir()
                            if not p.name.startswith(".") and (p / CONFIG).is_file()}, key=lambda p: p.name)
            if not found:
                raise ConfigError(f"{path / CHECKPOINTS} holds no complete checkpoint to select from")
            out += found
        elif (path / CONFIG).is_file():
            out.append(path.resolve())
        else:
            raise ConfigError(f"{path}: neither a checkpoint ({CONFIG} missing) nor a run folder ({CHECKPOINTS}/)")
    if len(set(out)) != len(out):
        raise ConfigError("a checkpoint is named twice among the candidates")
    return out


def stage_blocks(n_candidates: int, init_states: int) -> list[tuple[int, int]]:
    """(first init state, count) of each halving stage: ceil(log2(n)) consecutive blocks of the selection's
    init states, as even as they divide (at least one stage, even for a single candidate)."""
    stages = max(1, math.ceil(math.log2(n_candidates))) if n_candidates > 1 else 1
    if init_states < stages:
        raise ConfigError(f"{n_candidates} checkpoints need {stages} halving stages, but only {init_states} "
                          f"selection init states were given: give at least one per stage")
    bounds = [round(s * init_states / stages) for s in range(stages + 1)]
    return [(lo, hi - lo) for lo, hi in zip(bounds, bounds[1:])]


def survivors(ranked: list[Path], successes: dict[Path, int], keep: int) -> list[Path]:
    """The `keep` checkpoints with the most successes; a tie goes to the later one (`ranked` is oldest first)."""
    order = sorted(range(len(ranked)), key=lambda i: (successes[ranked[i]], i), reverse=True)
    return [ranked[i] for i in sorted(order[:keep])]


def select(config: SelectionConfig, env_factory: EnvFactory = SimulatorEnv) -> dict:
    """Run (or resume) the selection and the chosen checkpoint's held-out evaluation; returns the report, also
    written to OUT/selection.json."""
    settings = _settings(config)
    out, pool = Path(config.out), settings["candidates"]
    ranked = [Path(p) for p in pool]
    names = {c: f"c{i:02d}_{c.name}" for i, c in enumerate(ranked)}
    _check_out_dir(out, settings, config.resume)
    main = Dist.from_env().main
    if main:
        atomic_write_json(out / SETTINGS, settings)

    totals = {c: [0, 0] for c in ranked}  # successes, episodes over the stages played
    alive, stages = ranked, []
    blocks = stage_blocks(len(ranked), config.selection_init_states)
    for s, (first, count) in enumerate(blocks):
        played = {}
        for c in alive:
            played[names[c]] = _counts(_run(config, c, out / STAGES / f"stage{s}" / names[c], first, count,
                                            env_factory))
            totals[c][0] += played[names[c]]["successes"]
            totals[c][1] += played[names[c]]["episodes"]
        keep = 1 if s == len(blocks) - 1 else math.ceil(len(alive) / 2)
        alive = survivors(alive, {c: totals[c][0] for c in alive}, keep)
        stages.append({"init_states": [first, first + count - 1], "played": played,
                       "kept": [names[c] for c in alive]})
    [chosen] = alive
    first = config.selection_init_states
    held_results = _run(config, chosen, out / HELD_OUT / names[chosen], first, settings["held_out_init_states"],
                        env_factory)
    held = _counts(held_results)
    picked = {"successes": totals[chosen][0], "episodes": totals[chosen][1]}
    together = {k: picked[k] + held[k] for k in picked}
    report = {"suite": config.suite, "candidates": {names[c]: str(c) for c in ranked}, "stages": stages,
              "chosen": {"name": names[chosen], "checkpoint": str(chosen)}, "selection": picked,
              "held_out": held, "held_out_rate": _rate(held),
              "held_out_wilson95": _interval(held), "held_out_tasks": _per_task(held_results),
              "paper_aggregate": _rate(together), "paper_aggregate_wilson95": _interval(together)}
    if main:
        atomic_write_json(out / REPORT, report)
        print(format_report(report), flush=True)
    return report


def format_report(report: dict) -> str:
    def pct(counts: dict) -> str:
        return f"{counts['successes']}/{counts['episodes']} ({format_rate(_rate(counts), _interval(counts))})"

    lines = [f"[select] {report['suite']}: {len(report['candidates'])} checkpoints, {len(report['stages'])} stages"]
    for s, stage in enumerate(report["stages"]):
        first, last = stage["init_states"]
        played = ", ".join(f"{name} {pct(c)}" for name, c in stage["played"].items())
        lines.append(f"[select] stage {s} (init states {first}..{last}): {played}; kept {', '.join(stage['kept'])}")
    held = report["held_out"]
    together = {k: report["selection"][k] + held[k] for k in ("successes", "episodes")}
    lines += [f"[select] chosen {report['chosen']['name']} ({report['chosen']['checkpoint']})",
              f"[select] held-out success {pct(held)}; with its selection episodes (the paper's aggregate) "
              f"{pct(together)}"]
    lines += [f"[select]   held-out task {row['task']:>2}: {pct(row)}  {row['task_name']}"
              for row in report["held_out_tasks"]]
    return "\n".join(lines)


def _run(config: SelectionConfig, checkpoint: Path, out: Path, first: int, count: int,
         env_factory: EnvFactory) -> list[EpisodeResult]:
    """One checkpoint on init states first .. first + count - 1 of every task: an ordinary (resumable) eval.
    Its results come from the results file, which every torchrun rank has finished writing when eval returns."""
    evaluate(EvalConfig(checkpoint=checkpoint, suite=config.suite, out=out, tasks=config.tasks,
                        episodes_per_task=count, first_init=first, num_envs=config.num_envs,
                        max_steps=config.max_steps, device=config.device, resume=True,
                        ensemble_k=config.ensemble_k, seed=config.seed), env_factory)
    return ResultsLog(out / "results.jsonl").read()


def _counts(results: list[EpisodeResult]) -> dict:
    return {"successes": sum(r.success for r in results), "episodes": len(results)}


def _per_task(results: list[EpisodeResult]) -> list[dict]:
    tasks: dict[int, list[EpisodeResult]] = {}
    for r in results:
        tasks.setdefault(r.task, []).append(r)
    rows = [{"task": t, "task_name": rs[0].task_name, **_counts(rs)} for t, rs in sorted(tasks.items())]
    return [{**row, "success_rate": _rate(row), "wilson95": _interval(row)} for row in rows]


def _rate(counts: dict) -> Optional[float]:
    return counts["successes"] / counts["episodes"] if counts["episodes"] else None


def _interval(counts: dict) -> Optional[tuple[float, float]]:
    return wilson_interval(counts["successes"], counts["episodes"])


def _settings(config: SelectionConfig) -> dict:
    from simulator.tasks import init_state_count

    available = init_state_count(config.suite)  # 50, or 10 in some perturbation suites
    if not 1 <= config.selection_init_states < available:
        raise ConfigError(f"--selection-init-states {config.selection_init_states}: choose "
                          f"1..{available - 1} ({config.suite} has {available} init states per task), leaving "
                          f"init states to hold out")
    rest = available - config.selection_init_states
    held_out = rest if config.held_out_init_states is None else config.held_out_init_states
    if not 1 <= held_out <= rest:
        raise ConfigError(f"--held-out-init-states {held_out}: choose 1..{rest} (the init states after the "
                          f"selection's {config.selection_init_states})")
    settings = asdict(config)
    settings.update(candidates=[str(c) for c in candidates(config.checkpoints)], out=str(config.out),
                    held_out_init_states=held_out, checkpoints=[str(c) for c in config.checkpoints])
    return settings


def _check_out_dir(out: Path, settings: dict, resume: bool) -> None:
    previous = out / SETTINGS
    if not resume:
        if previous.exists():
            raise ConfigError(f"{out} already holds a selection: pass --resume to continue it, or choose another "
                              f"--out")
        return
    refuse_other_settings(previous, settings, _RESUME_KEYS)
