"""Stage three: the closed-loop evaluation over a pool of simulator workers (docs/DESIGN.md, "Evaluation protocol").

`run_episodes` is the loop (environments and policy behind `EnvPool` and `Agent`); `evaluate` composes it
from a config: the episode plan and its split across torchrun ranks, checkpoint and encoders, resume, outputs.
"""

from __future__ import annotations

import hashlib
import time
from collections import deque
from datetime import timedelta
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from common.distributed import Dist
from common.errors import ConfigError, UserError
from common.files import atomic_write_json, sha256_file
from common.records import refuse_other_settings
from evaluation.agent import Agent
from evaluation.language_probe import InstructionProbe
from evaluation.recording import open_recorders
from evaluation.results import (RESULTS, SETTINGS, SUMMARY, Episode, EpisodeResult, ResultsLog, format_table,
                                plan_episodes, shard, summarize)
from evaluation.workers import EnvFactory, EnvPool, SimulatorEnv
from model.io import WEIGHTS, load_policy, read_config, training_instructions
from simulator.protocol import ENSEMBLE_K, ENV_SEEDS

# Settings that change what an episode's result means, or which episodes a folder holds: a resumed run must use
# the same ones, and so must the shards `eval-merge` joins (with the plan's own settings, PLAN_KEYS).
RESUME_KEYS = ("weights_sha256", "suite", "max_steps", "ensemble_k", "seed", "env_seeds", "shard_index", "shard_count",
               "probe")
PLAN_KEYS = ("tasks", "first_init", "episodes_per_task")


@dataclass
class EvalConfig:
    """`worlddit eval`: which checkpoint, which episodes, what to record."""

    checkpoint: Path  # a policy checkpoint folder (the CLI also takes a run folder)
    suite: str  # LIBERO suite, or an installed perturbation of one (simulator.tasks.eval_suites)
    out: Path  # results.jsonl, summary.json, videos/, mcap/
    tasks: Optional[list[int]] = None  # task indices of the suite; default: every task
    episodes_per_task: Optional[int] = None  # one per init state from first_init on; default: all the rest
    first_init: int = 0  # the first init state evaluated
    num_envs: int = 1  # simulator worker processes, one batched policy call across them
    max_steps: Optional[int] = None  # policy steps per episode; default: the suite's protocol limit
    device: str = "auto"  # common.devices: auto | cpu | cuda | cuda:N
    video: bool = False  # an mp4 per episode
    mcap: bool = False  # an MCAP log per episode
    resume: bool = False  # continue the run in out, skipping finished episodes
    ensemble_k: float = ENSEMBLE_K  # temporal ensembling weights exp(-k i)
    image_weights: Optional[Path] = None  # where the checkpoint's image-encoder weights file is now, if moved
    text_encoder: Optional[str] = None  # where its text encoder (save_pretrained dir or hub id) is now, if moved
    seed: int = 0  # the sampler's noise: each episode draws from its own generator, seeded by (seed, episode)
    shard_index: int = 0  # this job's share of the plan (`--shard I/N`): episodes I, I + N, I + 2N, ...
    shard_count: int = 1  # N: jobs (machines) the plan is split across; `eval-merge` joins their folders
    allow_sim_drift: bool = False  # run even when the installed simulator does not reproduce LIBERO's init states
    probe: Optional[InstructionProbe] = None  # what the instruction does (evaluation/language_probe.py)
    reply_timeout_s: float = field(default=600.0, repr=False)  # a worker silent this long is replaced


@dataclass
class _Running:
    episode: Episode
    started: float
    recorders: list
    steps: int = 0
    acting: bool = False  # False while its reset is outstanding
    actions: "hashlib._Hash" = field(default_factory=hashlib.sha256)  # of the executed actions, float32


class BrokenSetup(UserError, RuntimeError):
    """Many episodes in a row ended in an error: the setup is broken (rendering, assets, memory), not an episode."""


class _HoldErrors:
    """Passes results on, holding errors back until a clean episode ends. `limit` errors in a row abort the
    run with those episodes unrecorded, so a broken setup cannot fill results.jsonl with errors that a
    `--resume` would then skip; the held ones are lost if the process dies, and simply rerun on resume."""

    def __init__(self, on_result: Callable[[EpisodeResult], None], limit: int):
        self._on_result, self._limit, self._held = on_result, limit, []

    def __call__(self, result: EpisodeResult) -> None:
        if result.error is None:
            self.flush()
            self._on_result(result)
            return
        self._held.append(result)
        if len(self._held) >= self._limit:
            raise BrokenSetup(f"{len(self._held)} episodes in a row ended in an error, the last: {result.error!r}. "
                              f"Stopping: these episodes are not recorded; fix the setup and rerun with --resume.")

    def flush(self) -> None:
        for result in self._held:
            self._on_result(result)
        self._held.clear()


