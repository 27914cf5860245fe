"""Hand-coded teams that know what a perfect team could know: the attainable optimum per row.

Two bounds per row, scored on the evaluation episodes ``training.evaluate`` uses (the
same seeds and count, the noiseless evaluation world):

* **told**: the mover is told the target's position before its first step, no channel.
  Its control is the physics' best: every step it picks the force that puts it as close
  to the target as one step can (per axis, since the force is a box). Each axis then
  moves at full force until the target is reachable and stops on it, so every step's
  distance is the least any policy can reach: no team can score above this.
* **channel**: the target reaches the mover only through the row's channel, a perfect
  code (one codeword per landmark, noiseless as in evaluation). A message is delivered
  one step after it is sent, so the listener's first force is blind; the oracle uses the
  blind force that is best in expectation under the row's prior, then steers as above.
  In the uniform world the code is continuous: the observer learns the target's id from
  the seeker's first message and sends its position (before that, the midpoint of both
  landmarks); discrete tokens cannot carry a position, so this figure is for the
  continuous team.

And one floor, **silent**: the mover never hears the target and steers to the one point
best under the prior (the prior-weighted geometric median of the landmarks; the square's
center in the uniform world). A team that scores about this has learned the prior but
not to use the channel; in the symmetric worlds the point is the origin, where the
listener starts, so the floor is exactly -200 there.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch

from agents.envs import particle
from agents.selfplay.rows import ROWS, Row
from agents.selfplay.training import EVAL_SEED_OFFSET

BLIND_FORCE_STEPS = 21
"""Grid points per axis when searching the best blind first force in [-1, 1]^2."""
WEISZFELD_ITERATIONS = 200
"""Iterations of Weiszfeld's algorithm for the silent point (converged far below 1e-6)."""

GoalRule = Callable[[torch.Tensor], torch.Tensor]
"""Maps a target index (batch,) to the point the listener steers to (batch, 2)."""
UniformMode = Literal["told", "channel", "silent"]
"""How the uniform world's oracle seeker learns the target (see uniform_world_return)."""


@dataclass(frozen=True)
class OracleScore:
    """One row's oracle returns: medians over seeds of the mean evaluation return."""

    row: str
    told: float
    """Told the target, no channel: an upper bound on any team."""
    channel: float
    """Through the row's channel with a perfect code (the first step blind)."""
    silent: float
    """Never told: steers to the point best under the prior (the level of not communicating)."""
    one_hot_tokens: float | None = None
    """Rows whose one-hot agents have fewer tokens than landmarks (9-points, c = 3): the
    speaker names the target's cluster, the listener steers to its middle landmark.
    The greedy speaker hears a constant target, so it sends one token per episode and a
    memoryless listener can tell at most ``one_hot_c`` targets apart."""


def best_force(
    physics: particle.Physics,
    position: torch.Tensor,
    velocity: torch.Tensor,
    goal: torch.Tensor,
) -> torch.Tensor:
    """(batch, 2) force that brings the next position closest to ``goal``.

    Solves ``position + ((1 - damping) v + f / mass dt) dt = goal`` for f and clips it to
    the box [-1, 1]^2; projecting onto a box is per-axis clipping, so this is the
    closest reachable point.
    """
    wanted_velocity = (goal - position) / physics.dt
    force = (wanted_velocity - (1.0 - physics.damping) * velocity) * physics.mass / physics.dt
    return force.clamp(-1.0, 1.0)


