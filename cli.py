"""`worlddit`: the command-line face of the three stages. Composition only: every command builds its
package's config dataclass and calls that package; no logic lives here."""

from __future__ import annotations

import difflib
import importlib
import os
import shlex
import sys
from pathlib import Path
from typing import List, Optional

import typer
from typer.core import TyperGroup

from common.devices import DEVICE_NAMES, check_device_name
from common.distributed import Dist
from common.errors import ConfigError, UserError
from simulator.protocol import ENSEMBLE_K, INIT_STATES_PER_TASK, SUITES

DEBUG_ENV = "WORLDDIT_DEBUG"  # set (or pass --debug) for a traceback with every error
EXIT_REFUSED, EXIT_INTERRUPTED = 1, 130
# Commands that continue an interrupted run with --resume; the others resume when run again unchanged.
RESUMED_WITH_FLAG = ("train", "eval", "select")
# Usage errors (unknown options, bad values) are BadParameter's base class, whichever click typer runs on.
UsageError = typer.BadParameter.__mro__[1]


class _Commands(TyperGroup):
    """Every refusal as one line `worlddit: error: ...` on stderr: the project's own errors (common.errors) and
    usage errors; Ctrl-C as the command that resumes. Tracebacks are for bugs, or asked for with --debug."""

    def main(self, args=None, *rest, **kwargs):
        self.argv = list(sys.argv[1:] if args is None else args)
        self.debug = "--debug" in self.argv or bool(os.environ.get(DEBUG_ENV))
        return super().main(args, *rest, **kwargs)

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except UsageError as e:
            command = f" {ctx.invoked_subcommand}" if ctx.invoked_subcommand else ""
            _fail(f"{e.format_message()} (see: worlddit{command} --help)", e.exit_code)
        except (UserError, FileNotFoundError, FileExistsError, NotADirectoryError) as e:
            if self.debug:
                raise
            _fail(str(e), EXIT_REFUSED)
        except KeyboardInterrupt:
            argv = [a for a in self.argv if a != "--debug"]
            if ctx.invoked_subcommand in RESUMED_WITH_FLAG and "--resume" not in argv:
                argv.append("--resume")
            dist = Dist.from_env()
            launcher = ["worlddit"] if dist.world == 1 else [
                "torchrun", "--nproc-per-node", str(dist.local_world), "-m", "cli"]
            if dist.main:
                typer.echo(f"\nworlddit: interrupted; to continue, run: {shlex.join([*launcher, *argv])}", err=True)
            raise typer.Exit(EXIT_INTERRUPTED)


def _fail(message: str, code: int):
    typer.echo(f"worlddit: error: {message}", err=True)
    raise typer.Exit(code)


app = typer.Typer(cls=_Commands, add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False)


@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", help=f"Show a traceback with every error (or set "
                                        f"{DEBUG_ENV}=1).")) -> None:
    """WorldDiT: stage one `cache`, stage two `train`, stage three `eval` (each `--help` lists its options)."""


def _ints(csv: Optional[str]) -> Optional[List[int]]:
    try:
        return None if csv in (None, "") else [int(x) for x in csv.split(",")]
    except ValueError:
        raise ConfigError(f"{csv!r}: expected comma-separated integers, e.g. 0,3") from None


def _names(csv: Optional[str]) -> Optional[List[str]]:
    return None if csv in (None, "") else [x.strip() for x in csv.split(",") if x.strip()]


def _given(**values):
    """The options the user gave: None means "the config's default", so every default has one source."""
    return {k: v for k, v in values.items() if v is not None}


def _device(name: Optional[str]) -> Optional[str]:
    """Option callback: a device name this program runs on (None: the config's default)."""
    try:
        return None if name is None else check_device_name(name)
    except ConfigError as e:
        raise typer.BadParameter(str(e)) from None


def _checkpoint(path: Optional[Path]) -> Optional[Path]:
    """Option callback: a checkpoint folder, or a run folder meaning its newest checkpoint."""
    from model.io import CheckpointFormatError, resolve_checkpoint

    try:
        return None if path is None else resolve_checkpoint(path)
    except CheckpointFormatError as e:
        raise typer.BadParameter(str(e)) from None


def _defined(module: str, name: str):
    """`module.name`, imported when an option is checked rather than when the CLI starts (torch and the
    simulator are slow to import, and `--help` needs neither)."""
    return lambda: getattr(importlib.import_module(module), name)


def _eval_suites() -> dict:
    """The suites `eval` and `select` take: the five and the installed perturbation suites (read when checked)."""
    return importlib.import_module("simulator.tasks").eval_suites()


