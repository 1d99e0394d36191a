"""`worlddit cache`: plan, write missing shards (in parallel processes or torchrun ranks), then write the
tables, text embeddings, statistics and manifest last. Re-running the same command completes a build."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schemas import v1, v2
from cache_schemas.reader import open_cache
from cache_schemas.validate import CacheError
from common.devices import resolve_device
from common.distributed import Dist
from common.errors import UserError
from common.files import UnsafePathError, atomic_write, atomic_write_json, make_exclusive_dir, sha256_file, \
    temporary_name
from common.records import describe_differences
from pipeline import encoders as enc
from pipeline.cache_folder import SHARD_NAME, is_own_shard, is_own_text, read_build_record, refuse_link, \
    refuse_links, remove_cache
from pipeline.plan import EpisodePlan, plan_cache
from pipeline.preprocess import preprocessing_constants
from pipeline.shard_writer import full_disk_resumable, shard_is_complete
from pipeline.sources import source_of
from pipeline.windows import window_constants, window_starts


@dataclass
class CacheConfig:
    """`worlddit cache`: what to read, which frozen encoders, how to lay out and split the cache."""

    raw_dir: Path                              # the source: LIBERO HDF5 task files or a LeRobot dataset
    suite: str                                 # LIBERO suite of the data (a LeRobot set keeps its tasks), or custom
    out: Path                                  # the cache directory to create or complete
    image_encoder: str = enc.IMAGE_ENCODER_DEFAULT  # timm ViT name (patch 16 at 224)
    image_weights: Path | None = None          # local safetensors file instead of the hub's weights
    text_encoder: str = enc.TEXT_ENCODER_DEFAULT  # CLIP text tower: hub id or save_pretrained directory
    random_weights: bool = False               # seeded random encoders (tests, smoke runs), recorded as such
    device: str = "auto"                       # common.devices: auto | cpu | cuda | cuda:N
    dtype: str = "auto"                        # encoder compute dtype; auto: bfloat16 on CUDA, float32 on a CPU
    batch_size: int = 64                       # frames per encoder forward, batched across episodes
    episodes_per_shard: int = 50               # consecutive episodes per shard (the unit of writing and resume)
    max_episodes: int | None = None            # only the first N episodes (smoke runs)
    val_fraction: float = 0.02                 # share of episodes held out, chosen per episode by a hash
    workers: int = 1                           # processes writing different shards
    overwrite: bool = False                    # replace a cache of another configuration (its own files only)
    drop_noops: bool = False                   # drop no-op actions (plan.noop_keep_mask)
    source: str = "auto"  # pipeline.sources.SOURCE_KINDS: what raw_dir holds; auto detects it from the contents
    camera_keys: tuple[str, str] | None = None  # a LeRobot dataset's (primary, wrist) features; None: detected
    token_dtype: str = v2.TOKEN_DTYPE_DEFAULT  # image tokens stored as float16, or int8 with scales (v2.py)
    force: bool = False                        # build even when the disk's free space is below the projection
    repair: bool = False                       # verify every chunk of a finished cache, rebuild damaged shards


# Room beyond the projected frame bytes: tables, text embeddings, metadata and the filesystem's own overhead.
DISK_MARGIN_FRACTION = 0.05
DISK_MARGIN_BYTES = 64 << 20


class DiskSpaceError(UserError, RuntimeError):
    """The cache's disk has less free space than the build is projected to need."""


class CacheConfigMismatch(UserError, RuntimeError):
    """An output folder that holds another build, or no cache at all."""


def _log(msg: str) -> None:
    print(f"[cache] {msg}", flush=True)