def target_world_return(
    env: particle.TargetWorld,
    batch: int,
    generator: torch.Generator,
    goal_of: GoalRule,
    through_channel: bool,
    blind_force: torch.Tensor | None = None,
    target_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """(batch,) returns of the oracle team in a triangle or 9-points world.

    ``through_channel``: the speaker sends one-hot-like codeword ``index + 1`` in the
    first dimension and the listener decodes the delivered message (zero: nothing yet,
    apply ``blind_force``, (2,) or one per
    episode); otherwise the listener reads the target directly.
    ``target_index`` overrides the drawn targets (to score each landmark once).
    """
    env.reset(batch, generator)
    if target_index is not None:
        env.target_index, env.target = target_index, env.landmarks[target_index]
    blind = torch.zeros(2) if blind_force is None else blind_force
    physics, returns, done = env.cfg.physics, torch.zeros(batch), False
    while not done:
        speech = torch.zeros(batch, env.cfg.c)
        if through_channel:
            speech[:, 0] = env.target_index.float() + 1.0
            heard = env.message[:, 0].round().long()  # delivered codeword; 0 = nothing yet
            goal = goal_of((heard - 1).clamp(min=0))
            force = best_force(physics, env.position, env.velocity, goal)
            force = torch.where((heard > 0).unsqueeze(-1), force, blind)
        else:
            force = best_force(physics, env.position, env.velocity, goal_of(env.target_index))
        _, reward, done = env.step([speech, force])
        returns += reward
    return returns


def best_blind_force(env: particle.TargetWorld, goal_of: GoalRule) -> torch.Tensor:
    """The first force (listener not yet told) with the best expected return under the prior.

    Every force of a grid over [-1, 1]^2 is played once per landmark, all in one batch.
    """
    n = env.landmarks.shape[0]
    axis = torch.linspace(-1.0, 1.0, BLIND_FORCE_STEPS)
    grid = torch.cartesian_prod(axis, axis)  # (forces, 2)
    per_episode = target_world_return(
        env,
        len(grid) * n,
        torch.Generator().manual_seed(0),
        goal_of,
        through_channel=True,
        blind_force=grid.repeat_interleave(n, dim=0),
        target_index=torch.arange(n).repeat(len(grid)),
    )
    expected = (per_episode.view(len(grid), n) * env.cfg.target_probs).sum(dim=-1)
    return grid[expected.argmax()]


def uniform_world_return(
    env: particle.UniformWorld,
    batch: int,
    generator: torch.Generator,
    mode: UniformMode,
) -> torch.Tensor:
    """(batch,) returns of the oracle team in the uniform world.

    "silent": the seeker steers to the square's center (the landmarks' spawn distribution
    is symmetric about it), ignoring the channel. "told": the seeker steers to the target
    from the first step. "channel" (continuous code):
    the seeker sends the target id (+1 / -1 in dimension 0); the observer sends a point
    in dimensions 0-1 (scaled by the half width) and what it is in dimension 2 (0.5: the
    landmarks' midpoint, before it knows the id; 1: the target); the seeker waits for
    the first message, then steers to the latest point it was sent.
    """
    env.reset(batch, generator)
    c, scale, physics = env.cfg.c, env.cfg.half_width, env.cfg.physics
    rows, returns, done = torch.arange(batch), torch.zeros(batch), False
    while not done:
        seeker_position, seeker_velocity = env.position[:, 0], env.velocity[:, 0]
        seeker_speech, observer_speech = torch.zeros(batch, c), torch.zeros(batch, c)
        if mode == "channel":
            seeker_speech[:, 0] = env.target_index.float() * 2.0 - 1.0
            heard_id = env.messages[:, 1, 0]  # (batch,) what the observer was told
            knows = heard_id != 0
            told_target = env.landmarks[rows, (heard_id > 0).long()]
            point = torch.where(knows.unsqueeze(-1), told_target, env.landmarks.mean(dim=1))
            observer_speech[:, :2] = point / scale
            observer_speech[:, 2] = torch.where(knows, 1.0, 0.5)
            heard = env.messages[:, 0]  # (batch, c) what the seeker was told
            goal = heard[:, :2] * scale
            force = best_force(physics, seeker_position, seeker_velocity, goal)
            force = torch.where((heard[:, 2] > 0).unsqueeze(-1), force, torch.zeros(2))
        elif mode == "silent":
            force = best_force(physics, seeker_position, seeker_velocity, torch.zeros(batch, 2))
        else:
            force = best_force(physics, seeker_position, seeker_velocity, env.target)
        seeker = torch.cat([seeker_speech, force], dim=-1)
        observer = torch.cat([observer_speech, torch.zeros(batch, 2)], dim=-1)
        _, reward, done = env.step([seeker, observer])
        returns += reward
    return returns


def silent_point(landmarks: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
    """(2,) the point of least expected distance to the target under the prior: the
    prior-weighted geometric median of the landmarks (Weiszfeld's algorithm)."""
    point = (probs.unsqueeze(-1) * landmarks).sum(dim=0)
    for _ in range(WEISZFELD_ITERATIONS):
        distance = torch.linalg.vector_norm(landmarks - point, dim=-1).clamp(min=1e-9)
        weights = probs / distance
        point = (weights.unsqueeze(-1) * landmarks).sum(dim=0) / weights.sum()
    return point


def cluster_middle(landmarks: torch.Tensor, groups: int) -> GoalRule:
    """Goal rule of a ``groups``-token code: the middle landmark of the target's group of
    consecutive landmarks (9-points: its cluster)."""
    size = landmarks.shape[0] // groups
    return lambda index: landmarks[torch.div(index, size, rounding_mode="floor") * size + size // 2]


def oracle_score(row: Row, seeds: int = 5, episodes: int = 500) -> OracleScore:
    """Both bounds for ``row``: the median over ``seeds`` of the mean return over the
    evaluation episodes of seed ``s`` (generator seeded ``s + EVAL_SEED_OFFSET``, as
    ``training.evaluate`` is called for every team)."""
    env = particle.make_world(row.world, channel_noise=False)

    def median(returns: Callable[[torch.Generator], torch.Tensor]) -> float:
        per_seed = [
            float(returns(torch.Generator().manual_seed(seed + EVAL_SEED_OFFSET)).mean())
            for seed in range(seeds)
        ]
        return statistics.median(per_seed)

    if isinstance(env, particle.UniformWorld):
        return OracleScore(
            row.key,
            told=median(lambda g: uniform_world_return(env, episodes, g, "told")),
            channel=median(lambda g: uniform_world_return(env, episodes, g, "channel")),
            silent=median(lambda g: uniform_world_return(env, episodes, g, "silent")),
        )

    def through_code(goal_of: GoalRule) -> float:
        blind = best_blind_force(env, goal_of)
        return median(lambda g: target_world_return(env, episodes, g, goal_of, True, blind))

    exact = env.landmarks.__getitem__
    point = silent_point(env.landmarks, env.cfg.target_probs)

    def somewhere(index: torch.Tensor) -> torch.Tensor:
        return point.expand(len(index), 2)

    few_tokens = row.one_hot_c < env.landmarks.shape[0]
    return OracleScore(
        row.key,
        told=median(lambda g: target_world_return(env, episodes, g, exact, False)),
        channel=through_code(exact),
        silent=median(lambda g: target_world_return(env, episodes, g, somewhere, False)),
        one_hot_tokens=(
            through_code(cluster_middle(env.landmarks, row.one_hot_c)) if few_tokens else None
        ),
    )


def oracle_scores(seeds: int = 5, episodes: int = 500) -> list[OracleScore]:
    """Both bounds for every row of the paper's tables (defaults: the sweep's protocol)."""
    return [oracle_score(row, seeds, episodes) for row in ROWS]