def _choice(values):
    """Option callback accepting one of `values` (a dict: its keys; a callable returning them, see
    `_defined`), suggesting the closest on a typo."""

    def check(value: Optional[str]) -> Optional[str]:
        if value is None:
            return None
        found = values() if callable(values) else values
        names = sorted(found) if isinstance(found, dict) else list(found)
        if value in names:
            return value
        close = difflib.get_close_matches(value, names, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(names)}; {hint}".rstrip("; "))

    return check


def _shard(value: Optional[str]) -> Optional[tuple[int, int]]:
    """Option callback: 'I/N', a job's share of an evaluation, I counting from 0 (None: unsharded)."""
    if value is None:
        return None
    index, sep, count = value.partition("/")
    if not (sep and index.isdigit() and count.isdigit() and int(index) < int(count)):
        raise typer.BadParameter(f"{value!r}: expected I/N with 0 <= I < N, e.g. 0/4 (I counts from 0)")
    return int(index), int(count)


def _fraction(value: Optional[float]) -> Optional[float]:
    """Option callback: a fraction in [0, 1) (None: the config's default)."""
    if value is not None and not 0.0 <= value < 1.0:
        raise typer.BadParameter(f"{value} is outside [0, 1)")
    return value



CUSTOM_SUITE = "custom"
_network_presets = _defined("model.config", "PRESETS")
_train_presets = _defined("training.config", "PRESETS")


# ---- stage one -----------------------------------------------------------------------------------------
@app.command()
def cache(
    raw_dir: Path = typer.Argument(..., exists=True, help="One suite's *_demo.hdf5 files (original or openvla's "
                                   "regenerated no_noops), or a LeRobot v2.x / v3.0 dataset directory."),
    suite: str = typer.Option(..., callback=_choice((*SUITES, CUSTOM_SUITE)),
                               help=f"LIBERO suite of the data ({CUSTOM_SUITE}: data of no LIBERO suite)."),
    out: Path = typer.Option(..., help="Cache directory to create or complete."),
    image_encoder: Optional[str] = typer.Option(None, help="timm model name (patch 16, 224); default: the MAE "
                                                "ViT-B/16, vit_base_patch16_224.mae."),
    image_weights: Optional[Path] = typer.Option(None, help="Local safetensors file; default: timm hub loading."),
    text_encoder: Optional[str] = typer.Option(None, help="HF hub id or save_pretrained dir; default: "
                                               "openai/clip-vit-base-patch32."),
    random_weights: bool = typer.Option(False, help="Random encoder weights (tests, smoke runs); recorded."),
    device: Optional[str] = typer.Option(None, callback=_device, help=DEVICE_NAMES),
    dtype: Optional[str] = typer.Option(None, callback=_choice(_defined("pipeline.encoders", "COMPUTE_DTYPES")),
                                        help="Encoder compute dtype; auto (default): bfloat16 on CUDA, float32 on "
                                             "a CPU."),
    batch_size: Optional[int] = typer.Option(None, help="Frames per encoder forward, batched across episodes "
                                             "(default 64)."),
    episodes_per_shard: Optional[int] = typer.Option(None, help="Episodes per shard (default 50)."),
    max_episodes: Optional[int] = typer.Option(None, help="Cache only the first N episodes (smoke runs)."),
    val_fraction: Optional[float] = typer.Option(None, callback=_fraction,
                                                 help="Fraction of episodes held out, chosen per episode, in [0, 1) "
                                                      "(default 0.02)."),
    workers: Optional[int] = typer.Option(None, help="Processes writing different shards in parallel (default 1)."),
    overwrite: bool = typer.Option(False, help="Replace an existing cache built with another configuration "
                                   "(only a folder holding a cache's build.json; the cache's own files only)."),
    repair: bool = typer.Option(False, help="Verify every chunk of the finished cache in --out and rebuild the "
                                "damaged shards (what `worlddit inspect` reports)."),
    drop_noops: bool = typer.Option(False, help="Drop no-op actions (|a[:6]| < 1e-4, gripper unchanged)."),
    token_dtype: Optional[str] = typer.Option(
        None, callback=_choice(_defined("cache_schemas.v2", "TOKEN_DTYPES")),
        help="Image tokens stored as float16 (default) or int8 (per-channel and per-token scales, about half "
             "the bytes)."),
    force: bool = typer.Option(False, help="Build even when the disk's free space is below the projected size."),
    source: Optional[str] = typer.Option(
        None, callback=_choice(_defined("pipeline.sources", "SOURCE_KINDS")),
        help="What RAW_DIR holds: auto (detected from its contents), libero-hdf5 or lerobot."),
    camera_keys: Optional[str] = typer.Option(None, help="A LeRobot dataset's PRIMARY,WRIST camera features "
                                              "(default: detected, e.g. observation.images.image,...wrist_image)."),
) -> None:
    """Stage one: LIBERO HDF5 or a LeRobot dataset -> frozen embeddings, RGB targets and window index as Zarr
    shards."""
    from pipeline.build import CacheConfig, build_cache

    build_cache(CacheConfig(
        raw_dir=raw_dir, suite=suite, out=out, random_weights=random_weights, overwrite=overwrite, repair=repair,
        drop_noops=drop_noops, force=force, **_given(
            image_encoder=image_encoder, image_weights=image_weights, text_encoder=text_encoder, device=device,
            dtype=dtype, batch_size=batch_size, episodes_per_shard=episodes_per_shard, max_episodes=max_episodes,
            val_fraction=val_fraction, workers=workers, token_dtype=token_dtype, source=source,
            camera_keys=_camera_keys(camera_keys))))


