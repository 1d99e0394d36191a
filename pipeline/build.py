"""`worlddit cache`: plan, write missing shards (in parallel processes or torchrun ranks), then write the
tables, text embeddings, statistics and manifest last. Re-running the same command completes a build."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cache_schemas import v1
from cache_schemas.reader import open_cache
from pipeline import encoders as enc
from pipeline.plan import EpisodePlan, plan_cache
from pipeline.preprocess import preprocessing_constants
from pipeline.shard_writer import shard_is_complete, write_shard
from pipeline.windows import window_constants, window_starts


@dataclass
class CacheConfig:
    raw_dir: Path
    suite: str
    out: Path
    image_encoder: str = enc.IMAGE_ENCODER_DEFAULT
    image_weights: Path | None = None
    text_encoder: str = enc.TEXT_ENCODER_DEFAULT
    random_weights: bool = False
    device: str = "auto"
    dtype: str = "auto"
    batch_size: int = 64
    episodes_per_shard: int = 50
    max_episodes: int | None = None
    val_fraction: float = 0.02
    workers: int = 1
    overwrite: bool = False
    drop_noops: bool = False


class CacheConfigMismatch(RuntimeError):
    pass


def _sha256_file(path: Path) -> str:
    with open(path, "rb") as f:
        return "sha256:" + hashlib.file_digest(f, "sha256").hexdigest()


def _log(msg: str) -> None:
    print(f"[cache] {msg}", flush=True)


def _build_record(cfg: CacheConfig, tasks, image_identity: dict, text_identity: dict, dtype: str) -> dict:
    """Everything the cache's bytes depend on; a re-run must match it to continue a build."""
    return {
        "suite": cfg.suite,
        "encoders": {"image": image_identity, "text": text_identity, "compute_dtype": dtype},
        "preprocessing": preprocessing_constants(),
        "windows": window_constants(),
        "sources": [{"file": t.path.name, "checksum": _sha256_file(t.path), "task_index": i,
                     "task_name": t.task_name, "num_demos": len(t.demo_keys)} for i, t in enumerate(tasks)],
        "options": {"episodes_per_shard": cfg.episodes_per_shard, "max_episodes": cfg.max_episodes,
                    "val_fraction": cfg.val_fraction, "drop_noops": cfg.drop_noops},
    }


def _dist() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _barrier() -> None:
    import torch.distributed as dist

    if _dist()[1] > 1:
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        dist.barrier()


def build_cache(cfg: CacheConfig) -> Path:
    rank, world = _dist()
    out = Path(cfg.out)
    tasks, episodes = plan_cache(cfg.raw_dir, cfg.episodes_per_shard, cfg.max_episodes, cfg.drop_noops,
                                 cfg.val_fraction)
    device = enc.resolve_device(cfg.device)
    dtype = enc.resolve_dtype(cfg.dtype, device)
    image = enc.load_image_encoder(cfg.image_encoder, cfg.image_weights, cfg.random_weights, device, dtype)
    text = enc.load_text_encoder(cfg.text_encoder, cfg.random_weights, device)
    record = _build_record(cfg, tasks, image.identity, text.identity, str(dtype).removeprefix("torch."))
    if rank == 0:
        _claim(out, record, cfg.overwrite)
    _barrier()
    _claim(out, record, overwrite=False)  # every rank checks what rank 0 wrote

    shards: dict[int, list[EpisodePlan]] = {}
    for ep in episodes:
        shards.setdefault(ep.shard, []).append(ep)
    todo = [s for s in sorted(shards) if not shard_is_complete(out / v1.SHARDS / v1.shard_name(s))]
    if rank == 0:
        _log(f"{cfg.suite}: {len(tasks)} tasks, {len(episodes)} episodes, {sum(e.length for e in episodes)} "
             f"frames in {len(shards)} shards ({len(shards) - len(todo)} already complete)")
        _log(f"image encoder {image.identity['name']} ({image.identity['source']}), text encoder "
             f"{text.identity['name']} ({text.identity['source']}), {device} {record['encoders']['compute_dtype']}")
        if "random" in (image.identity["source"], text.identity["source"]):
            _log("RANDOM encoder weights, as asked: for tests and smoke runs only, recorded in the manifest")
    mine = todo[rank::world]
    (out / v1.SHARDS).mkdir(parents=True, exist_ok=True)
    from pipeline.shard_runner import run_shards

    run_shards(cfg, out, {s: shards[s] for s in mine}, image, record, show_progress=rank == 0)
    _barrier()
    if rank == 0:
        _finalize(cfg, out, tasks, episodes, text, record)
    return out


