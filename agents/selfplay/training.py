"""One self-play team: its agents, its MADDPG training, its score, and saving it."""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import torch
from pydantic import Field, model_validator

from agents import comm, maddpg, nets, registry
from agents.config import settings
from agents.envs import particle
from agents.selfplay.rows import METHODS, Method, Row

log = logging.getLogger(__name__)

GUMBEL_TEMPERATURE = 0.1
"""The paper's agent-only Gumbel-softmax temperature."""
EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episodes use seed + this, checkpoint selection seed + 2 * this."""
TEAM_KIND = "selfplay"
"""Registry kind of saved self-play teams (kept apart from the service's reference-game teams)."""


@settings
class TrainingConfig:
    """How every team of a sweep trains and is scored; defaults are the paper's protocol."""

    eval_episodes: Annotated[int, Field(ge=1)] = 500
    """Evaluation episodes per team (no channel noise, greedy policies)."""
    episode_scale: Annotated[float, Field(gt=0, le=1)] = 1.0
    """Fraction of the paper's training episodes (for quick looks; 1.0 reproduces)."""
    buffer_size: Annotated[int, Field(ge=1)] = 100_000
    """Replay buffer, in transitions (the uniform world's stated value; used for all)."""
    batch_size: Annotated[int, Field(ge=1)] = 1024
    """Transitions per MADDPG update."""
    tau: Annotated[float, Field(gt=0, le=1)] = 0.01
    """Agent-only soft-update rate."""
    others_actions: maddpg.OthersActions = "policy"
    """The other agents' actions in each actor update: their current greedy policies, as
    in maddpg-pytorch, or "buffer" (the sampled ones; the tables before issue 20)."""
    exploration: maddpg.Exploration = "gaussian"
    """Noise on the continuous outputs (forces, continuous messages) in training rollouts:
    "gaussian", drawn afresh every step, or "ou", maddpg-pytorch's Ornstein-Uhlenbeck
    process (a variant measured in docs/results.md, not the tables' recipe)."""
    exploration_noise: Annotated[float, Field(ge=0)] = 0.1
    """The noise's scale at the start (maddpg-pytorch's init_noise_scale is 0.3)."""
    exploration_noise_final: Annotated[float, Field(ge=0)] = 0.1
    """Its scale after ``exploration_decay_episodes``, reached linearly (maddpg-pytorch's
    final_noise_scale is 0; equal to the start: constant)."""
    exploration_decay_episodes: Annotated[int, Field(ge=1)] = 25_000
    """Episodes over which the scale goes from start to final (maddpg-pytorch's
    n_exploration_eps, longer than every row's training)."""
    norm_in: bool = False
    """Batch-normalize every actor's and critic's input, as maddpg-pytorch's MLPNetwork
    does by default (a variant measured in docs/results.md, not the tables' recipe)."""
    threads: Annotated[int, Field(ge=1)] = 1
    """Torch threads while a team trains (these MLPs are fastest on one)."""

    @model_validator(mode="after")
    def _batch_fits_the_buffer(self) -> TrainingConfig:
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size ({self.batch_size}) must not exceed buffer_size ({self.buffer_size})"
            )
        return self

    def episodes(self, row: Row) -> int:
        """Training episodes of a team in ``row``."""
        return max(row.episodes_per_update, round(row.episodes * self.episode_scale))


@dataclass(frozen=True)
class TeamScore:
    """A finished team: its identity and its evaluation score."""

    row: str
    method: Method
    seed: int
    episodes: int
    reward: float
    """Mean episode return over the evaluation episodes (= minus the mean distance)."""
    wall_s: float
    """Training wall time in seconds."""


def make_head(method: Method, z: int, c: int, generator: torch.Generator) -> torch.nn.Module:
    """The communication head of one agent: prototype (z tokens in c dims), one-hot, cont."""
    if method == "proto":
        return comm.PrototypeHead(z, c, GUMBEL_TEMPERATURE, generator=generator)
    if method == "one-hot":
        return comm.OneHotHead(c, GUMBEL_TEMPERATURE)
    if method == "cont":
        return comm.ContinuousHead(c)
    raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


def make_team(
    env: particle.ParticleWorld,
    method: Method,
    z: int,
    generator: torch.Generator,
    norm_in: bool = False,
) -> list[nets.Actor]:
    """One actor per agent of ``env``; speaking agents get a ``method`` head."""
    actors = []
    for spec in env.agents:
        head = make_head(method, z, spec.comm_dim, generator) if spec.comm_dim else None
        actors.append(
            nets.Actor(spec.obs_dim, head, spec.action_dim, spec.action_kind, norm_in=norm_in)
        )
    return actors


def evaluate(
    env: particle.ParticleWorld, actors: Sequence[nets.Actor], episodes: int, seed: int
) -> float:
    """Mean episode return of greedy policies over ``episodes`` (env without noise)."""
    returns = maddpg.rollout(
        env, actors, episodes, torch.Generator().manual_seed(seed), greedy=True
    )
    return float(returns.mean())