def _camera_keys(csv: Optional[str]) -> Optional[tuple]:
    keys = None if csv is None else tuple(k.strip() for k in csv.split(","))
    if keys is not None and (len(keys) != 2 or not all(keys)):
        raise typer.BadParameter(f"{csv!r}: expected PRIMARY,WRIST (two feature names)", param_hint="--camera-keys")
    return keys


@app.command()
def inspect(
    cache_dir: Path = typer.Argument(..., exists=True, file_okay=False,
                                     help="A cache directory written by `worlddit cache`."),
) -> None:
    """Summarize a cache and validate every shard (checksums included)."""
    from cache_schemas.inspect import inspect_cache

    raise typer.Exit(0 if inspect_cache(cache_dir) else 1)


@app.command("tiny-encoders")
def tiny_encoders(out: Path = typer.Argument(..., help="Directory for image.safetensors and text/.")) -> None:
    """Write tiny random encoders (a 64-wide ViT, a 32-wide CLIP text tower) for smoke runs; no download."""
    from pipeline.tiny_encoders import TINY_VIT, save_tiny_encoders

    paths = save_tiny_encoders(out)
    typer.echo(f"tiny random encoders written to {out}; pass them to `worlddit cache` as:")
    typer.echo(f"  --image-encoder {TINY_VIT} --image-weights {paths['image']} --text-encoder {paths['text']}")


@app.command("pretrain-encoder")
def pretrain_encoder(
    sources: list[Path] = typer.Argument(..., exists=True, help="Directories of *_demo.hdf5 and/or *_frames.hdf5 files "
                                          "(worlddit demo-frames) whose frames to learn from."),
    out: Path = typer.Option(..., help="Encoder weights to write (safetensors, timm layout)."),
    encoder: Optional[str] = typer.Option(None, help="timm ViT name (patch 16, 224); default: the tiny demo ViT."),
    steps: Optional[int] = typer.Option(None, help="Optimizer steps (default 3000)."),
    batch_size: Optional[int] = typer.Option(None, help="Images per step (default 64)."),
    lr: Optional[float] = typer.Option(None, help="Peak learning rate (default 1e-3)."),
    mask_ratio: Optional[float] = typer.Option(None, help="Fraction of patches masked (default 0.75)."),
    frame_stride: Optional[int] = typer.Option(None, help="Use every n-th frame of every demo (default 2; frames "
                                               "files: all)."),
    device: Optional[str] = typer.Option(None, callback=_device, help=DEVICE_NAMES),
    seed: Optional[int] = typer.Option(None, help="Seed of initialization, masks and order (default 0)."),
) -> None:
    """Pretrain a small image encoder as a masked autoencoder on simulator frames (no download needed)."""
    from pipeline.mae_pretrain import MAEConfig
    from pipeline.mae_pretrain import pretrain_encoder as run

    run(MAEConfig(sources=sources, out=out, **_given(encoder=encoder, steps=steps, batch_size=batch_size, lr=lr,
                                                     mask_ratio=mask_ratio, frame_stride=frame_stride,
                                                     device=device, seed=seed)))