def _build_record(cfg: CacheConfig, source, image_identity: dict, text_identity: dict, dtype: str) -> dict:
    """Everything the cache's bytes depend on; a re-run must match it to continue a build."""
    return {
        "schema": v1.BUILD_SCHEMA,
        "suite": cfg.suite,
        "encoders": {"image": image_identity, "text": text_identity, "compute_dtype": dtype},
        "preprocessing": preprocessing_constants(),
        "windows": window_constants(),
        "source": {**source.describe(), "tasks": _task_records(source)},
        "sources": [{"file": p.relative_to(source.root).as_posix(), "checksum": sha256_file(p)}
                    for p in source.files()],
        "options": {"episodes_per_shard": cfg.episodes_per_shard, "max_episodes": cfg.max_episodes,
                    "val_fraction": cfg.val_fraction, "drop_noops": cfg.drop_noops,
                    "token_dtype": cfg.token_dtype},
    }


def _task_records(source) -> list[dict]:
    """Per task: its LIBERO name, where its instruction came from, and how many episodes the source has."""
    counts = np.bincount([ep.task_index for ep in source.episodes()], minlength=len(source.tasks))
    return [{"task_index": i, "task_name": t.name, "instruction_from": t.instruction_from,
             "num_episodes": int(n)} for i, (t, n) in enumerate(zip(source.tasks, counts))]


def _source_line(cfg: CacheConfig, source: dict) -> str:
    skipped = source.get("skipped_episodes")
    return (f"source: {source['format']} {source['version']} in {cfg.raw_dir}" +
            (f"; skipped {skipped} episodes whose instruction is no {cfg.suite} task" if skipped else ""))


def _barrier() -> None:
    import torch.distributed as dist

    if Dist.from_env().world > 1:
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        dist.barrier()


def build_cache(cfg: CacheConfig) -> Path:
    dist = Dist.from_env()
    rank, world = dist.rank, dist.world
    out = Path(cfg.out)
    source = source_of(cfg)
    tasks = source.tasks
    episodes = plan_cache(source, cfg.episodes_per_shard, cfg.max_episodes, cfg.drop_noops, cfg.val_fraction)
    device = resolve_device(cfg.device)
    dtype = enc.resolve_dtype(cfg.dtype, device)
    image = enc.load_image_encoder(cfg.image_encoder, cfg.image_weights, cfg.random_weights, device, dtype)
    text = enc.load_text_encoder(cfg.text_encoder, cfg.random_weights, device)
    record = _build_record(cfg, source, image.identity, text.identity, str(dtype).removeprefix("torch."))
    _check_disk(out, record, episodes, cfg.force, log=rank == 0)
    if rank == 0:
        with full_disk_resumable(out, "writing the build record"):
            _claim(out, record, cfg.overwrite)
    _barrier()
    _claim(out, record, overwrite=False)  # every rank checks what rank 0 wrote
    if cfg.repair and rank == 0:
        _remove_damaged_shards(out)
    _barrier()

    shards: dict[int, list[EpisodePlan]] = {}
    for ep in episodes:
        shards.setdefault(ep.shard, []).append(ep)
    todo = [s for s in sorted(shards) if not shard_is_complete(out / v1.SHARDS / v1.shard_name(s))]
    if rank == 0:
        _log(f"{cfg.suite}: {len(tasks)} tasks, {len(episodes)} episodes, {sum(e.length for e in episodes)} "
             f"frames in {len(shards)} shards ({len(shards) - len(todo)} already complete)")
        _log(_source_line(cfg, record["source"]))
        _log(f"image encoder {image.identity['name']} ({image.identity['source']}), text encoder "
             f"{text.identity['name']} ({text.identity['source']}), {device} {record['encoders']['compute_dtype']}")
        if "random" in (image.identity["source"], text.identity["source"]):
            _log("RANDOM encoder weights, as asked: for tests and smoke runs only, recorded in the manifest")
        _log_split(episodes, cfg.val_fraction)
    mine = todo[rank::world]
    (out / v1.SHARDS).mkdir(parents=True, exist_ok=True)
    from pipeline.shard_runner import run_shards

    run_shards(cfg, out, source, {s: shards[s] for s in mine}, image, record, show_progress=rank == 0)
    _barrier()
    if rank == 0:
        with full_disk_resumable(out, "writing the tables and the manifest"):
            _finalize(cfg, out, tasks, episodes, text, record)
    return out