def train_team(
    row: Row,
    method: Method,
    seed: int,
    training: TrainingConfig,
    on_round: maddpg.RoundCallback | None = None,
) -> tuple[list[nets.Actor], TeamScore]:
    """Train one team with MADDPG and score it on noiseless evaluation episodes.

    ``torch.nn`` layers draw their initial weights from torch's global generator, so the
    whole run happens inside ``torch.random.fork_rng`` seeded with ``seed``: a team is
    reproducible and the caller's global random state is left untouched. Torch's thread
    count is set to ``training.threads`` for the run and restored afterwards.
    """
    if method not in row.paper:
        raise ValueError(f"row {row.key} compares {', '.join(row.paper)}, not {method!r}")
    threads = torch.get_num_threads()
    torch.set_num_threads(training.threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return _train_team(row, method, seed, training, on_round)
    finally:
        torch.set_num_threads(threads)


def _train_team(
    row: Row,
    method: Method,
    seed: int,
    training: TrainingConfig,
    on_round: maddpg.RoundCallback | None,
) -> tuple[list[nets.Actor], TeamScore]:
    world = row.world_for(method)
    env = particle.make_world(world, channel_noise=True)
    eval_env = particle.make_world(world, channel_noise=False)
    generator = torch.Generator().manual_seed(seed)
    actors = make_team(env, method, row.z, generator, training.norm_in)
    episodes = training.episodes(row)
    cfg = maddpg.MADDPGConfig(
        episodes=episodes,
        episodes_per_update=row.episodes_per_update,
        batch_size=training.batch_size,
        buffer_size=training.buffer_size,
        tau=training.tau,
        others_actions=training.others_actions,
        exploration=training.exploration,
        exploration_noise=training.exploration_noise,
        exploration_noise_final=training.exploration_noise_final,
        exploration_decay_episodes=training.exploration_decay_episodes,
        critic_norm_in=training.norm_in,
    )
    keeper = BestCheckpoint(actors, eval_env, row.best_checkpoint_every.get(method), training)

    def callback(round_index: int, reward: float) -> None:
        keeper((round_index + 1) * row.episodes_per_update, seed)
        if on_round is not None:
            on_round(round_index, reward)

    result = maddpg.train(env, actors, cfg, generator, on_round=callback)
    keeper.restore()
    score = evaluate(eval_env, actors, training.eval_episodes, seed + EVAL_SEED_OFFSET)
    return actors, TeamScore(row.key, method, seed, episodes, score, result.wall_s)


class BestCheckpoint:
    """Keeps the best-scoring weights seen every ``every`` episodes (None: keep the last).

    ``every`` is in the paper's episodes; it shrinks with ``training.episode_scale``.
    """

    def __init__(
        self,
        actors: list[nets.Actor],
        env: particle.ParticleWorld,
        every: int | None,
        training: TrainingConfig,
    ) -> None:
        self.actors, self.env, self.training = actors, env, training
        self.every = max(1, round(every * training.episode_scale)) if every else None
        self.best: tuple[float, list[dict[str, torch.Tensor]]] | None = None

    def __call__(self, episodes_done: int, seed: int) -> None:
        if self.every is None or episodes_done % self.every:
            return
        score = evaluate(
            self.env, self.actors, self.training.eval_episodes, seed + 2 * EVAL_SEED_OFFSET
        )
        log.info("checkpoint at %d episodes: %.1f", episodes_done, score)
        if self.best is None or score > self.best[0]:
            self.best = (score, [copy.deepcopy(a.state_dict()) for a in self.actors])

    def restore(self) -> None:
        if self.best is not None:
            for actor, state in zip(self.actors, self.best[1], strict=True):
                actor.load_state_dict(state)


def team_name(row: Row, method: Method, seed: int, episodes: int) -> str:
    """Registry name of a saved team, e.g. "selfplay-uniform-proto-s0-e5000"."""
    return f"selfplay-{row.key}-{method}-s{seed}-e{episodes}"


def save_team(row: Row, actors: Sequence[nets.Actor], score: TeamScore) -> registry.Artifact:
    """Store a team's weights under models/selfplay/ with its setting and score."""
    tensors = {
        f"agent{i}.{key}": value
        for i, actor in enumerate(actors)
        for key, value in actor.state_dict().items()
    }
    config = {
        "row": row.key,
        "method": score.method,
        "seed": score.seed,
        "episodes": score.episodes,
        "norm_in": any(actor.norm_in is not None for actor in actors),
    }
    return registry.save(
        TEAM_KIND,
        team_name(row, score.method, score.seed, score.episodes),
        tensors,
        config,
        {"reward": score.reward, "wall_s": score.wall_s},
    )


def load_team(
    row: Row, method: Method, seed: int, episodes: int
) -> tuple[list[nets.Actor], TeamScore]:
    """Rebuild a saved team; raises ArtifactError when it is not installed."""
    meta, tensors = registry.load(f"{TEAM_KIND}/{team_name(row, method, seed, episodes)}")
    env = particle.make_world(row.world_for(method), channel_noise=False)
    norm_in = bool(meta.config.get("norm_in", False))  # teams before issue 20 have none
    actors = make_team(env, method, row.z, torch.Generator().manual_seed(seed), norm_in)
    for i, actor in enumerate(actors):
        prefix = f"agent{i}."
        actor.load_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        )
        actor.eval()  # an input norm uses the running statistics it was saved with
    metrics = meta.metrics
    score = TeamScore(
        row.key, method, seed, episodes, float(metrics["reward"]), float(metrics["wall_s"])
    )
    return actors, score