# ---- network: `params` ------------------------------------------------------------------------------------
@app.command()
def params(
    preset: str = typer.Option("paper", callback=_choice(lambda: {**_network_presets(), **_train_presets()}),
                               help="A training preset (its network) or a network preset: paper, paper-finetune, "
                                    "demo, tiny."),
    as_json: bool = typer.Option(False, "--json", help="Print the counts as JSON."),
    accounting: bool = typer.Option(False, "--accounting", help="Also where the paper's larger counts could come "
                                    "from: variants of the network, the frozen encoders' full models."),
) -> None:
    """Parameters per module, trainable and frozen, beside the paper's 135.107M trainable / 399.084M total."""
    import json

    from model.params import accounting as paper_accounting
    from model.params import format_accounting, format_report, param_report

    train_presets = _train_presets()
    network = train_presets[preset].network.preset if preset in train_presets else preset
    config = _network_presets()[network]()
    report, rows = param_report(config), paper_accounting(config) if accounting else []
    if rows:
        report["accounting"] = [{"what": what.strip(), "ours": n, "paper": paper} for what, n, paper in rows]
    typer.echo(json.dumps(report, indent=2) if as_json else
               format_report(report) + (f"\n\n{format_accounting(rows)}" if rows else ""))


# ---- stage two: `train` ------------------------------------------------------------------------------------
@app.command()
def train(
    cache: List[Path] = typer.Option(..., exists=True, file_okay=False,
                                     help="Cache directory (repeatable: caches of the same encoders pool)."),
    out: Path = typer.Option(..., help="Run directory: checkpoints/, metrics.jsonl, tensorboard/."),
    preset: str = typer.Option("paper", callback=_choice(_train_presets),
                               help="Training preset (network, length, batch, schedule): paper, paper-finetune, "
                                    "demo (the CPU demo), tiny (tests, smoke runs)."),
    init: Optional[Path] = typer.Option(None, callback=_checkpoint,
                                        help="Checkpoint (or run folder) to fine-tune from (its weights)."),
    stats: Optional[str] = typer.Option(
        None, callback=_choice(_defined("training.config", "STATS_SOURCES")),
        help="Normalization statistics with --init: caches (those of the caches trained on; default) | init (the "
             "--init checkpoint's)."),
    resume: bool = typer.Option(False, help="Continue the run in --out from its newest checkpoint."),
    epochs: Optional[float] = typer.Option(None, help="Epochs over the train split (default: the preset's)."),
    max_steps: Optional[int] = typer.Option(None, help="Optimizer steps; overrides --epochs."),
    batch_size: Optional[int] = typer.Option(None, help="Per-process micro-batch."),
    global_batch: Optional[int] = typer.Option(
        None, help="Windows per optimizer step over all processes (paper: 640, fine-tune 512); the accumulation "
                   "follows from it, micro-batch and process count."),
    grad_accum: Optional[int] = typer.Option(None, help="Micro-batches per optimizer step (default: derived "
                                             "from the global batch)."),
    lr: Optional[float] = typer.Option(None, help="Peak learning rate (after warmup, before cosine)."),
    bf16: Optional[bool] = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast (default: on for CUDA)."),
    ema_decay: Optional[float] = typer.Option(None, help="Keep an EMA of the weights (saved as CKPT/ema)."),
    compile: bool = typer.Option(False, "--compile", help="torch.compile the network."),
    shuffle: Optional[str] = typer.Option(None, callback=_choice(("window", "episode")),
                                          help="window (global permutation) | episode (episode buffer)."),
    shuffle_episodes: Optional[int] = typer.Option(
        None, help="Episodes per buffer in episode mode (default: the preset's); a GPU holds up to three "
                   "buffers at a time."),
    workers: Optional[int] = typer.Option(None, help="Loader threads per rank (reading and cutting batches)."),
    preload: Optional[str] = typer.Option(
        None, callback=_choice(_defined("training.config", "PRELOAD_MODES")),
        help="Hold the train split in host or GPU memory, gathering windows by index (no file I/O per step; "
             "every rank a full copy); auto picks the GPU, else the host, where it fits. Default: none."),
    val_every: Optional[int] = typer.Option(None, help="Validation loss every N steps."),
    save_every: Optional[int] = typer.Option(None, help="Checkpoint every N steps."),
    keep: Optional[int] = typer.Option(None, help="Keep the last K checkpoints."),
    log_every: Optional[int] = typer.Option(None, help="metrics.jsonl / TensorBoard every N steps."),
    device: Optional[str] = typer.Option(None, callback=_device, help=f"{DEVICE_NAMES} (torchrun: cuda:LOCAL_RANK)."),
    seed: Optional[int] = typer.Option(None),
    context_steps: Optional[int] = typer.Option(None, help="C: observation steps per window (default: the preset's)."),
    horizon: Optional[int] = typer.Option(None, help="H: action chunk length (default: the preset's)."),
    state_noise: Optional[float] = typer.Option(
        None, help="Std of training-time noise on the standardized state inputs (0: off)."),
    rgb_patches: Optional[int] = typer.Option(
        None, help="RGB patches per camera the world objective predicts: an evenly spaced sub-grid of the "
                   "cached 8x8 (16 = 4x4; default: all 64)."),
    pad_start: Optional[bool] = typer.Option(
        None, "--pad-start/--no-pad-start", help="Also train on the C - 1 windows per episode whose context "
        "repeats the first frame, as the evaluator's first steps do (default: the preset's; paper presets on)."),
    loss_reduction: Optional[str] = typer.Option(
        None, callback=_choice(_defined("model.config", "LOSS_REDUCTIONS")),
        help="mean (over elements; default) | sum (per sample: the paper's squared norms, which weighs RGB "
                   "about 2000x more against actions)."),
    objective: Optional[str] = typer.Option(
        None, callback=_choice(_defined("training.config", "OBJECTIVES")),
        help="world (action and future-RGB losses; default) | action-only (the RGB loss weighted 0: its tokens "
             "and head built but not trained; the world objective's ablation)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Build everything, open the caches, print the plan "
                                 "(network, windows, global batch, schedule, checkpoints) and exit: writes nothing."),
) -> None:
    """Stage two: train the policy from caches alone (torchrun for several GPUs or nodes)."""
    from training import TrainConfig, Trainer

    cfg = TrainConfig.preset(
        preset, caches=cache, out=out, init=init, stats=stats, resume=resume or None, epochs=epochs,
        max_steps=max_steps, batch_size=batch_size, global_batch=global_batch, grad_accum=grad_accum, lr=lr,
        bf16=bf16, ema_decay=ema_decay, compile=compile or None, shuffle=shuffle, shuffle_episodes=shuffle_episodes,
        workers=workers, preload=preload,
        val_every=val_every, save_every=save_every, keep=keep, log_every=log_every, device=device, seed=seed,
        context_steps=context_steps, horizon=horizon, pad_start=pad_start, state_noise=state_noise,
        rgb_patches=rgb_patches, loss_reduction=loss_reduction, objective=objective)
    trainer = Trainer(cfg)
    if dry_run:
        typer.echo(trainer.plan())
    else:
        trainer.run()


