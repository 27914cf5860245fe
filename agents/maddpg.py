"""MADDPG (Lowe et al., 2017): decentralised actors, one centralised critic per agent.

The one trainer for every game that implements :class:`agents.envs.base.Env`. Usage::

    env = SomeEnv(...)
    actors = [nets.Actor(spec.obs_dim, head, spec.action_dim, spec.action_kind) for ...]
    generator = torch.Generator().manual_seed(0)
    result = maddpg.train(env, actors, MADDPGConfig(episodes=2000), generator)
    result.rewards   # mean episode return of each rollout round

Each round rolls out ``episodes_per_update`` episodes at once (the env is vectorised),
stores every timestep of every episode in the replay buffer as one transition, and then
runs ``updates_per_round`` gradient updates for every agent:

* critic i: ``Q_i(o_1..o_N, a_1..a_N) -> r + gamma * (1 - done) * Q'_i(o', mu'_1(o'_1)..)``
  with target actors acting greedily (argmax for one-hot outputs), or, with
  ``critic_target="monte-carlo"``, to the episode's observed discounted return-to-go;
* actor i: ``-Q_i(o, a_1..mu_i(o_i)..a_N)`` with agent i's action re-sampled through its
  straight-through Gumbel-softmax (or tanh) and the others' taken from the buffer (or,
  with ``others_actions="policy"``, from their current greedy policies), plus
  a small penalty on raw outputs and any extra loss the caller's hook returns (e.g. the
  supervised grounding loss);
* targets: soft updates ``theta' <- tau * theta + (1 - tau) * theta'``.

Defaults are the paper's human-agent settings; agent-only worlds override ``tau=0.01``
and their episode counts.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal

import torch
from pydantic import Field
from torch import nn
from torch.nn import functional as F

from agents import comm
from agents.config import settings
from agents.envs.base import Env
from agents.nets import Actor, Critic

log = logging.getLogger(__name__)

ExtraLoss = Callable[[int, Actor, torch.Generator], torch.Tensor | None]
"""``hook(agent_index, actor, generator) -> loss or None``, added to that agent's policy loss."""


def combine(*hooks: ExtraLoss) -> ExtraLoss:
    """One ``extra_loss`` adding up every hook's loss for an agent (None when none has one)."""

    def extra(index: int, actor: Actor, generator: torch.Generator) -> torch.Tensor | None:
        losses = [loss for h in hooks if (loss := h(index, actor, generator)) is not None]
        return torch.stack(losses).sum() if losses else None

    return extra


RoundCallback = Callable[[int, float], None]
"""``callback(round_index, mean_episode_return)`` after every rollout round."""


CriticTarget = Literal["td", "monte-carlo"]
OthersActions = Literal["buffer", "policy"]
Exploration = Literal["gaussian", "ou"]
OU_THETA, OU_SIGMA = 0.15, 0.2
"""maddpg-pytorch's OUNoise: mean reversion and step std of the unscaled process."""


