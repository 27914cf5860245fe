"""The CIFAR-10 reference game (paper section 6), vectorised over episodes.

Two timesteps. At t = 0 the speaker sees the target image's 10-D features and emits a
message; the listener has seen only the two candidates. At t = 1 the listener sees the
target and a distractor of another class, in random order, plus the speaker's message
corrupted by Gaussian noise of std sigma, and picks one. The shared reward is
``R[target class, chosen class]``: 1 if correct, 0.75 for a wrong image of the same
group (6 animals, 4 vehicles), 0 across groups.

Observations:
    speaker  (batch, 10)              the target's features, at both timesteps
    listener (batch, 2 * 10 + c + 1)  candidate 0, candidate 1, noisy message, phase
                                      (message zeros and phase 0 at t = 0; phase 1 at t = 1)
Actions:
    speaker  (batch, c)               the message
    listener (batch, 2)               one-hot choice of candidate 0 or 1 (read at t = 1)

Held-out classes (one animal + one vehicle) never appear in episodes of a game built
with that holdout: neither as targets nor as distractors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from agents import data
from agents.envs.base import AgentSpec

FEATURE_DIM = 10
SAME_GROUP_REWARD = 0.75
RewardKind = Literal["paper", "identity"]


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference-game settings; defaults are the paper's zero-shot experiment."""

    comm_dim: int = 3
    """Channel dimension c (3 for cont/proto, 10 for one-hot, 2 for the human study)."""
    sigma: float = 0.05
    """Std of the Gaussian noise added to messages in training (0.2 for the human study)."""
    holdout: tuple[str, str] | None = None
    """(animal, vehicle) class names never sampled; None trains on all ten classes."""
    reward: RewardKind = "paper"
    """"paper": 1 / 0.75 same group / 0; "identity": 1 correct, else 0 (the ablation)."""

    def __post_init__(self) -> None:
        if not isinstance(self.comm_dim, int) or self.comm_dim < 1:
            raise ValueError(f"comm_dim must be an integer >= 1, got {self.comm_dim!r}")
        if not self.sigma >= 0:
            raise ValueError(f"sigma must be >= 0, got {self.sigma!r}")
        if self.reward not in ("paper", "identity"):
            raise ValueError(f"reward must be 'paper' or 'identity', got {self.reward!r}")
        check_holdout(self.holdout)

    @property
    def holdout_indices(self) -> tuple[int, ...]:
        """Class indices of the held-out pair (empty when None)."""
        return tuple(data.CLASSES.index(c) for c in self.holdout) if self.holdout else ()

    @property
    def train_classes(self) -> tuple[int, ...]:
        """Class indices that training episodes draw from."""
        return tuple(i for i in range(len(data.CLASSES)) if i not in self.holdout_indices)


def check_holdout(holdout: Sequence[str] | None) -> tuple[str, str] | None:
    """Validate a held-out pair: exactly one animal then one vehicle, by CIFAR-10 name.

    Raises:
        ValueError: naming what was wrong, e.g. two animals.
    """
    if holdout is None:
        return None
    pair = tuple(holdout)
    if len(pair) != 2:
        raise ValueError(f"a holdout is (animal, vehicle), got {pair!r}")
    animal, vehicle = pair
    for name in pair:
        if name not in data.CLASSES:
            raise ValueError(f"unknown class {name!r}; expected one of {', '.join(data.CLASSES)}")
    if animal not in data.ANIMALS or vehicle not in data.VEHICLES:
        raise ValueError(
            f"a holdout must be one animal ({', '.join(_in_order(data.ANIMALS))}) then one "
            f"vehicle ({', '.join(_in_order(data.VEHICLES))}), got {animal!r} and {vehicle!r}"
        )
    return (animal, vehicle)


def _in_order(names: frozenset[str]) -> list[str]:
    """Class names in CIFAR-10 order."""
    return [c for c in data.CLASSES if c in names]


def all_holdouts() -> list[tuple[str, str]]:
    """The 24 (animal, vehicle) pairs, animals then vehicles in CIFAR-10 order."""
    # data.ANIMALS / VEHICLES are frozensets, whose order follows PYTHONHASHSEED.
    return [(a, v) for a in _in_order(data.ANIMALS) for v in _in_order(data.VEHICLES)]


def reward_matrix(kind: RewardKind = "paper") -> torch.Tensor:
    """R (10, 10): R[i, j] is the reward when the target is class i and the pick class j."""
    n = len(data.CLASSES)
    if kind == "identity":
        return torch.eye(n)
    vehicle = torch.tensor([data.is_vehicle(i) for i in range(n)])
    same_group = vehicle[:, None] == vehicle[None, :]
    matrix = torch.where(same_group, SAME_GROUP_REWARD, 0.0)
    matrix.fill_diagonal_(1.0)
    return matrix


def listener_observation(
    candidates: torch.Tensor, messages: torch.Tensor, phase: float = 1.0
) -> torch.Tensor:
    """(n, 2, 10) candidates, (n, c) messages -> (n, 2 * 10 + c + 1) listener observation."""
    if candidates.dim() != 3 or candidates.shape[1:] != (2, FEATURE_DIM):
        raise ValueError(f"candidates must be (n, 2, {FEATURE_DIM}), got {tuple(candidates.shape)}")
    if messages.dim() != 2 or messages.shape[0] != candidates.shape[0]:
        raise ValueError(
            f"messages must be (n, c) with n = {candidates.shape[0]}, got {tuple(messages.shape)}"
        )
    flag = torch.full((candidates.shape[0], 1), phase)
    return torch.cat([candidates.flatten(1), messages, flag], dim=-1)