def run_episodes(episodes: list[Episode], agent: Agent, pool: EnvPool, max_steps: int,
                 on_result: Callable[[EpisodeResult], None],
                 recorders_for: Callable[[Episode], list] = lambda episode: [],
                 max_error_streak: Optional[int] = None, seed: int = 0) -> None:
    """Run every episode on the pool's environments. Each loop iteration steps all acting environments
    once (one batched encoder call, one batched policy call for those due to replan) and picks up the
    environments whose reset finished meanwhile, so a slow reset does not stall the others. Each episode's
    sampler noise is seeded by `Episode.seed(seed)`, so which environment, batch or order it runs in does not
    change it. `max_error_streak` errors in a row (default max(5, 2 x envs)) raise BrokenSetup."""
    queue, running = deque(episodes), {}
    report = _HoldErrors(on_result, max_error_streak or max(5, 2 * pool.size))

    def launch(slot: int) -> None:
        if queue:
            episode = queue.popleft()
            running[slot] = _Running(episode, time.perf_counter(), recorders_for(episode))
            pool.send(slot, "reset", (episode.suite, episode.task, episode.init_index))

    def finish(slot: int, obs, success: bool, error: Optional[str] = None) -> None:
        run = running.pop(slot)
        outcome = "error" if error else "success" if success else "failure"
        for recorder in run.recorders:
            recorder.finish(run.steps, obs, outcome)
        report(EpisodeResult.of(run.episode, success, run.steps, time.perf_counter() - run.started, error,
                                run.actions.hexdigest()[:16], torch.get_num_threads()))
        launch(slot)

    for slot in range(pool.size):
        launch(slot)
    while running:
        acting = [slot for slot, run in running.items() if run.acting]
        replies = pool.receive(must=acting, may=[slot for slot in running if slot not in acting])
        fresh = {}
        for slot, (status, payload) in sorted(replies.items()):
            run = running[slot]
            if status == "error":
                finish(slot, None, False, error=payload)
            elif not run.acting:  # reset done: the policy's first observation
                run.acting = True
                agent.start(slot, run.episode.language, run.episode.seed(seed))
                fresh[slot] = payload
            else:
                obs, done = payload
                run.steps += 1
                if done or run.steps >= max_steps:
                    finish(slot, obs, done)
                else:
                    fresh[slot] = obs
        agent.observe(fresh)
        for slot, (action, chunk) in agent.act(list(fresh)).items():
            run = running[slot]
            run.actions.update(np.asarray(action, np.float32).tobytes())
            for recorder in run.recorders:
                recorder.record(run.steps, fresh[slot], action, chunk)
            pool.send(slot, "step", action)
    report.flush()


def load_checkpoint_and_encoders(checkpoint: Path, device, image_weights: Optional[Path] = None,
                                 text_encoder: Optional[str] = None):
    """(policy, meta, image encoder, text encoder) of a stage-two checkpoint; `image_weights` / `text_encoder`
    stand in for encoder files that have moved (their recorded checksums still decide)."""
    from pipeline.encoders import load_encoders

    policy, meta = load_policy(checkpoint, device)
    if "encoders" not in meta:
        raise ConfigError(f"{checkpoint}: its config.json names no frozen encoders ('encoders'), so the "
                          f"image/text features it was trained on cannot be rebuilt; save it with stage two")
    # The compute dtype the cache was encoded with, so live tokens match the training features.
    image, text = load_encoders(meta["encoders"], device, meta["encoders"].get("compute_dtype", "auto"),
                                image_weights, text_encoder)
    return policy, meta, image, text