@settings
class MADDPGConfig:
    """MADDPG settings; defaults are the paper's human-agent reference-game values."""

    episodes: Annotated[int, Field(ge=1)] = 20_000
    """Training episodes in total."""
    episodes_per_update: Annotated[int, Field(ge=1)] = 50
    """Episodes rolled out (in parallel) between updates."""
    batch_size: Annotated[int, Field(ge=1)] = 1024
    """Transitions sampled from the replay buffer per update."""
    buffer_size: Annotated[int, Field(ge=1)] = 10_000
    """Replay buffer capacity, in transitions (one per agent-step of one episode)."""
    tau: Annotated[float, Field(gt=0, le=1)] = 1e-4
    """Soft-update rate of the target networks (0.01 in the agent-only worlds)."""
    lr: Annotated[float, Field(gt=0)] = 0.01
    """Adam learning rate for actors and critics."""
    gamma: Annotated[float, Field(ge=0, le=1)] = 0.95
    """Discount factor."""
    updates_per_round: Annotated[int, Field(ge=1)] = 1
    """Gradient updates per agent after each rollout round."""
    grad_clip: Annotated[float, Field(gt=0)] = 0.5
    """Gradient-norm clip for every network."""
    logit_penalty: Annotated[float, Field(ge=0)] = 1e-3
    """Weight of the mean squared raw policy outputs in the policy loss."""
    exploration: Exploration = "gaussian"
    """Noise on continuous outputs during rollouts: "gaussian", drawn afresh every step;
    "ou", an Ornstein-Uhlenbeck process per episode and output (theta 0.15, sigma 0.2,
    starting at 0), as maddpg-pytorch's OUNoise: correlated over about 7 steps, so a
    particle it pushes actually travels."""
    exploration_noise: Annotated[float, Field(ge=0)] = 0.1
    """Scale of that noise at the start (the std, for "gaussian")."""
    exploration_noise_final: Annotated[float, Field(ge=0)] | None = None
    """Scale after ``exploration_decay_episodes``, reached linearly (maddpg-pytorch: 0.3 to
    0 over 25,000 episodes); None keeps ``exploration_noise`` throughout."""
    exploration_decay_episodes: Annotated[int, Field(ge=1)] = 25_000
    """Episodes over which the scale goes from ``exploration_noise`` to the final one."""
    critic_target: CriticTarget = "td"
    """"td": r + gamma * Q'(o', mu'(o')), the classic target through the target networks;
    "monte-carlo": the observed discounted return-to-go of the episode, which needs no
    bootstrapping (short episodes such as the two-step reference game)."""
    others_actions: OthersActions = "buffer"
    """The other agents' actions in agent i's actor update: "buffer", those of the sampled
    transitions (Lowe et al.'s Algorithm 1); "policy", the other agents' current greedy
    policies on the sampled observations, as maddpg-pytorch (which the paper builds on)
    does. The particle worlds use "policy" (docs/results.md, issue 20)."""

    critic_norm_in: bool = False
    """Batch-normalize each critic's input, as maddpg-pytorch does (its actors' inputs too:
    ``nets.Actor(norm_in=True)``, chosen where the actors are made)."""

    @property
    def rounds(self) -> int:
        """Rollout rounds: ceil(episodes / episodes_per_update)."""
        return -(-self.episodes // self.episodes_per_update)

    def noise_scale(self, episodes_done: int) -> float:
        """The exploration scale for episodes starting after ``episodes_done``."""
        final = self.exploration_noise_final
        if final is None:
            return self.exploration_noise
        left = max(0.0, 1.0 - episodes_done / self.exploration_decay_episodes)
        return final + (self.exploration_noise - final) * left


@dataclass
class TrainResult:
    """What :func:`train` returns; the actors are trained in place and returned too."""

    actors: list[Actor]
    critics: list[Critic]
    rewards: list[float] = field(default_factory=list)
    """Mean episode return of each rollout round."""
    updates: int = 0
    """Gradient updates per agent."""
    wall_s: float = 0.0

    def final_reward(self, rounds: int = 20) -> float:
        """Mean episode return over the last ``rounds`` rollout rounds."""
        tail = self.rewards[-rounds:]
        return float(sum(tail) / len(tail)) if tail else float("nan")


class ReplayBuffer:
    """A ring buffer of transitions, stored per agent as preallocated tensors."""

    def __init__(self, capacity: int, obs_dims: Sequence[int], action_dims: Sequence[int]) -> None:
        self.capacity, self.size, self.cursor = capacity, 0, 0
        self.obs = [torch.zeros(capacity, d) for d in obs_dims]
        self.next_obs = [torch.zeros(capacity, d) for d in obs_dims]
        self.actions = [torch.zeros(capacity, d) for d in action_dims]
        self.rewards = torch.zeros(capacity)
        self.returns = torch.zeros(capacity)
        self.dones = torch.zeros(capacity)

    def add(
        self,
        obs: list[torch.Tensor],
        actions: list[torch.Tensor],
        rewards: torch.Tensor,
        next_obs: list[torch.Tensor],
        done: bool,
        returns: torch.Tensor,
    ) -> None:
        """Store a batch of transitions: lists of (batch, dim) per agent; rewards and
        discounted returns-to-go (batch,)."""
        n = rewards.shape[0]
        if n > self.capacity:
            raise ValueError(f"a batch of {n} transitions exceeds the buffer ({self.capacity})")
        index = (self.cursor + torch.arange(n)) % self.capacity
        for store, values in (
            (self.obs, obs),
            (self.next_obs, next_obs),
            (self.actions, actions),
        ):
            for tensor, value in zip(store, values):
                tensor[index] = value
        self.rewards[index] = rewards
        self.returns[index] = returns
        self.dones[index] = float(done)
        self.cursor = (self.cursor + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, generator: torch.Generator) -> Batch:
        """A uniform sample of ``batch`` transitions."""
        index = torch.randint(self.size, (batch,), generator=generator)
        return Batch(
            [t[index] for t in self.obs],
            [t[index] for t in self.actions],
            self.rewards[index],
            self.returns[index],
            [t[index] for t in self.next_obs],
            self.dones[index],
        )


@dataclass(frozen=True)
class Batch:
    """Sampled transitions; per-agent lists of (batch, dim), the rest (batch,)."""

    obs: list[torch.Tensor]
    actions: list[torch.Tensor]
    rewards: torch.Tensor
    returns: torch.Tensor
    next_obs: list[torch.Tensor]
    dones: torch.Tensor


def _continuous_mask(actor: Actor) -> torch.Tensor:
    """(comm_dim + action_dim,) True where the actor's output is continuous."""
    comm_part = torch.full((actor.comm_dim,), isinstance(actor.head, comm.ContinuousHead))
    action_part = torch.full((actor.action_dim,), actor.action_kind == "continuous")
    return torch.cat([comm_part, action_part])


def _set_training(actors: Sequence[Actor], training: bool) -> None:
    for actor in actors:
        actor.train(training)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- tau * source + (1 - tau) * target`` for every parameter."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


def check_agents(env: Env, actors: Sequence[Actor]) -> None:
    """Refuse actors that do not fit the environment's agent specs."""
    if len(actors) != len(env.agents):
        raise ValueError(f"the env has {len(env.agents)} agents, got {len(actors)} actors")
    for spec, actor in zip(env.agents, actors):
        got = (actor.obs_dim, actor.comm_dim, actor.action_dim)
        want = (spec.obs_dim, spec.comm_dim, spec.action_dim)
        if got != want:
            raise ValueError(
                f"actor for {spec.name!r} has (obs, comm, action) dims {got}, the env needs {want}"
            )


class _Learner:
    """The networks, targets and optimizers of one training run."""

    def __init__(self, actors: Sequence[Actor], cfg: MADDPGConfig) -> None:
        self.actors = list(actors)
        self.cfg = cfg
        obs_total = sum(a.obs_dim for a in actors)
        act_total = sum(a.comm_dim + a.action_dim for a in actors)
        self.critics = [Critic(obs_total + act_total, norm_in=cfg.critic_norm_in) for _ in actors]
        # Targets run only inside updates: batch statistics of any input norm, as
        # maddpg-pytorch's (its soft update, like ours, moves parameters, not statistics).
        self.target_actors = [copy.deepcopy(a).requires_grad_(False).train() for a in actors]
        self.target_critics = [copy.deepcopy(c).requires_grad_(False) for c in self.critics]
        self.actor_opts = [torch.optim.Adam(a.parameters(), lr=cfg.lr) for a in actors]
        self.critic_opts = [torch.optim.Adam(c.parameters(), lr=cfg.lr) for c in self.critics]

    def update(
        self, buffer: ReplayBuffer, generator: torch.Generator, extra_loss: ExtraLoss | None
    ) -> None:
        cfg = self.cfg
        for i in range(len(self.actors)):
            batch = buffer.sample(cfg.batch_size, generator)
            self._update_critic(i, batch)
            self._update_actor(i, batch.obs, batch.actions, generator, extra_loss)
        for target, source in zip(self.target_actors, self.actors):
            soft_update(target, source, cfg.tau)
        for target_critic, critic in zip(self.target_critics, self.critics):
            soft_update(target_critic, critic, cfg.tau)

    def _critic_target(self, i: int, batch: Batch) -> torch.Tensor:
        """(batch,) regression target of critic i."""
        if self.cfg.critic_target == "monte-carlo":
            return batch.returns
        with torch.no_grad():
            next_actions = [t(o, greedy=True) for t, o in zip(self.target_actors, batch.next_obs)]
            future = self.target_critics[i](
                torch.cat(batch.next_obs, -1), torch.cat(next_actions, -1)
            )
            return batch.rewards + self.cfg.gamma * (1.0 - batch.dones) * future

    def _update_critic(self, i: int, batch: Batch) -> None:
        target = self._critic_target(i, batch)  # (batch,)
        value = self.critics[i](torch.cat(batch.obs, -1), torch.cat(batch.actions, -1))
        loss = F.mse_loss(value, target)
        self.critic_opts[i].zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.critics[i].parameters(), self.cfg.grad_clip)
        self.critic_opts[i].step()

    def _update_actor(
        self,
        i: int,
        obs: list[torch.Tensor],
        actions: list[torch.Tensor],
        generator: torch.Generator,
        extra_loss: ExtraLoss | None,
    ) -> None:
        actor = self.actors[i]
        if self.cfg.others_actions == "policy":
            with torch.no_grad():
                actions = [
                    a if j == i else other(obs[j], greedy=True)
                    for j, (other, a) in enumerate(zip(self.actors, actions))
                ]
        out = actor.policy(obs[i], generator)
        joint = [out.action if j == i else a for j, a in enumerate(actions)]
        loss = -self.critics[i](torch.cat(obs, -1), torch.cat(joint, -1)).mean()
        for raw in (out.comm_raw, out.action_raw):
            if raw is not None:
                loss = loss + self.cfg.logit_penalty * (raw**2).mean()
        extra = extra_loss(i, actor, generator) if extra_loss is not None else None
        if extra is not None:
            loss = loss + extra
        self.actor_opts[i].zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), self.cfg.grad_clip)
        self.actor_opts[i].step()


