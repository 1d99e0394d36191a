"""`worlddit compare A B`: two evaluations of one suite side by side, per task and in all, with Fisher's exact
test of each difference and, in words, whether it is beyond noise.

A result is an eval output folder (its summary.json, also what `eval-merge` and each stage of `select` write),
a summary.json itself, or a `lerobot-eval` output folder (evaluation/lerobot_results.py). Per-task p-values are
Holm-adjusted over the tasks both results hold, so that a suite of many tasks does not call a difference between
identical policies beyond noise by chance. Where both results hold their episodes (an eval folder's results.jsonl,
LeRobot's eval_info.json), the episodes both ran are also set side by side, and those whose outcomes differ named.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError
from common.files import read_json_object
from evaluation.lerobot_results import is_lerobot_eval, read_lerobot_eval
from evaluation.results import RESULTS, SETTINGS, SUCCESS_GOAL, SUMMARY, ResultsLog, format_rate, success_goal_marks
from evaluation.stats import ALPHA, difference_interval, fisher_exact, holm, mcnemar_exact, wilson_interval


Outcomes = dict[tuple[int, int], bool]  # success by (task, init state)


def load_result(path: Path) -> tuple[dict, Outcomes | None]:
    """(summary, its episodes' outcomes or None where the folder does not hold them) of an eval folder, a
    summary.json given directly, or a lerobot-eval folder."""
    path = Path(path)
    if is_lerobot_eval(path):
        return read_lerobot_eval(path)
    file = path / SUMMARY if path.is_dir() else path
    if not file.is_file():
        raise ConfigError(f"{path}: no {SUMMARY} (give an eval --out folder or its {SUMMARY}, or a lerobot-eval "
                          "--output_dir)")
    summary = read_json_object(file)
    if "tasks" not in summary or "suite" not in summary:
        raise ConfigError(f"{file}: not an eval summary (no 'suite' and 'tasks')")
    settings = file.parent / SETTINGS
    if SUCCESS_GOAL not in summary and settings.is_file():  # a summary that does not say: its run's probe does
        probe = read_json_object(settings).get("probe")
        summary |= success_goal_marks(probe.get("instruct_as") if isinstance(probe, dict) else None)
    log = file.parent / RESULTS
    if not log.is_file():
        return summary, None
    return summary, {(r.task, r.init_index): r.success for r in ResultsLog(log).read() if r.suite == summary["suite"]}


def compare(a: dict, b: dict, outcomes: tuple[Outcomes | None, Outcomes | None] = (None, None)) -> dict:
    """Per-task and overall counts of both summaries (over the tasks both hold), B - A in points with Newcombe's
    95% interval, and Fisher's exact two-sided p (per task also Holm-adjusted); with both results' outcomes, the
    episodes both ran and those that differ."""
    if a["suite"] != b["suite"]:
        raise ConfigError(f"the results are of different suites ({a['suite']} and {b['suite']}): nothing to compare")
    goals = [s.get(SUCCESS_GOAL) for s in (a, b)]
    if goals[0] != goals[1]:
        raise ConfigError(f"the results count different goals (A: {_goal_counted(goals[0])}, B: "
                          f"{_goal_counted(goals[1])}): nothing to compare")
    rows_a, rows_b = ({row["task"]: row for row in s["tasks"] if row["episodes"]} for s in (a, b))
    shared = sorted(rows_a.keys() & rows_b.keys())
    if not shared:
        raise ConfigError("the two results share no task with finished episodes")
    tasks = [_difference(rows_a[t], rows_b[t]) | {"task": t, "task_name": rows_a[t]["task_name"]} for t in shared]
    for row, adjusted in zip(tasks, holm([row["p"] for row in tasks])):
        row["p_holm"] = adjusted
    pooled = [{k: sum(rows[t][k] for t in shared) for k in ("successes", "episodes")} for rows in (rows_a, rows_b)]
    return {"suite": a["suite"], "tasks": tasks, "overall": _difference(*pooled),
            "only_a": sorted(rows_a.keys() - rows_b.keys()), "only_b": sorted(rows_b.keys() - rows_a.keys()),
            "caveats": {side: _caveat(s) for side, s in (("A", a), ("B", b)) if _caveat(s)},
            "episodes": _episode_agreement(*outcomes) if None not in outcomes else None}


def _goal_counted(task) -> str:
    return "each task's own" if task is None else f"task {task}'s in every task (eval --instruct-as {task})"


def _episode_agreement(a: Outcomes, b: Outcomes) -> dict:
    shared = sorted(a.keys() & b.keys())
    differ = [{"task": t, "init_index": i, "a": a[t, i], "b": b[t, i]} for t, i in shared if a[t, i] != b[t, i]]
    only_a = sum(d["a"] for d in differ)  # successes of A alone; the rest of `differ` are B's alone
    only_b = len(differ) - only_a
    return {"shared": len(shared), "agree": len(shared) - len(differ), "differ": differ, "only_a": only_a,
            "only_b": only_b, "mcnemar_p": mcnemar_exact(only_a, only_b)}


def _caveat(summary: dict) -> str:
    """What makes a result's counts less than its plan's: unfinished episodes, and errors counted as failures."""
    notes = [f"{summary['episodes']}/{summary['planned']} planned episodes finished"] if not summary["complete"] else []
    if summary["errors"]:
        notes.append(f"{summary['errors']} ended in an error, counted as failures")
    return "; ".join(notes)


def _difference(a: dict, b: dict) -> dict:
    counts = (a["successes"], a["episodes"], b["successes"], b["episodes"])
    return {"a": [a["successes"], a["episodes"]], "b": [b["successes"], b["episodes"]],
            "difference": b["successes"] / b["episodes"] - a["successes"] / a["episodes"],
            "difference_95": difference_interval(*counts), "p": fisher_exact(*counts)}


def verdict(difference: float, p: float) -> str:
    """The comparison in words."""
    if p < ALPHA:
        better = "B" if difference > 0 else "A"
        return f"beyond noise: {better} is better (p = {p:.3g} < {ALPHA})"
    return f"within noise (p = {p:.3g} >= {ALPHA}): these episodes do not tell A and B apart"


def format_comparison(result: dict, name_a: str, name_b: str) -> str:
    def counts(pair) -> str:
        s, n = pair
        return f"{s:>3}/{n:<3} {format_rate(s / n, wilson_interval(s, n))}"

    lines = [f"A: {name_a}", f"B: {name_b}", f"{result['suite']}: success, 95% intervals; B - A in points; Fisher "
             f"exact p, per task Holm-adjusted over {len(result['tasks'])} tasks",
             f"{'task':>4}  {'A':<30}  {'B':<30}  {'B - A':>6}  {'p':>6}  {'p Holm':>6}  name", "-" * 110]
    for row in result["tasks"]:
        name = row["task_name"] + ("  *" if row["p_holm"] < ALPHA else "")
        lines.append(f"{row['task']:>4}  {counts(row['a']):<30}  {counts(row['b']):<30}  "
                     f"{100 * row['difference']:+6.1f}  {row['p']:6.3f}  {row['p_holm']:6.3f}  {name}")
    overall = result["overall"]
    lo, hi = overall["difference_95"]
    lines += ["-" * 110, f"{'all':>4}  {counts(overall['a']):<30}  {counts(overall['b']):<30}  "
                         f"{100 * overall['difference']:+6.1f}  {overall['p']:6.3f}",
              f"overall: B - A = {100 * overall['difference']:+.1f} points (95% interval {100 * lo:+.1f}.."
              f"{100 * hi:+.1f}), {verdict(overall['difference'], overall['p'])}"]
    flagged = [row for row in result["tasks"] if row["p_holm"] < ALPHA]
    lines.append(f"tasks beyond noise (*, Holm-adjusted p < {ALPHA}): "
                 + (", ".join(f"{row['task']} ({verdict(row['difference'], row['p_holm'])})" for row in flagged)
                    if flagged else "none"))
    for side, only in (("A", result["only_a"]), ("B", result["only_b"])):
        if only:
            lines.append(f"only {side} holds tasks {', '.join(map(str, only))}: left out of the comparison")
    lines += [f"{side}: {caveat}" for side, caveat in result["caveats"].items()]
    if (episodes := result["episodes"]) is not None:
        lines.append(f"episode by episode: {episodes['agree']} of the {episodes['shared']} (task, init state) "
                     f"episodes both ran have the same outcome; paired (McNemar exact, {episodes['only_a']} "
                     f"won by A alone, {episodes['only_b']} by B alone): "
                     f"{verdict(episodes['only_b'] - episodes['only_a'], episodes['mcnemar_p'])}"
                     + "".join(f"\n  task {d['task']} init state {d['init_index']}: A {_outcome(d['a'])}, "
                               f"B {_outcome(d['b'])}" for d in episodes["differ"]))
    return "\n".join(lines)


def _outcome(success: bool) -> str:
    return "success" if success else "failure"
