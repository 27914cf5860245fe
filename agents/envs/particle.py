"""Particle worlds of the paper's self-play experiments: triangle, 9-points and uniform.

All three share one double-integrator physics (MPE's integrator, Lowe et al. 2017)::

    v' = (1 - damping) * v + (force / mass) * dt        # force in [-1, 1]^2 (tanh-bounded)
    x' = x + v' * dt

with the appendix's mass 0.1 and damping coefficient 0.9. The force bound is the policy's
``tanh`` output (base.py's continuous actions live in (-1, 1)); the world clips to
[-1, 1] so that exploration noise cannot exceed it. Readings the paper leaves open:

* **damping 0.9** is read the MPE way, as the fraction of velocity lost per step, and
  ``dt = 1``: the terminal speed is then 11.1 units per step, so a listener at the
  origin reaches a landmark 200 away in about 18 of its 50 steps. (Keeping 90% per step
  would give 100 units per step; MPE's dt = 0.1 would never arrive.)
* **triangle**: "distance 200, every pi/3 radians, starting at 0" cannot be an
  equilateral triangle around the spawn point; we place the three landmarks at radius
  200 at angles 0, 2 pi/3 and 4 pi/3 (an equilateral triangle centered on the origin).
* **9-points**: "landmark i at angle pi/3 + 0.3 floor(i/3)" stacks three landmarks on
  each point; we read it as three clusters of three: cluster k = floor(i/3) centered at
  angle 2 pi k / 3 (the triangle's corners), members at offsets -0.3, 0, +0.3 rad
  (neighbors 59.8 apart, clusters about 300 apart).

Rewards: each step pays ``-distance(listener, target) / horizon``, so an episode's return
is the mean negative distance over the episode, the number the paper's tables report.
Observations are scaled: positions by 1/200, velocities by 1/terminal speed.
Channel noise N(0, sigma^2) is added to every delivered message when the world is built
with ``channel_noise=True`` (training) and never otherwise (evaluation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from agents.envs.base import AgentSpec

WorldName = Literal["triangle", "nine-points", "uniform"]
WORLDS: tuple[WorldName, ...] = ("triangle", "nine-points", "uniform")
SKEWED_PRIOR = (0.49, 0.49, 0.02)
"""The triangle's skewed target distribution."""


@dataclass(frozen=True)
class Physics:
    """Double-integrator physics with damping; the appendix's values."""

    mass: float = 0.1
    """Particle mass."""
    damping: float = 0.9
    """Fraction of velocity lost every step (MPE convention)."""
    dt: float = 1.0
    """Integration step."""

    def __post_init__(self) -> None:
        if not self.mass > 0:
            raise ValueError(f"mass must be > 0, got {self.mass}")
        if not 0 < self.damping <= 1:
            raise ValueError(f"damping must be in (0, 1], got {self.damping}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")

    @property
    def terminal_speed(self) -> float:
        """Distance per step under constant unit force along one axis."""
        return self.dt**2 / (self.mass * self.damping)

    def step(
        self, position: torch.Tensor, velocity: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One integration step. All (batch, 2); force is clipped to [-1, 1]."""
        force = force.clamp(-1.0, 1.0)
        velocity = (1.0 - self.damping) * velocity + force / self.mass * self.dt  # (batch, 2)
        return position + velocity * self.dt, velocity


@dataclass(frozen=True)
class ParticleConfig:
    """One particle-world setting; defaults are the paper's triangle (uniform prior)."""

    world: WorldName = "triangle"
    """"triangle", "nine-points" or "uniform"."""
    c: int = 9
    """Channel dimensions of every message."""
    sigma: float = 0.9
    """Std of the channel noise while training (triangle 0.9; 9-points 0, 0.5; uniform 0)."""
    prior: tuple[float, ...] | None = None
    """Target distribution over landmarks (None: uniform); the skewed triangle uses
    (0.49, 0.49, 0.02)."""
    radius: float = 200.0
    """Distance of the fixed landmarks from the origin."""
    cluster_offset: float = 0.3
    """9-points: angle (rad) between neighboring landmarks of a cluster."""
    half_width: float = 200.0
    """Uniform world: agents and landmarks spawn in [-half_width, half_width]^2."""
    physics: Physics = Physics()
    """Integrator shared by every particle."""

    def __post_init__(self) -> None:
        if self.world not in WORLDS:
            raise ValueError(f"world must be one of {', '.join(WORLDS)}, got {self.world!r}")
        if self.c < 1:
            raise ValueError(f"c must be >= 1, got {self.c}")
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"sigma must be >= 0, got {self.sigma}")
        if self.prior is not None:
            if len(self.prior) != self.landmarks:
                raise ValueError(
                    f"prior needs {self.landmarks} entries for {self.world}, got {len(self.prior)}"
                )
            if min(self.prior) < 0 or abs(sum(self.prior) - 1.0) > 1e-6:
                raise ValueError(f"prior must be non-negative and sum to 1, got {self.prior}")

    @property
    def landmarks(self) -> int:
        """Number of landmarks: 3, 9, or 2 (uniform: target and distractor)."""
        return {"triangle": 3, "nine-points": 9, "uniform": 2}[self.world]

    @property
    def horizon(self) -> int:
        """Episode length: 50 steps, 100 in the uniform world."""
        return 100 if self.world == "uniform" else 50

    @property
    def target_probs(self) -> torch.Tensor:
        """(landmarks,) target distribution."""
        if self.prior is None:
            return torch.full((self.landmarks,), 1.0 / self.landmarks)
        return torch.tensor(self.prior, dtype=torch.float32)


