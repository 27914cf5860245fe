"""The listener's supervised loss on grounding pairs (agents.listening)."""

from __future__ import annotations

import numpy as np
import torch
from synthetic_features import clustered

from agents import data, grounding, listening
from agents import team as teams
from agents.envs.reference import ReferenceGame
from agents.language import HAND_TABLE, LABELS
from agents.nets import Actor

HAND = np.array([HAND_TABLE[label] for label in LABELS], dtype=np.float32)  # (10, 3)


def test_the_hook_trains_only_the_listener_on_training_class_targets() -> None:
    features, labels = clustered(2000)
    cfg = teams.TeamConfig(method="proto-hand", holdout=("cat", "truck"))
    game = ReferenceGame(features, labels, cfg.game)
    generator = torch.Generator().manual_seed(0)
    speaker, _, messages = teams.build_speaker(cfg, HAND, generator)
    gset = grounding.make_set(game.features, game.labels, game.classes, messages, 100, generator)
    pool = listening.GroundingPool(game, listening.rows_of(game, gset.inputs))
    assert torch.equal(game.features[pool.rows], gset.inputs)  # exactly the grounding pairs
    trials = pool.draw(5000, generator)
    held_out = {data.CLASSES.index("cat"), data.CLASSES.index("truck")}
    assert not held_out & set(game.labels[trials.slots.flatten()].tolist())
    listener = Actor(game.agents[1].obs_dim, None, 2, "discrete")
    hook = listening.hook(game, pool, messages.float(), weight=2.0)
    assert hook(0, speaker, generator) is None  # the speaker's grounding is its own hook
    loss = hook(1, listener, generator)
    assert loss is not None and loss.ndim == 0 and bool(torch.isfinite(loss))
    loss.backward()
    assert all(p.grad is not None for p in listener.parameters())