@app.command("probe-inputs")
def probe_inputs(
    checkpoint: Path = typer.Argument(..., callback=_checkpoint, help="Policy checkpoint (or run) directory."),
    cache: List[Path] = typer.Option(..., exists=True, file_okay=False,
                                     help="Cache directory (repeat for several), as trained on."),
    split: str = typer.Option("val", callback=_choice(("val", "train")),
                              help="Windows of this split (val falls back to train when it has none)."),
    windows: int = typer.Option(256, help="Evenly spaced windows probed."),
    seed: int = typer.Option(0, help="Sampling noise seed (the same for every prediction)."),
) -> None:
    """Which inputs a policy acts on: how far its actions move when one input group is swapped between windows,
    relative to how far the labels differ (~1 followed, ~0 ignored)."""
    from training.probe import probe_checkpoint

    for group, value in probe_checkpoint(checkpoint, cache, split, windows, seed).items():
        typer.echo(f"{group:16s} {value:6.3f}")


# ---- stage three: `eval`, `select` ---------------------------------------------------------------------------
@app.command("eval")
def eval_(
    checkpoint: Path = typer.Argument(..., callback=_checkpoint,
                                      help="Policy checkpoint directory, or a run folder (its checkpoints/last)."),
    suite: str = typer.Option(..., callback=_choice(_eval_suites), help="LIBERO suite, or an installed "
                              "LIBERO-PRO perturbation of one (e.g. libero_goal_lan)."),
    out: Path = typer.Option(..., help="Output directory: results.jsonl, summary.json, videos/, mcap/."),
    tasks: Optional[str] = typer.Option(None, help="Comma-separated task indices, e.g. 0,3; default: all."),
    episodes_per_task: Optional[int] = typer.Option(
        None, help=f"Episodes per task, one per init state (default: all from --first-init on, "
                   f"{INIT_STATES_PER_TASK} per task; 10 in some perturbation suites)."),
    first_init: Optional[int] = typer.Option(None, help="First init state index (default 0)."),
    num_envs: Optional[int] = typer.Option(None, help="Simulator worker processes (one batched policy call "
                                           "across them; default 1)."),
    max_steps: Optional[int] = typer.Option(None, help="Policy steps per episode; default: the suite's limit."),
    device: Optional[str] = typer.Option(None, callback=_device, help=f"{DEVICE_NAMES} (torchrun: "
                                         "cuda:LOCAL_RANK)."),
    video: bool = typer.Option(False, help="Write an mp4 per episode (both cameras, step and outcome)."),
    mcap: bool = typer.Option(False, help="Write an MCAP per episode (cameras, actions, state, chunks)."),
    resume: bool = typer.Option(False, help="Continue the run in --out, skipping finished episodes."),
    ensemble_k: Optional[float] = typer.Option(None, help=f"Temporal ensembling weights exp(-k i), i = 0 the "
                                               f"oldest (default {ENSEMBLE_K})."),
    image_weights: Optional[Path] = typer.Option(None, help="The checkpoint's image-encoder weights file, if it "
                                                 "moved since training (its recorded checksum is checked)."),
    text_encoder: Optional[str] = typer.Option(None, help="The checkpoint's text encoder (save_pretrained dir), "
                                               "if it moved since training (checksum checked)."),
    seed: Optional[int] = typer.Option(None, help="Seed of the sampler's noise; each episode draws its own from "
                                       "(seed, task, init state) (default 0)."),
    shard: Optional[str] = typer.Option(None, callback=_shard, help="I/N: run this job's 1/N of the (task, init "
                                        "state) episodes, I from 0 (one job per machine); `worlddit eval-merge` "
                                        "joins the N folders."),
    allow_sim_drift: bool = typer.Option(False, help="Run even when the installed simulator does not reproduce "
                                         "LIBERO's init states; recorded in the summary."),
    instruct_as: Optional[int] = typer.Option(None, help="Language probe: every episode gets this task's "
                                              "instruction and ends at its goal; its own task's goal is scored too."),
    instruction: Optional[str] = typer.Option(None, help="Language probe: every episode gets this instruction "
                                              "(e.g. an unrelated one)."),
    zero_text: bool = typer.Option(False, "--zero-text", help="Language probe: the policy's text tokens are zeros."),
    trained_words: bool = typer.Option(False, "--trained-words", help="Language probe: every episode gets its own "
                                       "task's training words, on a perturbation suite too (`_lan`: its init "
                                       "states without its paraphrases)."),
    score_tasks: Optional[str] = typer.Option(None, help="Language probe: these tasks' goals (same scene) are "
                                              "checked in every episode too, e.g. 1,4,8 (goals.jsonl)."),
) -> None:
    """Stage three: closed-loop LIBERO rollouts, success per task and suite mean with 95% intervals (torchrun
    splits episodes across GPUs, --shard across machines)."""
    from evaluation.language_probe import InstructionProbe
    from evaluation.runner import EvalConfig, evaluate

    evaluate(EvalConfig(checkpoint=checkpoint, suite=suite, out=out, video=video, mcap=mcap, resume=resume,
                        allow_sim_drift=allow_sim_drift, **_given(
        tasks=_ints(tasks), episodes_per_task=episodes_per_task, first_init=first_init, num_envs=num_envs,
        max_steps=max_steps, device=device, ensemble_k=ensemble_k, image_weights=image_weights,
        text_encoder=text_encoder, seed=seed, shard_index=shard and shard[0], shard_count=shard and shard[1],
        probe=InstructionProbe.of(instruct_as, instruction, zero_text, trained_words, _ints(score_tasks)))))