def evaluate(config: EvalConfig, env_factory: EnvFactory = SimulatorEnv) -> Optional[dict]:
    """Evaluate a checkpoint (this job's shard of the plan); returns the summary on rank 0 (None on other ranks)."""
    from common.devices import resolve_device

    dist = Dist.from_env()
    rank, world_size = dist.rank, dist.world
    if world_size > 1:  # only for barriers; ranks may finish hours apart
        torch.distributed.init_process_group("gloo", timeout=timedelta(hours=24))
    out = Path(config.out)
    settings = _settings(config)
    plan = shard(plan_of(settings), config.shard_index, config.shard_count)
    log = ResultsLog(out / RESULTS)
    recorded = _check_out_dir(out, log, settings, config.resume, torch.get_num_threads())
    if "torch_threads" in recorded:  # a folder from before each episode recorded its own count: its episodes' count
        settings["torch_threads"] = recorded["torch_threads"]
    meta = read_config(Path(config.checkpoint))  # a broken checkpoint is refused before the simulator is checked,
    if config.probe is not None:
        config.probe.instruct(plan, meta)  # and so is a probe it cannot run (tasks outside the suite, no words)
    simulator = _check_simulator(config, plan, rank, world_size)
    _barrier(world_size)  # every rank has checked the directory before any rank writes to it
    if rank == 0:
        atomic_write_json(out / SETTINGS, settings)
    finished = log.finished()
    todo = [e for e in shard(plan, rank, world_size) if e.key not in finished]

    device = resolve_device(config.device)  # this rank's GPU under torchrun
    if todo:
        policy, meta, image_encoder, text_encoder = load_checkpoint_and_encoders(
            config.checkpoint, device, config.image_weights, config.text_encoder)
        probe = config.probe
        if probe is not None:  # the language probe: its text tokens, its goal-scoring environment and instruction
            text_encoder, env_factory = probe.text_encoder(text_encoder), probe.env_factory()
        agent = Agent(policy, image_encoder, text_encoder, device, ensemble_k=config.ensemble_k)
        todo = instructed_as_trained(todo, meta)
        if probe is not None:
            todo = probe.instruct(todo, meta)
        with EnvPool(min(config.num_envs, len(todo)), env_factory, config.reply_timeout_s) as pool, \
                _Progress(len(todo), rank, world_size) as progress:
            def on_result(result: EpisodeResult) -> None:
                log.append(result)
                progress.update(result)

            run_episodes(todo, agent, pool, settings["max_steps"], on_result,
                         lambda episode: open_recorders(out, episode, config.video, config.mcap) + (
                             [probe.recorder(out, episode)] if probe is not None else []), seed=config.seed)
    _barrier(world_size)
    if world_size > 1:
        torch.distributed.destroy_process_group()
    if rank != 0:
        return None
    shard_mark = {"shard": f"{config.shard_index}/{config.shard_count}"} if config.shard_count > 1 else {}
    return write_summary(out, plan, log.read(), simulator, config.probe, shard_mark)


def write_summary(out: Path, plan: list[Episode], results: list[EpisodeResult], simulator: Optional[dict],
                  probe: Optional[InstructionProbe], marks: Optional[dict] = None) -> dict:
    """summary.json of a finished run (or of merged shards), printed as a table; with a probe, its
    language_summary.json too (from out/goals.jsonl), under the returned summary's "probe"."""
    summary = summarize(plan, results) | {"simulator": simulator}
    summary |= (probe.summary_marks() if probe is not None else {}) | (marks or {})
    atomic_write_json(out / SUMMARY, summary)
    print(format_table(summary))
    if probe is not None:
        summary["probe"] = probe.summarize(out, plan)
    return summary


def plan_of(settings: dict) -> list[Episode]:
    """The whole plan of a run with these settings (`_settings`), before any split across jobs or ranks."""
    from simulator import list_tasks

    tasks = _select_tasks(list_tasks(settings["suite"]), settings["tasks"])
    return plan_episodes(settings["suite"], tasks, settings["first_init"], settings["episodes_per_task"])


def _check_simulator(config: EvalConfig, plan: list[Episode], rank: int, world_size: int) -> Optional[dict]:
    """Rank 0 checks that the installed simulator settles the planned tasks' init states as LIBERO's were made
    (simulator.fingerprint.precheck) and returns its record; a refusal is raised on every rank."""
    from simulator import fingerprint

    record = refusal = None
    if rank == 0:
        try:
            record = fingerprint.precheck(config.suite, sorted({e.task for e in plan}), config.allow_sim_drift,
                                          workers=config.num_envs)
        except UserError as e:
            refusal = e
    if world_size > 1:
        box = [refusal]
        torch.distributed.broadcast_object_list(box, src=0)
        [refusal] = box
    if refusal is not None:
        raise refusal
    return record


def instructed_as_trained(episodes: list[Episode], meta: dict) -> list[Episode]:
    """Each episode with the instruction its task's training data gave it (the checkpoint's task -> instruction
    table): LIBERO's `task.language` and the raw files' `problem_info` word many tasks differently (all of
    libero_spatial's). A task the table lacks (never trained on, or a checkpoint without the table) keeps
    LIBERO's `task.language`, and is named. A perturbation suite's episodes keep their suite's own words: a
    paraphrase (`_lan`) is the perturbation, and its tasks carry the base tasks' names."""
    from simulator.tasks import suite_info

    if episodes and suite_info(episodes[0].suite).perturbation is not None:
        return episodes
    trained = training_instructions(meta)
    untrained = sorted({e.task_name for e in episodes if e.task_name not in trained})
    if untrained:
        print(f"[eval] no training instruction recorded for {len(untrained)} task(s), instructed with LIBERO's "
              f"task.language: {', '.join(untrained)}", flush=True)
    return [replace(e, language=trained.get(e.task_name, e.language)) for e in episodes]


