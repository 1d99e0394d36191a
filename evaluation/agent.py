"""The policy side of the closed loop, for a batch of environments running different episodes.

Per slot (environment): every observed frame is preprocessed and encoded once (all slots' frames in one
encoder call) into a rolling C-step history; every EXECUTED_ACTIONS steps the slots due for a new chunk are
stacked into one policy call; each step's action is the temporal ensemble of the chunks covering it.
"""

from __future__ import annotations

from collections import deque
from typing import Optional

import numpy as np
import torch

from common.errors import ConfigError
from evaluation.ensemble import TemporalEnsembler, binarize_gripper
from evaluation.workers import Observation
from model.batch import CAMERAS, PRIMARY_TOKENS, STATE_EE, STATE_GRIPPER, STATES, TEXT_EMBEDS, WRIST_TOKENS
from pipeline.preprocess import preprocess_frames
from simulator.protocol import ENSEMBLE_K, EXECUTED_ACTIONS, IMAGE_CONVENTION

VIEWS = ("primary", "wrist")
_HISTORY_KEYS = (*CAMERAS, *STATES)  # the per-step inputs kept for the last C steps


class _Episode:
    def __init__(self, text_embeds: torch.Tensor, context_steps: int, ensemble_k: float, seed: int):
        self.text_embeds = text_embeds
        # Its own sampler noise, drawn on the CPU: the episode samples the same chunks whatever it is batched
        # with, and on any device.
        self.generator = torch.Generator().manual_seed(seed)
        self.history = {key: deque(maxlen=context_steps) for key in _HISTORY_KEYS}
        self.ensembler = TemporalEnsembler(ensemble_k)
        self.step = 0

    def push(self, entry: dict[str, torch.Tensor]) -> None:
        for key, value in entry.items():
            history = self.history[key]
            # At the first step there are no earlier frames: pad the history by repeating the first one.
            # (Start-padded training windows, training.data.Geometry.pad_start, hold these same contexts.)
            for _ in range(history.maxlen if not history else 1):
                history.append(value)


class Agent:
    """`start(slot, instruction)`, then per step `observe({slot: obs})` and `act([slot, ...])`; `predict(slots)`
    is the raw chunks of the slots' current contexts, without a step (for callers that ensemble themselves).

    `image_convention` is how the observed frames are oriented: 'opengl' (upside down, as this project's
    simulator renders them) or 'opencv' (upright, as LeRobot's LIBERO environment hands them over); the frames
    are turned upright once, in the shared preprocessing, so either source gives the policy the same images.
    """

    def __init__(self, policy, image_encoder, text_encoder, device: torch.device, ensemble_k: float = ENSEMBLE_K,
                 seed: int = 0, image_convention: str = IMAGE_CONVENTION):
        if policy.config.horizon < EXECUTED_ACTIONS:
            raise ConfigError(f"policy horizon {policy.config.horizon} < {EXECUTED_ACTIONS} executed actions")
        self.policy, self.image_encoder, self.text_encoder = policy, image_encoder, text_encoder
        self.device, self.ensemble_k, self.image_convention = torch.device(device), ensemble_k, image_convention
        self.generator = torch.Generator().manual_seed(seed)  # episodes started without a seed draw theirs here
        self._text: dict[str, torch.Tensor] = {}
        self._episodes: dict[int, _Episode] = {}

    def start(self, slot: int, instruction: str, seed: Optional[int] = None) -> None:
        """A new episode in `slot`; `seed` seeds its sampler noise (the evaluator passes `Episode.seed`)."""
        if instruction not in self._text:
            self._text[instruction] = self.text_encoder.encode([instruction])[0].to(self.device)
        if seed is None:
            seed = int(torch.randint(2**62, (), generator=self.generator))
        self._episodes[slot] = _Episode(self._text[instruction], self.policy.config.context_steps, self.ensemble_k,
                                        seed)

    @torch.inference_mode()
    def observe(self, observations: dict[int, Observation]) -> None:
        """Encode the new frames of these slots (one batched encoder call) and push them into their histories."""
        if not observations:
            return
        frames = np.stack([obs[view] for obs in observations.values() for view in VIEWS])
        tokens = self.image_encoder.encode(preprocess_frames(frames, self.image_convention)).to(self.device)
        tokens = tokens.view(len(observations), len(VIEWS), *tokens.shape[1:])
        for (slot, obs), slot_tokens in zip(observations.items(), tokens):
            self._episodes[slot].push({
                PRIMARY_TOKENS: slot_tokens[0], WRIST_TOKENS: slot_tokens[1],
                STATE_EE: torch.as_tensor(obs["ee"], dtype=torch.float32, device=self.device),
                STATE_GRIPPER: torch.as_tensor(obs["gripper"], dtype=torch.float32, device=self.device),
            })

    @torch.inference_mode()
    def act(self, slots: list[int]) -> dict[int, tuple[np.ndarray, Optional[np.ndarray]]]:
        """{slot: (action (7,) to execute now, chunk (H, 7) predicted at this step or None)}; advances a step."""
        due = [s for s in slots if self._episodes[s].step % EXECUTED_ACTIONS == 0]
        chunks = dict(zip(due, self.predict(due))) if due else {}
        actions = {}
        for slot in slots:
            episode = self._episodes[slot]
            if slot in chunks:
                episode.ensembler.add(episode.step, chunks[slot])
            actions[slot] = (binarize_gripper(episode.ensembler.action(episode.step)), chunks.get(slot))
            episode.step += 1
        return actions

    @torch.inference_mode()
    def predict(self, slots: list[int]) -> np.ndarray:
        """(len(slots), H, 7) raw action chunks, float32, from each slot's last C observations."""
        episodes = [self._episodes[s] for s in slots]
        obs = {key: torch.stack([torch.stack(list(e.history[key])) for e in episodes]) for key in _HISTORY_KEYS}
        obs[TEXT_EMBEDS] = torch.stack([e.text_embeds for e in episodes])
        shape = (self.policy.config.horizon, self.policy.config.action_dim)
        noise = torch.stack([torch.randn(shape, generator=e.generator) for e in episodes])
        chunks = self.policy.predict_action_chunk(obs, noise=noise)  # the checkpoint's flow steps
        return chunks.float().cpu().numpy()