@app.command("eval-merge")
def eval_merge(
    shards: List[Path] = typer.Argument(..., help="The --out folders of the N jobs of `eval --shard I/N`."),
    out: Path = typer.Option(..., help="Output directory: the results.jsonl, eval_config.json and summary.json one "
                             "unsharded run would have written (a language probe's goals too)."),
) -> None:
    """Join the shards of one evaluation (refused: other checkpoints or settings, missing or overlapping episodes)."""
    from evaluation.merge import merge_shards

    merge_shards(shards, out)


@app.command("compare")
def compare_(
    result_a: Path = typer.Argument(..., help="An eval --out folder (or its summary.json), or a lerobot-eval "
                                    "--output_dir."),
    result_b: Path = typer.Argument(..., help="Another, of the same suite."),
) -> None:
    """B against A per task and in all: the difference in points, Fisher's exact test, and whether it is beyond
    noise; episode by episode where both hold their episodes."""
    from evaluation.compare import compare, format_comparison, load_result

    (summary_a, outcomes_a), (summary_b, outcomes_b) = load_result(result_a), load_result(result_b)
    typer.echo(format_comparison(compare(summary_a, summary_b, (outcomes_a, outcomes_b)), str(result_a),
                                 str(result_b)))


@app.command("compare-seeds")
def compare_seeds(
    arm_a: str = typer.Argument(..., help="A glob of arm A's eval folders, one per training seed (quote it), "
                                "e.g. 'demo_out/ablation/world-seed*/eval_heldout'."),
    arm_b: str = typer.Argument(..., help="Arm B's, on the same episodes."),
    task: Optional[int] = typer.Option(None, help="Count only this task's episodes (default: all the folders')."),
) -> None:
    """Two training configurations over several seeds each: per seed and pooled, B - A with its interval, and a
    difference claimed only beyond the spread between seeds."""
    from evaluation.seeds import compare_arms, format_arms, load_arm

    a, b = load_arm(arm_a, task), load_arm(arm_b, task)
    only = "" if task is None else f" (task {task} only)"
    typer.echo(format_arms(a, b, compare_arms(a, b), arm_a + only, arm_b + only))


