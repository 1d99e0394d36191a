"""`worlddit compare-seeds A B`: the two arms of an ablation (two training configurations), each trained with
several seeds and evaluated on the same episodes, compared as docs/DEMO_RESULTS.md claims differences.

One run of a configuration is one sample of its training seed, which alone can move a 10-episode rate from nearly
none to nearly all (docs/DEMO_RESULTS.md), so an arm is its seeds' runs: their episodes pooled (the rate, its
Wilson interval, Newcombe's interval of the difference, Fisher's exact test) and the spread of its seeds' rates,
which a pooled count hides. A difference is claimed only where both say so: the pooled interval excludes 0 and
the two arms' ranges of seed rates do not overlap, which needs MIN_SEEDS runs per arm (one run has no spread to
compare). Each run's last validation action loss (its metrics.jsonl) is shown beside its rate. The pooled interval
counts episodes as independent, which they are not where seeds differ (ten of one policy are alike), so the seeds'
own test is shown as well: an exact permutation test of the arms' mean seed rates, with the smallest p its seed
counts allow.
"""

from __future__ import annotations

import glob
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from common.errors import ConfigError
from common.files import read_json_object
from evaluation.compare import load_result
from evaluation.results import SETTINGS, SUCCESS_GOAL, format_rate
from evaluation.stats import difference_interval, fisher_exact, permutation_test, wilson_interval
from training.metrics_log import METRICS
from training.trainer import TRAIN_CONFIG

VAL_ACTION_LOSS = "val_loss_action"  # the key of the trainer's validation action loss in metrics.jsonl
MIN_SEEDS = 2  # runs per arm before a difference can be claimed: a single run's rate says nothing of its seed spread


@dataclass(frozen=True)
class SeedRun:
    """One training seed's evaluation: an eval folder and the run its checkpoint came from."""

    folder: Path
    seed: Optional[int]  # the training seed (its run's train_config.json), None when the run is not found
    successes: int
    episodes: int
    val_action_loss: Optional[float]  # the run's last validation action loss, None when not found
    test: tuple[str, Optional[int]]  # (suite, the task whose goal success counts; None: each its own)

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


def load_arm(pattern: str, task: Optional[int] = None) -> list[SeedRun]:
    """The eval folders a glob pattern matches (one per training seed), sorted; all of one suite and holding
    the same finished episodes, so that their rates are of the same test. With `task`, only that task's episodes
    count (a multi-task policy's arms compared on one of its tasks)."""
    folders = sorted(Path(p) for p in glob.glob(pattern))
    if not folders:
        raise ConfigError(f"{pattern}: matches no eval folder")
    runs, episodes = [], {}
    for folder in folders:
        summary, outcomes = load_result(folder)
        if outcomes is None or not summary["complete"] or summary["errors"]:
            raise ConfigError(f"{folder}: not a finished evaluation without errors (run `worlddit eval ... --resume`)")
        test = (summary["suite"], summary.get(SUCCESS_GOAL))
        episodes[folder] = (test, frozenset(outcomes))
        counted = [success for (t, _), success in outcomes.items() if task is None or t == task]
        if not counted:
            raise ConfigError(f"{folder}: no episode of task {task} (it holds tasks "
                              f"{', '.join(map(str, sorted({t for t, _ in outcomes})))})")
        run = _run_dir(folder)
        runs.append(SeedRun(folder, _training_seed(run), sum(counted), len(counted), _last_val_action_loss(run),
                            test))
    if len(set(episodes.values())) > 1:
        raise ConfigError(f"{pattern}: the folders hold different suites, goals or episodes "
                          f"({', '.join(map(str, folders))}); an arm's seeds are evaluated on the same episodes")
    return runs


def _run_dir(eval_folder: Path) -> Optional[Path]:
    """The training run of the evaluated checkpoint (RUN/checkpoints/NAME) where it still is, else the folder
    holding the eval folder when that is a run (`demo-ablation`'s RUN/eval_heldout, moved or kept in results/)."""
    checkpoint = Path(read_json_object(eval_folder / SETTINGS).get("checkpoint", ""))
    for run in (checkpoint.parent.parent, eval_folder.parent):
        if (run / METRICS).is_file():
            return run
    return None


def _training_seed(run: Optional[Path]) -> Optional[int]:
    config = run / TRAIN_CONFIG if run else None
    return read_json_object(config).get("seed") if config and config.is_file() else None


