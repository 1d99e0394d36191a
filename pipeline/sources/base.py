"""The interface every source implements and the types it hands out (docs/DATA_SOURCES.md).

A source is a whole input directory. It lists its tasks (LIBERO task name + instruction), its episodes, and hands
out each episode's arrays in the raw HDF5 layout (`DemoArrays`) together with the image convention its frames
are stored in, so that the cached tokens of one physical frame are the same whichever source it came from."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Protocol

import numpy as np

from common.errors import UserError


class SourceFormatError(UserError, ValueError):
    """A source that does not follow its format; the message names the file and the place in it."""


@dataclass
class DemoArrays:
    """The arrays of one demo that stage one caches, validated, in the raw HDF5 layout."""

    agentview_rgb: np.ndarray  # (T, H, W, 3) uint8, in the source's image convention
    eye_in_hand_rgb: np.ndarray  # (T, H, W, 3) uint8
    ee_states: np.ndarray  # (T, 6) eef position + axis-angle
    gripper_states: np.ndarray  # (T, 2) finger positions
    joint_states: np.ndarray  # (T, 7) arm joint positions; zeros where the source has none (its describe() says)
    actions: np.ndarray  # (T, 7)

    def __len__(self) -> int:
        return len(self.actions)

    def select(self, keep: np.ndarray) -> "DemoArrays":
        return DemoArrays(**{f.name: getattr(self, f.name)[keep] for f in fields(self)})


@dataclass(frozen=True)
class SourceTask:
    name: str  # LIBERO task name (as in `<name>_demo.hdf5`): how `worlddit eval` finds the task
    instruction: str  # the words the text encoder embeds
    instruction_from: str  # where the words came from: "problem_info", "file name" or "tasks table"


@dataclass(frozen=True)
class EpisodeRef:
    task_index: int  # into Source.tasks
    file: str  # episodes table `source_file`: the HDF5 file name, or the LeRobot dataset's directory name
    key: str  # episodes table `demo_key`: "demo_<i>", or "episode_<index:06d>"
    # What the train/val split hashes: it must not change when the data moves; None: "file/key" (an HDF5 file's
    # name is its task's, a LeRobot directory's name is wherever the user put it, so LeRobot sets its own).
    split_identity: str | None = None

    @property
    def identity(self) -> str:
        return self.split_identity or f"{self.file}/{self.key}"


class Source(Protocol):
    root: Path
    tasks: list[SourceTask]

    def describe(self) -> dict:
        """Format, version and conventions, for the manifest's `source`; a re-run must match it."""

    def files(self) -> list[Path]:
        """Every file the cache's bytes depend on (checksummed into the build record)."""

    def episodes(self) -> list[EpisodeRef]:
        """All episodes, grouped by task in task order."""

    def length(self, ep: EpisodeRef) -> int:
        """The episode's number of steps, from metadata only (declared shapes, episode records): for planning."""

    def actions(self, ep: EpisodeRef) -> np.ndarray:
        """(T, 7) float32 actions only: cheap, for planning that filters no-ops."""

    def load(self, ep: EpisodeRef) -> DemoArrays:
        """Every cached array of one episode, validated."""

    def image_convention(self, ep: EpisodeRef) -> str:
        """'opengl' (upside down, as robosuite renders) or 'opencv' (upright) for this episode's frames."""

    def origin(self, ep: EpisodeRef) -> dict:
        """Where the episode came from (file + demo key, or dataset + episode index + files), JSON-ready."""