@app.command("select")
def select_(
    checkpoints: List[Path] = typer.Argument(..., help="Checkpoint folders, or run folders (all their checkpoints)."),
    suite: str = typer.Option(..., callback=_choice(_eval_suites), help="LIBERO suite, or an installed "
                              "LIBERO-PRO perturbation of one (e.g. libero_goal_lan)."),
    out: Path = typer.Option(..., help="Output directory: selection/, held_out/, selection.json."),
    selection_init_states: Optional[int] = typer.Option(
        None, help="The first init states of each task choose the checkpoint (default 30: the paper's 300 of "
                   "500 episodes)."),
    held_out_init_states: Optional[int] = typer.Option(
        None, help="The next init states evaluate the chosen one (default: all the rest)."),
    tasks: Optional[str] = typer.Option(None, help="Comma-separated task indices, e.g. 0,3; default: all."),
    num_envs: Optional[int] = typer.Option(None, help="Simulator worker processes."),
    max_steps: Optional[int] = typer.Option(None, help="Policy steps per episode; default: the suite's limit."),
    device: Optional[str] = typer.Option(None, callback=_device, help=f"{DEVICE_NAMES} (torchrun: cuda:LOCAL_RANK)."),
    resume: bool = typer.Option(False, help="Continue the selection in --out where it stopped."),
    ensemble_k: Optional[float] = typer.Option(None, help="Temporal ensembling weights exp(-k i)."),
    seed: Optional[int] = typer.Option(None, help="Seed of the sampler's noise (as in eval; default 0)."),
) -> None:
    """Stage three with the paper's checkpoint selection: successive halving among checkpoints on the first init
    states, then the chosen one on the rest; reports the held-out rate and the paper's aggregate."""
    from evaluation.selection import SelectionConfig, select

    select(SelectionConfig(checkpoints=checkpoints, suite=suite, out=out, tasks=_ints(tasks), resume=resume,
                           **_given(selection_init_states=selection_init_states, num_envs=num_envs,
                                    held_out_init_states=held_out_init_states, max_steps=max_steps,
                                    device=device, ensemble_k=ensemble_k, seed=seed)))


@app.command("check-sim")
def check_sim(
    suites: Optional[str] = typer.Option(None, help="Comma-separated suites (default: the five)."),
    tasks: Optional[str] = typer.Option(None, help="Comma-separated task indices within each suite; default: all."),
    init_states: Optional[int] = typer.Option(None, help="The first init states of each task (default: all the "
                                              "fingerprint holds)."),
    workers: Optional[int] = typer.Option(None, help="Processes settling tasks side by side (default: the cores)."),
    fingerprint: Optional[Path] = typer.Option(None, help="Reference to compare with (default: the one shipped)."),
    report: Optional[Path] = typer.Option(None, help="Also write every object's displacement to this JSON file."),
    record: bool = typer.Option(False, help="Write the installed simulator's fingerprint to --fingerprint "
                                "instead of checking (maintainers, after changing the pin)."),
) -> None:
    """Does the installed simulator reproduce LIBERO's init states? Settles every task's first init states
    (physics only) and compares each object's pose with the shipped fingerprint; exits non-zero on any drift."""
    from simulator.fingerprint import run_check_sim

    run_check_sim(suites=_names(suites), tasks=_ints(tasks), init_states=init_states, workers=workers,
                  fingerprint=fingerprint, report=report, record=record)