def _last_val_action_loss(run: Optional[Path]) -> Optional[float]:
    if run is None:
        return None
    rows = [json.loads(line) for line in (run / METRICS).read_text().splitlines() if VAL_ACTION_LOSS in line]
    return rows[-1][VAL_ACTION_LOSS] if rows else None


def compare_arms(a: list[SeedRun], b: list[SeedRun]) -> dict:
    """Both arms pooled and their seed ranges; B - A with Newcombe's 95% interval and Fisher's p on the pools;
    the permutation test of the seeds' rates (`seed_p`, and `seed_p_floor`, the least its seed counts allow);
    `beyond_noise` when the interval excludes 0 and the seed ranges, of MIN_SEEDS runs or more each, are apart.
    Arms of different suites, or counting different goals (`eval --instruct-as`), are refused."""
    tests = {r.test for r in (*a, *b)}
    if len(tests) > 1:
        raise ConfigError(f"the arms are evaluated on different suites or count different goals "
                          f"({', '.join(sorted(map(_test_name, tests)))}): nothing to compare")
    pooled = [(sum(r.successes for r in arm), sum(r.episodes for r in arm)) for arm in (a, b)]
    ranges = [(min(r.rate for r in arm), max(r.rate for r in arm)) for arm in (a, b)]
    (sa, na), (sb, nb) = pooled
    low, high = difference_interval(sa, na, sb, nb)
    apart = ranges[0][1] < ranges[1][0] or ranges[1][1] < ranges[0][0]
    enough = min(len(a), len(b)) >= MIN_SEEDS
    seed_p, seed_p_floor = permutation_test([r.rate for r in a], [r.rate for r in b])
    return {"pooled": pooled, "seed_ranges": ranges, "difference": sb / nb - sa / na, "difference_95": (low, high),
            "p": fisher_exact(sa, na, sb, nb), "seed_ranges_apart": apart,
            "seed_p": seed_p, "seed_p_floor": seed_p_floor, "enough_seeds": enough,
            "beyond_noise": enough and apart and (low > 0 or high < 0)}


def _test_name(test: tuple) -> str:
    suite, goal = test
    return suite if goal is None else f"{suite} counting task {goal}'s goal"


def format_arms(a: list[SeedRun], b: list[SeedRun], result: dict, name_a: str, name_b: str) -> str:
    """The table `compare-seeds` prints: a row per seed run, a pooled row per arm, the difference in words."""
    def loss(run: SeedRun) -> str:
        return "-" if run.val_action_loss is None else f"{run.val_action_loss:.4f}"

    lines = [f"{'arm':<3}  {'seed':>4}  {'success':<28}  {'val action loss':>15}  eval folder", "-" * 100]
    for side, arm, (s, n) in (("A", a, result["pooled"][0]), ("B", b, result["pooled"][1])):
        for run in arm:
            lines.append(f"{side:<3}  {'-' if run.seed is None else run.seed:>4}  {run.successes:>3}/{run.episodes:<3} "
                         f"{format_rate(run.rate, wilson_interval(run.successes, run.episodes)):<20}  "
                         f"{loss(run):>15}  {run.folder}")
        lines.append(f"{side:<3}  {'all':>4}  {s:>3}/{n:<3} {format_rate(s / n, wilson_interval(s, n)):<20}  "
                     f"{'':>15}  {len(arm)} seeds")
    spans = " and ".join(f"{100 * lo:.0f}..{100 * hi:.0f}% ({side})"
                         for side, (lo, hi) in zip("AB", result["seed_ranges"]))
    low, high = result["difference_95"]
    lines += ["-" * 100, f"A: {name_a}", f"B: {name_b}",
              f"B - A = {100 * result['difference']:+.1f} points pooled (95% interval {100 * low:+.1f}.."
              f"{100 * high:+.1f}, Fisher p = {result['p']:.3g}); "
              f"{'beyond noise' if result['beyond_noise'] else 'within noise'}: the seeds' rates span {spans}, "
              f"{'apart' if result['seed_ranges_apart'] else 'overlapping'}"
              f"{'' if result['enough_seeds'] else f' (no claim below {MIN_SEEDS} seeds per arm)'}",
              f"seeds as the samples: permutation p = {result['seed_p']:.3g} on the mean seed rates "
              f"({len(a)} against {len(b)} seeds: no p below {result['seed_p_floor']:.3g})"]
    return "\n".join(lines)