def _remove_damaged_shards(out: Path) -> None:
    """--repair: check every chunk's crc32c of every shard the finished cache's manifest counts, as `worlddit
    inspect` does, and remove the damaged ones (only those, at the cache's own shard names: a Zarr store there
    that is not one of the cache's is left alone), so that this run writes them again; missing shards it
    writes anyway."""
    import zarr

    from cache_schemas.validate import check_manifest, check_shard, read_manifest
    from common.progress import progress

    path = out / v1.MANIFEST
    if not path.is_file():
        raise CacheConfigMismatch(f"--repair: {out} holds no finished cache; run the same command without "
                                  f"--repair to complete the build")
    manifest = read_manifest(path)
    check_manifest(manifest, path)
    dims, specs = v2.dims(v1.dims_from_manifest(manifest)), v2.frame_arrays(v2.token_dtype_of(manifest))
    folder = out / v1.SHARDS
    shards = sorted(p for p in folder.iterdir() if SHARD_NAME.fullmatch(p.name)
                    and int(p.name.removesuffix(".zarr")) < manifest["counts"]["shards"]) if folder.is_dir() else []
    for path in shards:
        refuse_link(path)
    damaged = []
    for path in progress(shards, desc="verifying", unit="shard"):
        if not is_own_shard(path):
            damaged.append(path)  # at the cache's own name, unfinished or its record unreadable
            continue
        try:
            group = zarr.open_group(path, mode="r")
            problems = check_shard(group, path, group.attrs["num_frames"], specs, dims, deep=True)
        except Exception as e:  # an unreadable index or metadata is damage too
            problems = [f"{path.name}: {e}"]
        if problems:
            damaged.append(path)
    for path in damaged:
        if not (path / "zarr.json").is_file():
            raise CacheConfigMismatch(f"--repair: {path} is not a Zarr store, so not one of this cache's "
                                      f"shards; refusing to remove it: move it away and run again")
    for path in damaged:
        shutil.rmtree(path)
    _log(f"repair: {len(damaged)} damaged shard(s) removed to be rebuilt: {', '.join(p.name for p in damaged)}"
         if damaged else "repair: every complete shard verified, nothing damaged")


def _log_split(episodes: list[EpisodePlan], val_fraction: float) -> None:
    """The split's sizes, and a warning when one side is empty (training then logs no validation loss)."""
    val = sum(ep.split == "val" for ep in episodes)
    _log(f"split: {len(episodes) - val} train, {val} val episodes (--val-fraction {val_fraction:g})")
    if val == 0 and val_fraction > 0:
        _log(f"WARNING: the val split is empty ({len(episodes)} episodes at --val-fraction {val_fraction:g}); "
             f"training will log no validation loss: raise --val-fraction for one")
    if val == len(episodes):
        _log("WARNING: every episode is in the val split: the train split is empty; lower --val-fraction")


def _human(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.1f} MB"


def _check_disk(out: Path, record: dict, episodes: list[EpisodePlan], force: bool, log: bool) -> None:
    """Print the projected size of the frames still to write (frames x bytes per frame of the format, before
    the RGB targets' compression: an upper bound) and refuse, before anything is written, when the disk
    holding `out` has less free space than that plus a margin (unless `force`)."""
    token_dtype = record["options"]["token_dtype"]
    per_frame = v2.bytes_per_frame(token_dtype, v2.dims(v1.dims_from_manifest(record)))
    continuing = _same_build(read_build_record(out), record)  # else --overwrite removes the shards there
    todo = sum(ep.length for ep in episodes
               if not (continuing and shard_is_complete(out / v1.SHARDS / v1.shard_name(ep.shard))))
    need = todo * per_frame
    where = next(p for p in (out, *out.absolute().parents) if p.exists())
    free = shutil.disk_usage(where).free
    if log:
        _log(f"projected size {_human(need)}: {todo} frames still to write x {per_frame} bytes per frame "
             f"(tokens {token_dtype}; at most, RGB targets compress); {_human(free)} free on {where}")
    margin = DISK_MARGIN_FRACTION * need + DISK_MARGIN_BYTES
    if free < need + margin and not force:
        raise DiskSpaceError(f"{where} has {_human(free)} free, the cache needs up to {_human(need)} plus a "
                             f"{_human(margin)} margin: free space, choose another --out (or --token-dtype int8), "
                             f"or pass --force to try anyway")