def rollout(
    env: Env,
    actors: Sequence[Actor],
    batch: int,
    generator: torch.Generator,
    exploration_noise: float = 0.0,
    buffer: ReplayBuffer | None = None,
    greedy: bool = False,
    gamma: float = 0.95,
    exploration: Exploration = "gaussian",
) -> torch.Tensor:
    """Play ``batch`` episodes; store transitions in ``buffer`` if given.

    ``exploration_noise`` scales the ``exploration`` noise added to continuous outputs.
    Returns: (batch,) episode returns (undiscounted sums of the shared reward).
    """
    masks = [_continuous_mask(a) for a in actors]
    ou_states = [torch.zeros(batch, a.comm_dim + a.action_dim) for a in actors]
    obs = env.reset(batch, generator)
    returns = torch.zeros(batch)
    steps: list[
        tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, list[torch.Tensor], bool]
    ]
    steps = []
    done = False
    with torch.no_grad():
        while not done:
            actions = []
            for actor, o, mask, ou in zip(actors, obs, masks, ou_states):
                action = actor(o, generator, greedy=greedy)  # (batch, comm + action)
                if exploration_noise > 0 and bool(mask.any()):
                    draw = torch.randn(action.shape, generator=generator)
                    if exploration == "ou":
                        ou += OU_SIGMA * draw - OU_THETA * ou  # in place: the episode's process
                        draw = ou
                    noise = exploration_noise * draw
                    action = torch.where(mask, (action + noise).clamp(-1.0, 1.0), action)
                actions.append(action)
            next_obs, reward, done = env.step(actions)
            steps.append((obs, actions, reward, next_obs, done))
            returns += reward
            obs = next_obs
    if buffer is not None:
        to_go = torch.zeros(batch)
        for step_obs, step_actions, reward, step_next, step_done in reversed(steps):
            to_go = reward + gamma * to_go  # (batch,) discounted return from this step
            buffer.add(step_obs, step_actions, reward, step_next, step_done, to_go)
    return returns