def triangle_landmarks(radius: float = 200.0) -> torch.Tensor:
    """(3, 2): an equilateral triangle centered on the origin, first corner at angle 0."""
    angles = torch.arange(3, dtype=torch.float64) * (2 * math.pi / 3)
    return _polar(radius, angles)


def nine_point_landmarks(radius: float = 200.0, offset: float = 0.3) -> torch.Tensor:
    """(9, 2): three clusters of three; landmark i at 2 pi floor(i/3)/3 + offset (i mod 3 - 1)."""
    i = torch.arange(9, dtype=torch.float64)
    angles = torch.div(i, 3, rounding_mode="floor") * (2 * math.pi / 3) + offset * (i % 3 - 1)
    return _polar(radius, angles)


def _polar(radius: float, angles: torch.Tensor) -> torch.Tensor:
    points = radius * torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1)
    return points.to(torch.float32)  # (n, 2)


class _Channel:
    """Adds the configured noise to delivered messages, or none."""

    def __init__(self, sigma: float, enabled: bool) -> None:
        self.sigma = sigma if enabled else 0.0

    def deliver(self, message: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(batch, c) -> (batch, c) noisy copy."""
        if self.sigma == 0.0:
            return message.clone()
        return message + self.sigma * torch.randn(message.shape, generator=generator)


class TargetWorld:
    """Triangle and 9-points: a speaker who sees the target guides a listener to it.

    Agents (in order):
        speaker: observes the target's position (2,); sends a (c,) message; does not move.
        listener: observes its position (2,), velocity (2,) and the last delivered message
            (c,); applies a 2-D force. Both spawn at the origin.

    Args:
        cfg: the setting; ``cfg.world`` must be "triangle" or "nine-points".
        channel_noise: add N(0, cfg.sigma^2) to messages (training) or not (evaluation).
    """

    def __init__(self, cfg: ParticleConfig, channel_noise: bool = True) -> None:
        if cfg.world == "uniform":
            raise ValueError("use UniformWorld (or make_world) for the uniform world")
        self.cfg = cfg
        self.horizon = cfg.horizon
        self.landmarks = (
            triangle_landmarks(cfg.radius)
            if cfg.world == "triangle"
            else nine_point_landmarks(cfg.radius, cfg.cluster_offset)
        )  # (n_landmarks, 2)
        self.channel = _Channel(cfg.sigma, channel_noise)
        self.agents: tuple[AgentSpec, ...] = (
            AgentSpec("speaker", 2, cfg.c, 0, "none"),
            AgentSpec("listener", 4 + cfg.c, 0, 2, "continuous"),
        )
        self._generator: torch.Generator | None = None
        self._t = 0

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        """Draw targets from the prior; both agents at rest at the origin."""
        self._generator, self._t = generator, 0
        probs = self.cfg.target_probs
        self.target_index = torch.multinomial(probs, batch, replacement=True, generator=generator)
        self.target = self.landmarks[self.target_index]  # (batch, 2)
        self.position = torch.zeros(batch, 2)
        self.velocity = torch.zeros(batch, 2)
        self.message = torch.zeros(batch, self.cfg.c)  # nothing delivered yet
        return self._observations()

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        """Deliver the speaker's message, move the listener, pay -distance / horizon."""
        if self._generator is None:
            raise RuntimeError("call reset() before step()")
        _check_actions(actions, self.agents, self.position.shape[0])
        self.message = self.channel.deliver(actions[0][:, : self.cfg.c], self._generator)
        force = actions[1][:, -2:]  # (batch, 2)
        self.position, self.velocity = self.cfg.physics.step(self.position, self.velocity, force)
        reward = -torch.linalg.vector_norm(self.position - self.target, dim=-1) / self.horizon
        self._t += 1
        return self._observations(), reward, self._t >= self.horizon

    def _observations(self) -> list[torch.Tensor]:
        scale, speed = self.cfg.radius, self.cfg.physics.terminal_speed
        speaker = self.target / scale  # (batch, 2)
        listener = torch.cat([self.position / scale, self.velocity / speed, self.message], dim=-1)
        return [speaker, listener]  # (batch, 2), (batch, 4 + c)


class UniformWorld:
    """Uniform: a seeker who knows which landmark is the target, an observer who sees where.

    Agents (in order):
        seeker: observes its position (2,), velocity (2,), the target's id as one-hot (2,)
            and the observer's last message (c,); speaks (c,) and applies a 2-D force.
        observer: observes both landmarks' positions (4,), its position (2,), velocity (2,)
            and the seeker's last message (c,); speaks (c,) and applies a 2-D force.
    Both particles (mass 0.1) and both landmarks spawn uniformly in the square; the
    target is either landmark with probability 1/2 (or ``cfg.prior``).
    """

    def __init__(self, cfg: ParticleConfig, channel_noise: bool = True) -> None:
        if cfg.world != "uniform":
            raise ValueError(f"UniformWorld needs world='uniform', got {cfg.world!r}")
        self.cfg = cfg
        self.horizon = cfg.horizon
        self.channel = _Channel(cfg.sigma, channel_noise)
        self.agents: tuple[AgentSpec, ...] = (
            AgentSpec("seeker", 6 + cfg.c, cfg.c, 2, "continuous"),
            AgentSpec("observer", 8 + cfg.c, cfg.c, 2, "continuous"),
        )
        self._generator: torch.Generator | None = None
        self._t = 0

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        """Spawn agents and landmarks uniformly in the square; draw the target id."""
        self._generator, self._t = generator, 0
        w = self.cfg.half_width
        spawn = (torch.rand(batch, 4, 2, generator=generator) * 2 - 1) * w  # (batch, 4, 2)
        self.position = spawn[:, :2].clone()  # (batch, 2 agents, 2): seeker, observer
        self.velocity = torch.zeros(batch, 2, 2)
        self.landmarks = spawn[:, 2:].clone()  # (batch, 2, 2)
        probs = self.cfg.target_probs
        self.target_index = torch.multinomial(probs, batch, replacement=True, generator=generator)
        self.target = self.landmarks[torch.arange(batch), self.target_index]  # (batch, 2)
        self.messages = torch.zeros(batch, 2, self.cfg.c)  # delivered to seeker, observer
        return self._observations()

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        """Exchange messages, move both particles, pay -distance(seeker, target) / horizon."""
        if self._generator is None:
            raise RuntimeError("call reset() before step()")
        batch, c = self.position.shape[0], self.cfg.c
        _check_actions(actions, self.agents, batch)
        to_seeker = self.channel.deliver(actions[1][:, :c], self._generator)
        to_observer = self.channel.deliver(actions[0][:, :c], self._generator)
        self.messages = torch.stack([to_seeker, to_observer], dim=1)  # (batch, 2, c)
        force = torch.stack([actions[0][:, c:], actions[1][:, c:]], dim=1)  # (batch, 2, 2)
        flat_pos, flat_vel = self.cfg.physics.step(
            self.position.reshape(-1, 2), self.velocity.reshape(-1, 2), force.reshape(-1, 2)
        )
        self.position, self.velocity = flat_pos.view(batch, 2, 2), flat_vel.view(batch, 2, 2)
        seeker = self.position[:, 0]
        reward = -torch.linalg.vector_norm(seeker - self.target, dim=-1) / self.horizon
        self._t += 1
        return self._observations(), reward, self._t >= self.horizon

    def _observations(self) -> list[torch.Tensor]:
        scale, speed = self.cfg.half_width, self.cfg.physics.terminal_speed
        target_id = torch.nn.functional.one_hot(self.target_index, 2).float()  # (batch, 2)
        seeker = torch.cat(
            [
                self.position[:, 0] / scale,
                self.velocity[:, 0] / speed,
                target_id,
                self.messages[:, 0],
            ],
            dim=-1,
        )  # (batch, 6 + c)
        observer = torch.cat(
            [
                self.landmarks.flatten(1) / scale,
                self.position[:, 1] / scale,
                self.velocity[:, 1] / speed,
                self.messages[:, 1],
            ],
            dim=-1,
        )  # (batch, 8 + c)
        return [seeker, observer]


ParticleWorld = TargetWorld | UniformWorld


def make_world(cfg: ParticleConfig, channel_noise: bool = True) -> ParticleWorld:
    """The world ``cfg.world`` names; ``channel_noise=False`` for evaluation."""
    if cfg.world == "uniform":
        return UniformWorld(cfg, channel_noise)
    return TargetWorld(cfg, channel_noise)


def _check_actions(actions: list[torch.Tensor], agents: tuple[AgentSpec, ...], batch: int) -> None:
    if len(actions) != len(agents):
        raise ValueError(f"expected {len(agents)} actions (one per agent), got {len(actions)}")
    for action, spec in zip(actions, agents, strict=True):
        if tuple(action.shape) != (batch, spec.total_action_dim):
            raise ValueError(
                f"{spec.name} action must be ({batch}, {spec.total_action_dim}), "
                f"got {tuple(action.shape)}"
            )