@app.command("export-lerobot")
def export_lerobot(
    checkpoint: Path = typer.Argument(..., exists=True, callback=_checkpoint,
                                      help="A policy checkpoint folder, or a run folder (its newest checkpoint)."),
    out: Path = typer.Option(..., help="Folder to create: what `lerobot-eval --policy.path=DIR` loads."),
    image_weights: Optional[Path] = typer.Option(None, help="The checkpoint's image-encoder weights file, if it "
                                                 "moved since training (its recorded checksum is checked)."),
    text_encoder: Optional[str] = typer.Option(None, help="The checkpoint's text encoder (save_pretrained dir), "
                                               "if it moved since training (checksum checked)."),
) -> None:
    """A checkpoint as a self-contained LeRobot policy folder (weights, encoders, processors; docs/LEROBOT.md)."""
    from evaluation.export_lerobot import ExportConfig, export_lerobot as export

    typer.echo(export(ExportConfig(checkpoint=checkpoint, out=out, image_weights=image_weights,
                                   text_encoder=text_encoder)))


@app.command("lerobot-libero-config")
def lerobot_libero_config(
    out: Path = typer.Argument(..., help="Folder for config.yaml and init_states/: run LeRobot with "
                               "LIBERO_CONFIG_PATH=OUT."),
    suites: Optional[str] = typer.Option(None, help="Comma-separated suites (default: the five)."),
) -> None:
    """The init states as LeRobot's LIBERO environment loads them (`.pruned_init`), and a LIBERO config pointing
    at them: lerobot-eval runs on this project's simulator package unpatched (docs/LEROBOT.md)."""
    from evaluation.lerobot_libero import write_libero_config

    names = None if suites is None else [s for s in suites.split(",") if s]
    typer.echo(write_libero_config(out, **_given(suites=names)))


# ---- the embedded demo: `demo-data`, `demo-frames` -------------------------------------------------------
# Options both demo commands take (one definition each; the values' defaults are the configs').
_DEMO_SUITE = typer.Option(..., callback=_choice(SUITES), help="LIBERO suite.")
_DEMO_TASKS = typer.Option(None, help="Comma-separated task indices within the suite (default 0).")
_DEMO_FIRST_INIT = typer.Option(None, help="First init state; episodes use consecutive init states (default 0).")
_DEMO_WORKERS = typer.Option(None, help="Processes that split the init states (default 1).")


@app.command("demo-data")
def demo_data(
    suite: str = _DEMO_SUITE,
    out: Path = typer.Option(..., help="Directory for the raw `<TASK_NAME>_demo.hdf5` files (one per task)."),
    tasks: Optional[str] = _DEMO_TASKS,
    episodes: Optional[int] = typer.Option(None, help="Init states tried per task; only successful episodes are "
                                           "kept (default 50)."),
    first_init: Optional[int] = _DEMO_FIRST_INIT,
    workers: Optional[int] = _DEMO_WORKERS,
    noise: Optional[float] = typer.Option(None, help="Std of Gaussian noise on the executed position action "
                                          "(clean labels; default 0)."),
    seed: Optional[int] = typer.Option(None, help="Seed of the noise (default 0)."),
    steps_after_success: Optional[int] = typer.Option(None, help="Steps recorded after success, so the release "
                                                      "is shown (default 10)."),
) -> None:
    """Record scripted-expert demonstrations in the simulator, in the raw LIBERO HDF5 layout."""
    from demos.record import DemoDataConfig, record_demos

    record_demos(DemoDataConfig(suite=suite, out=out, **_given(
        tasks=_ints(tasks), episodes=episodes, first_init=first_init, workers=workers, noise=noise, seed=seed,
        steps_after_success=steps_after_success)))


@app.command("demo-frames")
def demo_frames(
    suite: str = _DEMO_SUITE,
    out: Path = typer.Option(..., help="Directory for the `<TASK_NAME>_frames.hdf5` files (one per task)."),
    tasks: Optional[str] = _DEMO_TASKS,
    episodes: Optional[int] = typer.Option(None, help="Init states per task (default 40)."),
    first_init: Optional[int] = _DEMO_FIRST_INIT,
    stride: Optional[int] = typer.Option(None, help="Render every n-th state of each expert run (default 4)."),
    workers: Optional[int] = _DEMO_WORKERS,
) -> None:
    """Render camera frames of the clean scripted expert (no demonstrations) for `worlddit pretrain-encoder`."""
    from demos.frames import DemoFramesConfig, record_frames

    record_frames(DemoFramesConfig(suite=suite, out=out, **_given(
        tasks=_ints(tasks), episodes=episodes, first_init=first_init, stride=stride, workers=workers)))


if __name__ == "__main__":  # torchrun -m cli ...
    app()
