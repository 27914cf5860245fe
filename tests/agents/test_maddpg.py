"""MADDPG: solves a tiny signaling game; refuses actors and configs that do not fit."""

from __future__ import annotations

import typing

import pytest
import torch
from pydantic import ValidationError

from agents import comm, config, maddpg
from agents.envs.base import AgentSpec, check_env
from agents.errors import ConfigError
from agents.nets import Actor

K = 2


class SignallingGame:
    """Speaker sees one of K states; the listener hears the message one step later and
    must name the state. Reward 1 if right. Two timesteps, like the reference game."""

    horizon = 2

    def __init__(self) -> None:
        self.agents = (
            AgentSpec("speaker", K, K, 0, "none"),
            AgentSpec("listener", K + 1, 0, K, "discrete"),
        )

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        self.state = torch.randint(K, (batch,), generator=generator)
        self.t = 0
        speaker = torch.nn.functional.one_hot(self.state, K).float()
        return [speaker, torch.zeros(batch, K + 1)]

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        speaker = torch.nn.functional.one_hot(self.state, K).float()
        batch = self.state.shape[0]
        if self.t == 0:
            self.t = 1
            self.heard = torch.cat([actions[0], torch.ones(batch, 1)], dim=-1)
            return [speaker, self.heard], torch.zeros(batch), False
        reward = (actions[1].argmax(-1) == self.state).float()
        return [speaker, self.heard], reward, True


def _actors(env: SignallingGame, temperature: float = 1.0, norm_in: bool = False) -> list[Actor]:
    speaker = Actor(K, comm.OneHotHead(K, temperature), norm_in=norm_in)
    listener = Actor(K + 1, None, K, "discrete", temperature, norm_in=norm_in)
    return [speaker, listener]


@pytest.mark.parametrize("norm_in", [False, True])
def test_tiny_signalling_game_is_solved(norm_in: bool) -> None:
    """Also with maddpg-pytorch's input batch-norm on every actor and critic."""
    env = SignallingGame()
    check_env(env)
    torch.manual_seed(0)
    actors = _actors(env, norm_in=norm_in)
    cfg = maddpg.MADDPGConfig(
        episodes=3000,
        episodes_per_update=10,
        batch_size=128,
        buffer_size=2000,
        tau=0.01,
        critic_target="monte-carlo",
        critic_norm_in=norm_in,
    )
    generator = torch.Generator().manual_seed(0)
    result = maddpg.train(env, actors, cfg, generator)
    assert not any(a.training for a in actors)  # left as rollouts and evaluation use them
    greedy = maddpg.rollout(env, actors, 1000, generator, greedy=True)
    assert result.updates > 0
    assert float(greedy.mean()) > 0.95  # chance is 1/2
    if norm_in:
        assert all(a.norm_in is not None and a.norm_in.num_batches_tracked > 0 for a in actors)
        assert all(c.norm_in is not None for c in result.critics)


class Mover:
    """One agent that only pushes (one continuous output, no reward); it records what it
    was sent, step by step: (steps, batch)."""

    horizon = 60

    def __init__(self) -> None:
        self.agents = (AgentSpec("mover", 1, 0, 1, "continuous"),)

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        self.sent: list[torch.Tensor] = []
        return [torch.zeros(batch, 1)]

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        self.sent.append(actions[0][:, 0].clone())
        batch = actions[0].shape[0]
        return [torch.zeros(batch, 1)], torch.zeros(batch), len(self.sent) >= self.horizon


def _pushes(exploration: maddpg.Exploration) -> torch.Tensor:
    """(steps, episodes) exploration noise alone: the actor's own output is 0."""
    env = Mover()
    check_env(env)
    actor = Actor(1, None, 1, "continuous")
    assert actor.action_net is not None
    torch.nn.init.zeros_(actor.action_net[-1].weight)
    torch.nn.init.zeros_(actor.action_net[-1].bias)  # tanh(0) = 0
    maddpg.rollout(
        env, [actor], 400, torch.Generator().manual_seed(0), 0.3, exploration=exploration
    )
    return torch.stack(env.sent)


def _lag_one_correlation(pushes: torch.Tensor) -> float:
    late = pushes[20:]  # past the OU process's start at 0
    return float(torch.corrcoef(torch.stack([late[:-1].flatten(), late[1:].flatten()]))[0, 1])