def _same_build(existing: dict | None, record: dict) -> bool:
    """Whether a folder's build record is this build's (a record from before the schema marker included)."""
    return existing is not None and {**existing, "schema": v1.BUILD_SCHEMA} == record


def _claim(out: Path, record: dict, overwrite: bool) -> None:
    """Start a build, continue the same one, or refuse a different one. `overwrite` replaces a cache with
    another configuration, removing only the cache's own entries (pipeline.cache_folder): a folder without
    this project's build record is not a cache and is never touched, and files of the user's inside a cache
    are left where they are."""
    if out.exists() and not out.is_dir():
        raise CacheConfigMismatch(f"--out {out} is a file, not a directory")
    if out.is_dir():
        refuse_links(out)
    existing = read_build_record(out)
    if existing is not None:
        if _same_build(existing, record):
            return
        if not overwrite:
            raise CacheConfigMismatch(f"{out} holds a cache built with another configuration "
                                      f"({describe_differences(existing, record)}); use another --out, or "
                                      f"--overwrite to replace it")
        remove_cache(out)
    elif out.exists() and any(out.iterdir()):
        raise CacheConfigMismatch(f"--out {out} is not empty and holds no WorldDiT cache ({v1.BUILD_CONFIG} "
                                  f"missing); refusing to write into it or delete it: choose an empty or new folder")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / v1.BUILD_CONFIG, record, indent=1, sort_keys=True, finite=True)