class ClassSampler:
    """Uniform sampling of classes and of images within a class, from a set of classes."""

    def __init__(self, labels: torch.Tensor, classes: Sequence[int]) -> None:
        if len(classes) < 2:
            raise ValueError(f"a reference game needs at least two classes, got {list(classes)}")
        self.classes = torch.tensor(list(classes))
        members = [torch.nonzero(labels == c).flatten() for c in classes]
        empty = [data.CLASSES[c] for c, m in zip(classes, members) if len(m) == 0]
        if empty:
            raise ValueError(f"no images of class {', '.join(empty)} in the given features")
        self.counts = torch.tensor([len(m) for m in members])
        self.members = torch.zeros(len(classes), int(self.counts.max()), dtype=torch.long)
        for row, m in enumerate(members):
            self.members[row, : len(m)] = m

    def pairs(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(n,) target and (n,) distractor image indices, of two different classes."""
        k = len(self.classes)
        target_row = torch.randint(k, (n,), generator=generator)
        offset = torch.randint(1, k, (n,), generator=generator)
        distractor_row = (target_row + offset) % k
        return self.image(target_row, generator), self.image(distractor_row, generator)

    def image(self, rows: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """A uniform image index of each row's class."""
        pick = (torch.rand(rows.shape, generator=generator) * self.counts[rows]).long()
        return self.members[rows, pick]


class ReferenceGame:
    """The two-timestep reference game over given 10-D features (see module docstring).

    Args:
        features: (n, 10) image features.
        labels: (n,) class indices.
        cfg: game settings; its holdout is excluded unless ``classes`` overrides it.
        classes: class indices to draw episodes from (default: ``cfg.train_classes``).
        feature_scale: features are divided by this before agents see them (default: the
            std of all given features). One scalar keeps the PCA geometry; it brings the
            features to the scale of the messages, which speeds learning a lot.
    """

    horizon = 2

    def __init__(
        self,
        features: np.ndarray | torch.Tensor,
        labels: np.ndarray | torch.Tensor,
        cfg: ReferenceConfig,
        classes: Sequence[int] | None = None,
        feature_scale: float | None = None,
    ) -> None:
        self.features = torch.as_tensor(np.asarray(features), dtype=torch.float32)
        self.labels = torch.as_tensor(np.asarray(labels), dtype=torch.long)
        if self.features.dim() != 2 or self.features.shape[1] != FEATURE_DIM:
            raise ValueError(
                f"features must be (n, {FEATURE_DIM}), got {tuple(self.features.shape)}"
            )
        if self.labels.shape != (self.features.shape[0],):
            raise ValueError(
                f"labels must be ({self.features.shape[0]},), got {tuple(self.labels.shape)}"
            )
        self.feature_scale = float(feature_scale or self.features.std())
        if not self.feature_scale > 0:
            raise ValueError(f"feature_scale must be > 0, got {self.feature_scale}")
        self.features = self.features / self.feature_scale
        self.cfg = cfg
        self.classes = tuple(cfg.train_classes if classes is None else classes)
        self.sampler = ClassSampler(self.labels, self.classes)
        self.rewards = reward_matrix(cfg.reward)
        c = cfg.comm_dim
        self.agents: tuple[AgentSpec, ...] = (
            AgentSpec("speaker", FEATURE_DIM, c, 0, "none"),
            AgentSpec("listener", 2 * FEATURE_DIM + c + 1, 0, 2, "discrete"),
        )
        self._generator: torch.Generator | None = None
        self._t = 0

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        """Draw ``batch`` (target, distractor) pairs and shuffle each pair's order."""
        self._generator = generator
        self._t = 0
        self.target, self.distractor = self.sampler.pairs(batch, generator)  # (batch,) each
        self.target_slot = torch.randint(2, (batch,), generator=generator)  # (batch,) 0 or 1
        first = torch.where(self.target_slot == 0, self.target, self.distractor)
        second = torch.where(self.target_slot == 0, self.distractor, self.target)
        self.slots = torch.stack([first, second], dim=1)  # (batch, 2) image indices
        self.candidates = self.features[self.slots]  # (batch, 2, 10)
        silent = torch.zeros(batch, self.cfg.comm_dim)
        return [self.features[self.target], listener_observation(self.candidates, silent, 0.0)]

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        """t = 0: deliver the noisy message; t = 1: score the listener's choice."""
        if self._generator is None:
            raise RuntimeError("call reset() before step()")
        speaker_obs = self.features[self.target]
        batch = self.target.shape[0]
        if self._t == 0:
            message = actions[0][:, : self.cfg.comm_dim]  # (batch, c)
            noise = torch.randn(message.shape, generator=self._generator) * self.cfg.sigma
            self.noisy_message = message + noise
            self._t = 1
            listener_obs = listener_observation(self.candidates, self.noisy_message)
            return [speaker_obs, listener_obs], torch.zeros(batch), False
        choice = actions[1][:, -2:].argmax(dim=-1)  # (batch,) slot 0 or 1
        picked = self.slots[torch.arange(batch), choice]
        reward = self.rewards[self.labels[self.target], self.labels[picked]]  # (batch,)
        self._t = 2
        listener_obs = listener_observation(self.candidates, self.noisy_message)
        return [speaker_obs, listener_obs], reward, True