def train(
    env: Env,
    actors: Sequence[Actor],
    cfg: MADDPGConfig,
    generator: torch.Generator,
    extra_loss: ExtraLoss | None = None,
    on_round: RoundCallback | None = None,
) -> TrainResult:
    """Train ``actors`` (one per ``env.agents``, in order) in place with MADDPG.

    Args:
        env: any environment implementing :class:`agents.envs.base.Env`.
        actors: the decentralised policies, matching ``env.agents``' dims.
        cfg: trainer settings.
        generator: the one source of randomness (rollouts, Gumbel noise, sampling).
        extra_loss: optional hook adding a loss to an agent's policy loss at every update.
        on_round: optional callback after each rollout round.

    Returns:
        The trained actors, their critics and the reward curve.
    """
    check_agents(env, actors)
    _set_training(actors, False)
    started = time.perf_counter()
    learner = _Learner(actors, cfg)
    buffer = ReplayBuffer(
        cfg.buffer_size,
        [a.obs_dim for a in actors],
        [a.comm_dim + a.action_dim for a in actors],
    )
    result = TrainResult(list(actors), learner.critics)
    for round_index in range(cfg.rounds):
        batch = min(cfg.episodes_per_update, cfg.episodes - round_index * cfg.episodes_per_update)
        scale = cfg.noise_scale(round_index * cfg.episodes_per_update)
        returns = rollout(
            env,
            actors,
            batch,
            generator,
            scale,
            buffer,
            gamma=cfg.gamma,
            exploration=cfg.exploration,
        )
        result.rewards.append(float(returns.mean()))
        if buffer.size >= cfg.batch_size:
            _set_training(actors, True)  # batch statistics of any input norm
            for _ in range(cfg.updates_per_round):
                learner.update(buffer, generator, extra_loss)
                result.updates += 1
            _set_training(actors, False)  # rollouts and callbacks: its running statistics
        if on_round is not None:
            on_round(round_index, result.rewards[-1])
    result.wall_s = time.perf_counter() - started
    log.info(
        "trained %d episodes (%d updates) in %.1fs, final reward %.3f",
        cfg.episodes,
        result.updates,
        result.wall_s,
        result.final_reward(),
    )
    return result