def _write_parquet(path: Path, columns: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    atomic_write(path, lambda tmp: pq.write_table(pa.table(columns), tmp))


def _finalize(cfg: CacheConfig, out: Path, tasks, episodes: list[EpisodePlan], text, record: dict) -> None:
    """Once every shard is complete: the tables, the text embeddings, the statistics, and the manifest last (the
    commit: a cache without one is unfinished)."""
    missing = [ep.shard for ep in episodes if not shard_is_complete(out / v1.SHARDS / v1.shard_name(ep.shard))]
    if missing:
        raise CacheError(f"shards {sorted(set(missing))} are not complete; run the same command again")
    e, w = _episode_table(tasks, episodes), _window_table(episodes)
    instructions = [t.instruction for t in tasks]
    _write_text_embeddings(out, text.encode(instructions).cpu().numpy().astype(np.float32))
    _write_parquet(out / v1.EPISODES, e)
    _write_parquet(out / v1.WINDOWS, w)
    _write_parquet(out / v1.TASKS, {"task_index": np.arange(len(tasks), dtype=np.int64), "instruction": instructions})

    counts = {"tasks": len(tasks), "episodes": len(episodes), "frames": int(e["length"].sum()),
              "windows": len(w["window_index"]), "shards": int(e["shard"].max()) + 1,
              "train_episodes": e["split"].count("train"), "val_episodes": e["split"].count("val"),
              "train_windows": w["split"].count("train"), "val_windows": w["split"].count("val")}
    arrays = {s.name: [list(s.shape), s.dtype, s.codec] for s in v2.frame_arrays(record["options"]["token_dtype"])}
    manifest = {"schema": v1.SCHEMA_NAME, "schema_version": v2.SCHEMA_VERSION, "suite": cfg.suite,
                "encoders": record["encoders"], "preprocessing": record["preprocessing"],
                "windows": record["windows"], "source": record["source"], "sources": record["sources"],
                "counts": counts, "stats": _statistics(out, episodes),
                "build": {**record["options"], "arrays": arrays}}
    atomic_write_json(out / v1.MANIFEST, manifest, indent=1, sort_keys=True, finite=True)
    cache = open_cache(out)  # the reader's own check, before we call it done
    _log(f"done: {out} ({counts['episodes']} episodes, {counts['frames']} frames, {counts['windows']} windows, "
         f"{len(cache.instructions)} tasks)")


def _episode_table(tasks, episodes: list[EpisodePlan]) -> dict:
    """episodes.parquet's columns (v1.EPISODE_COLUMNS): where each episode's frames are and where it came from."""
    return {
        "episode_index": np.array([ep.episode_index for ep in episodes], np.int64),
        "shard": np.array([ep.shard for ep in episodes], np.int64),
        "offset": np.array([ep.offset for ep in episodes], np.int64),
        "length": np.array([ep.length for ep in episodes], np.int64),
        "task_index": np.array([ep.task_index for ep in episodes], np.int64),
        "source_file": [ep.ref.file for ep in episodes],
        "demo_key": [ep.ref.key for ep in episodes],
        "split": [ep.split for ep in episodes],
        "task_name": [tasks[ep.task_index].name for ep in episodes],
        "origin": [json.dumps(ep.origin, sort_keys=True) for ep in episodes],
    }


def _window_table(episodes: list[EpisodePlan]) -> dict:
    """windows.parquet's columns: the full windows of the paper's C and H (training derives its own)."""
    starts = [(ep, window_starts(ep.length)) for ep in episodes]
    w_ep = np.concatenate([np.full(len(s), ep.episode_index, np.int64) for ep, s in starts])
    return {"window_index": np.arange(len(w_ep), dtype=np.int64), "episode_index": w_ep,
            "start": np.concatenate([s for _, s in starts]).astype(np.int64),
            "split": [ep.split for ep, s in starts for _ in s]}


def _write_text_embeddings(out: Path, embeds: np.ndarray) -> None:
    """text.zarr: one row per task, with its crc32c, written under a temporary name and renamed into place."""
    import zarr
    from zarr.codecs import Crc32cCodec

    final, tmp = out / v1.TEXT, temporary_name(out / v1.TEXT)
    if final.exists() and not is_own_text(final):
        raise UnsafePathError(f"{final}: not the text embeddings this build writes (a user's entry or a link at "
                              f"its name); refusing to replace it: move it away and run again")
    make_exclusive_dir(tmp)
    try:
        zarr.open_group(tmp, mode="w").create_array(v1.TEXT_ARRAY.name, data=embeds, chunks=embeds.shape,
                                                    compressors=[Crc32cCodec()])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)


def _statistics(out: Path, episodes: list[EpisodePlan]) -> dict:
    """Per-dimension mean/std/min/max of actions and states over the train split, read back from the shards."""
    import zarr

    train = [ep for ep in episodes if ep.split == "train"] or episodes  # a tiny cache may have no train split
    names = {"action": "action", "state_ee": "state/ee", "state_gripper": "state/gripper", "state_joint": "state/joint"}
    parts = {k: [] for k in names}
    for shard in sorted({ep.shard for ep in train}):
        path = out / v1.SHARDS / v1.shard_name(shard)
        try:
            g = zarr.open_group(path, mode="r")
            data = {k: g[name][...] for k, name in names.items()}
        except Exception as e:  # a crc32c mismatch or an unreadable chunk
            raise CacheError(f"{path}: damaged ({type(e).__name__}: {e}); the same command with --repair "
                             f"rebuilds the damaged shards") from e
        for ep in (ep for ep in train if ep.shard == shard):
            for k in names:
                parts[k].append(data[k][ep.offset:ep.offset + ep.length])
    stats = {}
    for k, p in parts.items():
        x = np.concatenate(p).astype(np.float64)
        stats[k] = {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(),
                    "max": x.max(0).tolist(), "count": len(x)}
    stats["split"] = "train" if any(ep.split == "train" for ep in episodes) else "all (no train episodes)"
    return stats