def _claim(out: Path, record: dict, overwrite: bool) -> None:
    """Start a build, continue the same one, or refuse a different one (unless overwrite)."""
    path = out / v1.BUILD_CONFIG
    if path.is_file():
        existing = json.loads(path.read_text())
        if existing == record:
            return
        if not overwrite:
            diff = sorted(k for k in set(record) | set(existing) if record.get(k) != existing.get(k))
            raise CacheConfigMismatch(f"{out} holds a cache built with another configuration (differs in: "
                                      f"{', '.join(diff)}); use another --out, or --overwrite to replace it")
    if out.exists() and any(out.iterdir()):
        if not path.is_file() and not overwrite:
            raise CacheConfigMismatch(f"{out} exists and is not a WorldDiT cache; refusing to write into it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(record, indent=1, sort_keys=True))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_parquet(path: Path, columns: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(pa.table(columns), tmp)
    os.replace(tmp, path)


def _finalize(cfg: CacheConfig, out: Path, tasks, episodes: list[EpisodePlan], text, record: dict) -> None:
    import zarr

    missing = [ep.shard for ep in episodes if not shard_is_complete(out / v1.SHARDS / v1.shard_name(ep.shard))]
    if missing:
        raise RuntimeError(f"shards {sorted(set(missing))} are not complete; run the same command again")
    e = {
        "episode_index": np.array([ep.episode_index for ep in episodes], np.int64),
        "shard": np.array([ep.shard for ep in episodes], np.int64),
        "offset": np.array([ep.offset for ep in episodes], np.int64),
        "length": np.array([ep.length for ep in episodes], np.int64),
        "task_index": np.array([ep.task_index for ep in episodes], np.int64),
        "source_file": [ep.source.name for ep in episodes],
        "demo_key": [ep.demo_key for ep in episodes],
        "split": [ep.split for ep in episodes],
    }
    starts = [(ep, window_starts(ep.length)) for ep in episodes]
    w_ep = np.concatenate([np.full(len(s), ep.episode_index, np.int64) for ep, s in starts])
    w = {"window_index": np.arange(len(w_ep), dtype=np.int64), "episode_index": w_ep,
         "start": np.concatenate([s for _, s in starts]).astype(np.int64),
         "split": [ep.split for ep, s in starts for _ in s]}
    instructions = [t.instruction for t in tasks]
    embeds = text.encode(instructions).cpu().numpy().astype(np.float32)
    text_tmp = out / f".{v1.TEXT}.tmp-{os.getpid()}"
    g = zarr.open_group(text_tmp, mode="w")
    from zarr.codecs import Crc32cCodec

    g.create_array(v1.TEXT_ARRAY.name, data=embeds, chunks=embeds.shape, compressors=[Crc32cCodec()])
    if (out / v1.TEXT).exists():
        shutil.rmtree(out / v1.TEXT)
    os.rename(text_tmp, out / v1.TEXT)
    _write_parquet(out / v1.EPISODES, e)
    _write_parquet(out / v1.WINDOWS, w)
    _write_parquet(out / v1.TASKS, {"task_index": np.arange(len(tasks), dtype=np.int64), "instruction": instructions})

    stats = _statistics(out, episodes)
    counts = {"tasks": len(tasks), "episodes": len(episodes), "frames": int(e["length"].sum()),
              "windows": len(w_ep), "shards": int(e["shard"].max()) + 1,
              "train_episodes": e["split"].count("train"), "val_episodes": e["split"].count("val"),
              "train_windows": w["split"].count("train"), "val_windows": w["split"].count("val")}
    manifest = {"schema": v1.SCHEMA_NAME, "schema_version": v1.SCHEMA_VERSION, "suite": cfg.suite,
                "encoders": record["encoders"], "preprocessing": record["preprocessing"],
                "windows": record["windows"], "sources": record["sources"], "counts": counts, "stats": stats,
                "build": {**record["options"], "arrays": {s.name: [list(s.shape), s.dtype] for s in v1.FRAME_ARRAYS}}}
    _atomic_write(out / v1.MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))  # last: the commit
    cache = open_cache(out)  # the reader's own check, before we call it done
    _log(f"done: {out} ({counts['episodes']} episodes, {counts['frames']} frames, {counts['windows']} windows, "
         f"{len(cache.instructions)} tasks)")


def _statistics(out: Path, episodes: list[EpisodePlan]) -> dict:
    """Per-dimension mean/std/min/max of actions and states over the train split, read back from the shards."""
    import zarr

    train = [ep for ep in episodes if ep.split == "train"] or episodes  # a tiny cache may have no train split
    names = {"action": "action", "state_ee": "state/ee", "state_gripper": "state/gripper", "state_joint": "state/joint"}
    parts = {k: [] for k in names}
    for shard in sorted({ep.shard for ep in train}):
        g = zarr.open_group(out / v1.SHARDS / v1.shard_name(shard), mode="r")
        data = {k: g[name][...] for k, name in names.items()}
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
