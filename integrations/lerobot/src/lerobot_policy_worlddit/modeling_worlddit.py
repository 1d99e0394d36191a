"""WorldDiTPolicy under LeRobot: this project's evaluation agent behind LeRobot's policy interface.

`select_action` is `worlddit eval`'s closed loop for a batch of environments (slot i = environment i): each
observation is encoded once into a rolling context window, a 7-step chunk is predicted every 3 steps, and each
executed action is the temporal ensemble of the chunks covering it, gripper binarized. The mapping from LeRobot's
batch is explicit: the two camera keys (float (B, 3, H, W) in [0, 1], back to the uint8 frames they were made
from), their orientation (`image_convention`, handed to the agent), and the state's columns (STATE_SLICES).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy

from evaluation.agent import Agent
from evaluation.export_lerobot import POLICY_TYPE, STATE_SLICES, load_folder_encoders
from lerobot_policy_worlddit.configuration_worlddit import TRAIN_WITH, WorldDiTConfig
from model.config import WorldDiTConfig as NetworkConfig
from model.policy import WorldDiTPolicy as NativePolicy

TASK = "task"  # LeRobot's batch key of the task text, one string per environment
logger = logging.getLogger(__name__)


class WorldDiTPolicy(PreTrainedPolicy):
    config_class = WorldDiTConfig
    name = POLICY_TYPE

    def __init__(self, config: WorldDiTConfig, **kwargs):
        """The network from `config`; the frozen encoders come from the exported folder (`from_pretrained`).
        LeRobot's dataset statistics (`dataset_stats`, ...) are not used: the weights hold the policy's own."""
        super().__init__(config)
        config.validate_features()
        self.model = NativePolicy(NetworkConfig.from_dict(config.network), config.stats)
        self._agent: Agent | None = None
        self._started = False  # the batch's episodes have begun (reset() ends them)
        self._untrained: set[str] = set()
        self._rollouts: dict[str, int] = {}  # batches started per task: LeRobot's env i takes init i + rollout * B

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, revision=None, **kwargs) -> "WorldDiTPolicy":
        """An exported folder (or a hub repository holding one): weights loaded strictly, encoders verified."""
        folder = _local_folder(pretrained_name_or_path, revision, kwargs)
        kwargs["strict"] = True
        policy = super().from_pretrained(folder, config=config, revision=revision, **kwargs)
        policy.attach_encoders(folder)
        return policy

    def attach_encoders(self, folder: Path) -> None:
        """Load the folder's encoders (checked against the config's checksums) and build the agent."""
        device = torch.device(self.config.device)
        image, text = load_folder_encoders(folder, self.config.encoders, device)
        self._agent = Agent(self.model, image, text, device, ensemble_k=self.config.ensemble_k,
                            seed=self.config.seed, image_convention=self.config.image_convention)
        self.reset()

    def get_optim_params(self) -> dict:
        raise NotImplementedError(TRAIN_WITH)

    def forward(self, batch: dict[str, torch.Tensor]):
        raise NotImplementedError(TRAIN_WITH)

    def reset(self) -> None:
        """The environments were reset: the next call starts a new episode in every slot."""
        self._started = False

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        """(B, 7) actions to execute now, float64 as `worlddit eval` executes them."""
        observations = self._observe(batch)
        acted = self._agent.act(list(observations))
        return torch.from_numpy(np.stack([acted[slot][0] for slot in observations]))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        """(B, H, 7) raw chunks predicted from the context window with this observation appended (it enters
        the window as a select_action would add it; no action is executed, nothing is ensembled)."""
        observations = self._observe(batch)
        return torch.from_numpy(self._agent.predict(list(observations)))

    def _observe(self, batch: dict) -> dict[int, dict[str, np.ndarray]]:
        if self._agent is None:
            raise RuntimeError("this WorldDiT policy has no encoders: load an exported folder with "
                               "WorldDiTPolicy.from_pretrained(DIR) (lerobot-eval --policy.path=DIR)")
        observations = lerobot_to_observations(batch, self.config)
        if not self._started:
            tasks = _tasks(batch, len(observations))
            for slot, task in enumerate(tasks):
                self._agent.start(slot, self._instruction(task), self._episode_seed(task, slot, len(tasks)))
            for task in set(tasks):
                self._rollouts[task] = self._rollouts.get(task, 0) + 1
            self._started = True
        self._agent.observe(observations)
        return observations

    def _episode_seed(self, task: str, slot: int, batch_size: int) -> int | None:
        """`worlddit eval`'s seed of this episode (config.suite set): the task by its words in the suite, the init
        state as LeRobot's LIBERO env assigns it (environment `slot` of B takes init states slot, slot + B, ...)."""
        if self.config.suite is None:
            return None
        from evaluation.results import Episode
        from simulator import list_tasks

        matches = [t for t in list_tasks(self.config.suite) if t.language == task]
        if len(matches) != 1:
            raise ValueError(f"{len(matches)} tasks of {self.config.suite} are worded {task!r}: --policy.suite must "
                             f"be the suite lerobot-eval runs (--env.task)")
        init = self._rollouts.get(task, 0) * batch_size + slot
        return Episode(self.config.suite, matches[0].index, matches[0].name, task, init).seed(self.config.seed)

    def _instruction(self, task: str) -> str:
        """The instruction the task's training data gave it, as `worlddit eval` instructs (by task name there)."""
        if task in self.config.instructions:
            return self.config.instructions[task]
        if task not in self._untrained:
            self._untrained.add(task)
            logger.warning("no training instruction recorded for task %r: instructed with it as given", task)
        return task


def lerobot_to_observations(batch: dict, config: WorldDiTConfig) -> dict[int, dict[str, np.ndarray]]:
    """LeRobot's batch -> {slot: the agent's observation}: uint8 (H, W, 3) frames (the exact bytes LeRobot's
    x / 255 came from) and the state split into "ee" (6) and "gripper" (2)."""
    frames = {view: _uint8_frames(batch[key]) for view, key in
              (("primary", config.primary_image_key), ("wrist", config.wrist_image_key))}
    state = batch[config.state_key].detach().to("cpu", torch.float64).numpy()
    return {slot: {"primary": frames["primary"][slot], "wrist": frames["wrist"][slot],
                   **{part: state[slot, a:b] for part, (a, b) in STATE_SLICES.items()}}
            for slot in range(len(state))}


def _uint8_frames(images: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) float in [0, 1] -> (B, H, W, 3) uint8."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected (B, 3, H, W) images, got {tuple(images.shape)}")
    pixels = (images.detach().to("cpu", torch.float32) * 255).round_().clamp_(0, 255).to(torch.uint8)
    return pixels.permute(0, 2, 3, 1).contiguous().numpy()


def _tasks(batch: dict, size: int) -> list[str]:
    tasks = batch.get(TASK)
    if tasks is None:
        raise ValueError(f"the batch has no {TASK!r}: a WorldDiT policy is instructed with the task's text")
    tasks = [tasks] * size if isinstance(tasks, str) else list(tasks)
    if len(tasks) != size:
        raise ValueError(f"{len(tasks)} task texts for a batch of {size}")
    return tasks


def _local_folder(name_or_path, revision, kwargs) -> Path:
    """A local folder as is; a hub repository downloaded whole (the encoders are files beside the weights)."""
    if Path(name_or_path).is_dir():
        return Path(name_or_path)
    from huggingface_hub import snapshot_download

    hub = {k: kwargs[k] for k in ("cache_dir", "force_download", "token", "local_files_only", "proxies")
           if k in kwargs}
    return Path(snapshot_download(repo_id=str(name_or_path), revision=revision, **hub))