def test_ou_exploration_is_maddpg_pytorchs_correlated_noise() -> None:
    """Issue 20: "ou" is an Ornstein-Uhlenbeck process per episode (theta 0.15, sigma 0.2,
    scaled by 0.3 here): consecutive pushes correlate at 1 - theta, with the stationary
    std 0.3 * 0.2 / sqrt(2 theta - theta^2); "gaussian" draws afresh every step."""
    ou, gaussian = _pushes("ou"), _pushes("gaussian")
    assert _lag_one_correlation(ou) == pytest.approx(0.85, abs=0.03)
    assert abs(_lag_one_correlation(gaussian)) < 0.03
    stationary = 0.3 * 0.2 / (2 * 0.15 - 0.15**2) ** 0.5
    assert float(ou[30:].std()) == pytest.approx(stationary, rel=0.1)
    assert float(gaussian.std()) == pytest.approx(0.3, rel=0.05)
    assert float(ou[0].abs().max()) <= 0.3 * 0.2 * 5  # it starts at 0: one step of noise


def test_exploration_scale_decays_linearly_when_a_final_scale_is_set() -> None:
    constant = maddpg.MADDPGConfig(exploration_noise=0.2)
    assert constant.noise_scale(0) == constant.noise_scale(10**6) == 0.2
    decaying = maddpg.MADDPGConfig(
        exploration_noise=0.3, exploration_noise_final=0.1, exploration_decay_episodes=1000
    )
    scales = [decaying.noise_scale(n) for n in (0, 500, 1000, 5000)]
    assert scales == pytest.approx([0.3, 0.2, 0.1, 0.1])


def test_rewards_are_recorded_per_round() -> None:
    env = SignallingGame()
    seen: list[int] = []
    cfg = maddpg.MADDPGConfig(episodes=100, episodes_per_update=25, batch_size=64)
    result = maddpg.train(
        env,
        _actors(env),
        cfg,
        torch.Generator().manual_seed(1),
        on_round=lambda i, r: seen.append(i),
    )
    assert seen == [0, 1, 2, 3]
    assert len(result.rewards) == 4 and result.updates == 3  # the buffer fills after round 0


def test_extra_loss_hook_is_called_for_every_agent() -> None:
    env = SignallingGame()
    calls: list[int] = []

    def hook(index: int, actor: Actor, generator: torch.Generator) -> torch.Tensor | None:
        calls.append(index)
        return None

    cfg = maddpg.MADDPGConfig(episodes=40, episodes_per_update=20, batch_size=16)
    maddpg.train(env, _actors(env), cfg, torch.Generator().manual_seed(0), extra_loss=hook)
    assert calls == [0, 1, 0, 1]


