"""Channel probes: a team's return with a speaker's messages taken from another episode."""

from __future__ import annotations

import pytest
import torch

from agents.envs import particle
from agents.selfplay import probes, training
from agents.selfplay.rows import FIGURE_ROWS, ROWS_BY_KEY


def test_the_listener_hears_the_next_episodes_message() -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["tri-unif"].world, channel_noise=False)
    shuffled = probes.ShuffledMessages(env, [0])
    shuffled.reset(4, torch.Generator().manual_seed(0))
    speech = torch.arange(4, dtype=torch.float32).unsqueeze(-1).expand(4, env.cfg.c)
    shuffled.step([speech.clone(), torch.zeros(4, 2)])
    assert env.message[:, 0].tolist() == [1.0, 2.0, 3.0, 0.0]


def test_an_unknown_sender_is_refused() -> None:
    env = particle.TargetWorld(ROWS_BY_KEY["tri-unif"].world, channel_noise=False)
    with pytest.raises(ValueError, match="not agents of this env"):
        probes.ShuffledMessages(env, [2])


def test_a_team_that_talks_loses_its_return_when_the_speaker_is_shuffled() -> None:
    row = FIGURE_ROWS["prototypes"]  # the committed 9-points figure team
    actors, score = training.load_team(row, "proto", 0, row.episodes)
    env = particle.make_world(row.world_for("proto"), channel_noise=False)
    value = probes.channel_value(env, actors, 200, training.EVAL_SEED_OFFSET)
    assert value.reward == pytest.approx(
        training.evaluate(env, actors, 200, training.EVAL_SEED_OFFSET)
    )
    assert value.reward > -100 and value.loss("speaker") > 100  # to below the -200 floor
    assert set(value.shuffled) == {"speaker"}
