"""Where stage one's demonstrations come from: one small interface over every supported source, so planning
and shard writing never know which format they read (docs/DATA_SOURCES.md).

A source is a whole input directory: one suite's LIBERO HDF5 task files (`libero_hdf5`, the original files or
openvla's regenerated "no_noops" ones) or one LeRobot dataset (`lerobot`, v2.x or v3.0). The interface and its
types are in `base`, the validation every source's arrays pass in `checks`, the confinement of the paths a
dataset names in `paths`; this module picks the reader."""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError
from pipeline.sources.base import DemoArrays, EpisodeRef, Source, SourceFormatError, SourceTask
from pipeline.sources.lerobot import LeRobotSource
from pipeline.sources.libero_hdf5 import LiberoSuite

__all__ = ["DemoArrays", "EpisodeRef", "Source", "SourceFormatError", "SourceTask", "SOURCE_KINDS", "detect_kind",
           "open_source", "source_of"]

SOURCE_KINDS = ("auto", "libero-hdf5", "lerobot")


def detect_kind(root: Path) -> str:
    """'lerobot' for a directory with meta/info.json, 'libero-hdf5' for one with *_demo.hdf5 files."""
    root = Path(root)
    if (root / "meta" / "info.json").is_file():
        return "lerobot"
    if any(root.glob("*_demo.hdf5")):
        return "libero-hdf5"
    raise FileNotFoundError(f"{root}: neither LIBERO HDF5 task files (*_demo.hdf5) nor a LeRobot dataset "
                            f"(meta/info.json); pass the directory that holds one of them")


def open_source(root: Path, kind: str = "auto", suite: str | None = None,
                camera_keys: tuple[str, str] | None = None) -> Source:
    """The source in `root`, of `kind` (one of SOURCE_KINDS). `suite` keeps a multi-suite LeRobot dataset's
    episodes of that LIBERO suite; `camera_keys` (primary, wrist) overrides LeRobot camera detection."""
    if kind not in SOURCE_KINDS:
        raise ConfigError(f"--source {kind!r}: expected one of {', '.join(SOURCE_KINDS)}")
    kind = detect_kind(root) if kind == "auto" else kind
    if kind == "lerobot":
        return LeRobotSource(root, suite=suite, camera_keys=camera_keys)
    if camera_keys is not None:
        raise ConfigError("--camera-keys applies to LeRobot datasets only; LIBERO HDF5 files name their cameras")
    return LiberoSuite(root)


def source_of(cfg) -> Source:
    """The source a cache configuration (pipeline.build.CacheConfig) names."""
    return open_source(cfg.raw_dir, cfg.source, cfg.suite, cfg.camera_keys)