def test_defaults_are_the_papers_human_agent_settings() -> None:
    cfg = maddpg.MADDPGConfig()
    assert (cfg.episodes, cfg.episodes_per_update, cfg.batch_size) == (20_000, 50, 1024)
    assert (cfg.buffer_size, cfg.tau, cfg.lr) == (10_000, 1e-4, 0.01)
    assert cfg.rounds == 400


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("episodes", 0, "episodes: input should be greater than or equal to 1"),
        ("tau", 0.0, "tau: input should be greater than 0"),
        ("tau", 1.5, "tau: input should be less than or equal to 1"),
        ("lr", -1.0, "lr: input should be greater than 0"),
        ("gamma", 2.0, "gamma: input should be less than or equal to 1"),
        ("critic_target", "mc", "critic_target: input should be 'td' or 'monte-carlo'"),
        ("exploration", "uniform", "exploration: input should be 'gaussian' or 'ou'"),
        ("exploration_noise_final", -0.1, "exploration_noise_final: input should be greater"),
    ],
)
def test_bad_configs_are_refused(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        config.build(maddpg.MADDPGConfig, **{field: value})
    assert str(caught.value).startswith(message)
    with pytest.raises(ValidationError):
        maddpg.MADDPGConfig(**{field: value})


def test_actors_that_do_not_fit_the_env_are_refused() -> None:
    env = SignallingGame()
    wrong = [Actor(K, comm.OneHotHead(K + 1)), Actor(K + 1, None, K, "discrete")]
    with pytest.raises(ValueError, match="speaker"):
        maddpg.train(env, wrong, maddpg.MADDPGConfig(episodes=10), torch.Generator())
    with pytest.raises(ValueError, match="2 agents"):
        maddpg.train(env, wrong[:1], maddpg.MADDPGConfig(episodes=10), torch.Generator())


def test_soft_update_moves_targets_by_tau() -> None:
    source, target = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = target.weight.detach().clone()
    maddpg.soft_update(target, source, 0.25)
    assert torch.allclose(target.weight, 0.75 * before + 0.25 * source.weight)


def test_combined_hooks_add_up_per_agent() -> None:
    actor = Actor(4, None, 2, "discrete")
    generator = torch.Generator().manual_seed(0)

    def only(agent: int, value: float):  # type: ignore[no-untyped-def]
        return lambda i, a, g: torch.tensor(value) if i == agent else None

    extra = maddpg.combine(only(0, 1.0), only(0, 2.0), only(1, 5.0))
    assert float(extra(0, actor, generator)) == 3.0  # type: ignore[arg-type]
    assert float(extra(1, actor, generator)) == 5.0  # type: ignore[arg-type]
    assert extra(2, actor, generator) is None


def _listener_after_one_update(others_actions: maddpg.OthersActions, scramble: bool) -> Actor:
    """The listener after one actor update on one fixed batch, with the speaker's stored
    messages replaced by random one-hots when ``scramble``."""
    env = SignallingGame()
    torch.manual_seed(0)
    actors = _actors(env)
    learner = maddpg._Learner(actors, maddpg.MADDPGConfig(others_actions=others_actions))
    buffer = maddpg.ReplayBuffer(64, [K, K + 1], [K, K])
    maddpg.rollout(env, actors, 32, torch.Generator().manual_seed(1), buffer=buffer)
    batch = buffer.sample(64, torch.Generator().manual_seed(2))
    speaker_actions = batch.actions[0]
    if scramble:
        random = torch.randint(K, (64,), generator=torch.Generator().manual_seed(3))
        speaker_actions = torch.nn.functional.one_hot(random, K).float()
    actions = [speaker_actions, batch.actions[1]]
    learner._update_actor(1, batch.obs, actions, torch.Generator().manual_seed(4), None)
    return actors[1]


@pytest.mark.parametrize("others_actions", ["buffer", "policy"])
def test_policy_others_actions_ignore_the_stored_ones(others_actions: str) -> None:
    """Issue 20: with "policy" (maddpg-pytorch's rule) an actor update reads the other
    agents' current greedy actions, so what the buffer stored for them changes nothing;
    with "buffer" (Lowe et al.'s) it does."""
    kind = typing.cast(maddpg.OthersActions, others_actions)
    stored, scrambled = (_listener_after_one_update(kind, scramble) for scramble in (False, True))
    same = [torch.equal(a, b) for a, b in zip(stored.parameters(), scrambled.parameters())]
    assert all(same) == (others_actions == "policy")


def test_target_actors_normalize_with_batch_statistics() -> None:
    """With input norms, target actors run inside updates as the actors do there (batch
    statistics): at tau = 1 they act exactly as the actors, whatever mode the actors were
    in when the learner copied them."""
    env = SignallingGame()
    torch.manual_seed(0)
    actors = _actors(env, norm_in=True)
    for actor in actors:
        actor.eval()  # as maddpg.train leaves them between updates
    cfg = maddpg.MADDPGConfig(batch_size=32, tau=1.0, critic_norm_in=True)
    learner = maddpg._Learner(actors, cfg)
    buffer = maddpg.ReplayBuffer(64, [K, K + 1], [K, K])
    maddpg.rollout(env, actors, 32, torch.Generator().manual_seed(1), buffer=buffer)
    for actor in actors:
        actor.train()
    learner.update(buffer, torch.Generator().manual_seed(2), None)
    batch = buffer.sample(32, torch.Generator().manual_seed(3))
    with torch.no_grad():
        for actor, target, obs in zip(actors, learner.target_actors, batch.obs):
            mine, theirs = actor.policy(obs, greedy=True), target.policy(obs, greedy=True)
            for raw, target_raw in zip(mine[1:], theirs[1:]):  # the outputs before argmax
                if raw is not None:
                    assert torch.allclose(raw, target_raw, atol=1e-6)