def _settings(config: EvalConfig) -> dict:
    from simulator.tasks import init_state_count, suite_info

    suite = suite_info(config.suite)  # the five or a perturbation suite; its protocol constants are its base's
    available = init_state_count(config.suite)  # 50, or 10 in some perturbation suites
    episodes = config.episodes_per_task if config.episodes_per_task is not None else available - config.first_init
    last = config.first_init + episodes
    if config.first_init < 0 or episodes < 1 or last > available:
        raise ConfigError(f"init states {config.first_init}..{last - 1} outside 0..{available - 1} "
                          f"({config.suite} has {available} per task)")
    if config.num_envs < 1 or (config.max_steps is not None and config.max_steps < 1):
        raise ConfigError("--num-envs and --max-steps must be >= 1")
    if not 0 <= config.shard_index < config.shard_count:
        raise ConfigError(f"--shard {config.shard_index}/{config.shard_count}: I counts from 0 to N - 1")
    settings = {k: v for k, v in asdict(config).items() if k != "reply_timeout_s"}
    settings["checkpoint"] = str(Path(config.checkpoint).resolve())
    settings["weights_sha256"] = sha256_file(Path(config.checkpoint) / WEIGHTS)  # a "last" checkpoint moves on
    settings["out"] = str(config.out)
    settings["image_weights"] = config.image_weights and str(config.image_weights)
    settings["episodes_per_task"] = episodes
    settings["max_steps"] = config.max_steps or suite.max_steps
    settings["env_seeds"] = ENV_SEEDS  # the fixtures' layout of each episode (simulator.protocol.env_seed)
    return settings


def _select_tasks(tasks: list, indices: Optional[list[int]]) -> list:
    if indices is None:
        return tasks
    bad = [i for i in indices if not 0 <= i < len(tasks)]
    if bad:
        raise ConfigError(f"--tasks {bad} outside 0..{len(tasks) - 1}")
    return [tasks[i] for i in indices]


def _check_out_dir(out: Path, log: ResultsLog, settings: dict, resume: bool, threads: int) -> dict:
    """Refuses a folder holding results unless resumed, and a resume under other settings; warns when the folder's
    episodes ran at other torch thread counts than `threads`. Returns the recorded settings ({} for none)."""
    if not resume:
        if log.read():
            raise ConfigError(f"{log.path} already holds results: pass --resume to continue that run, "
                              f"or choose another --out")
        return {}
    recorded = refuse_other_settings(out / SETTINGS, settings, RESUME_KEYS, current_settings)
    # errors are rerun at this run's count, so only the finished episodes' counts stay in the folder
    counts = {r.torch_threads for r in log.read(recorded.get("torch_threads")) if r.error is None} - {None}
    if counts - {threads}:
        held = ", ".join(map(str, sorted(counts)))
        hint = f"OMP_NUM_THREADS={held} resumes as it was" if len(counts) == 1 else "it already mixes counts"
        print(f"[eval] warning: {out} holds episodes run at {held} torch threads, this run has {threads}: on the "
              f"CPU the policy's last bits follow the thread count, so its episodes compare with another run's by "
              f"rate, not one by one ({hint})", flush=True)
    return recorded


def current_settings(recorded: dict) -> dict:
    """An eval_config.json's settings in the form this version writes: a probe recorded before one of its fields
    existed gets that field's default, so that resuming or merging its folder compares like with like."""
    probe = InstructionProbe.from_record(recorded.get("probe"))
    return {**recorded, "probe": None if probe is None else asdict(probe)}


def _barrier(world_size: int) -> None:
    if world_size > 1:
        torch.distributed.barrier()


class _Progress:
    """Progress bar (or lines): episodes done and the running success rate of this run."""

    def __init__(self, total: int, rank: int, world_size: int):
        from common.progress import progress

        self._bar = progress(total=total, unit="episode", desc=f"eval rank {rank}" if world_size > 1 else "eval",
                         position=rank, dynamic_ncols=True)
        self._done = self._successes = self._errors = 0

    def update(self, result: EpisodeResult) -> None:
        self._done += 1
        self._successes += result.success
        self._errors += result.error is not None
        self._bar.set_postfix(success=f"{self._successes}/{self._done} ({100 * self._successes / self._done:.1f}%)",
                              errors=self._errors, refresh=False)
        self._bar.update()

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc) -> None:
        self._bar.close()
