"""Noisy-channel decision theory: the reference game of section 3.2 and its appendix.

A speaker emits token ``T[i]`` (row ``i`` of a ``(z, c)`` matrix in the unit cube) with
prior probability ``P[i]``; the listener observes ``m = T[i] + sigma * eps`` with
``eps ~ N(0, I_c)`` and, being Bayes-optimal, picks
``argmax_j sum_k P(k | m) R[k, j]``; the team earns ``R[i, j]``.

``sigma`` is the noise's **standard deviation**. The paper writes "Sigma = sigma I",
which reads as a variance, but only the standard-deviation reading reproduces the
appendix's numbers: at sigma = 0.5 one-hot scores 0.912 / 0.920 and the alternative
tokens 0.961 / 0.956 (paper: 0.91 / 0.92 vs 0.96), while a variance of 0.5 gives
0.833 / 0.840 vs 0.899 / 0.888.

Three ways to get the expected reward of a game:

* :func:`monte_carlo` — any game, with a standard error;
* :func:`exact_expected_reward` — a closed form for z = 2, a numerical integral over
  the tokens' affine span when it has dimension <= 2 (e.g. any z = 3 game);
* :func:`optimize` — projected gradient ascent on T through a smooth surrogate (a
  softmax over the Bayes listener's expected rewards, with reparameterized noise).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import torch
from pydantic import Field, StrictInt, model_validator
from scipy.special import ndtr

from agents.config import build, settings
from agents.errors import ConfigError

log = logging.getLogger(__name__)

PROB_TOLERANCE = 1e-6
"""How far a prior's sum may stray from 1."""
CHUNK = 65536
"""Monte Carlo trials evaluated per vectorized chunk (bounds memory)."""
MAX_GRID_POINTS = 250_000
"""Largest grid :func:`exact_expected_reward` integrates on."""


@dataclass(frozen=True)
class Game:
    """One noisy-channel reference game; validated on construction.

    Example:
        >>> game = Game.create(np.eye(3), sigma=0.5)
        >>> game.z, game.c
        (3, 3)
    """

    tokens: np.ndarray
    """T, shape (z, c), every entry in [0, 1]."""
    prior: np.ndarray
    """P, shape (z,), non-negative, sums to 1."""
    reward: np.ndarray
    """R, shape (z, z): R[i, j] is the reward when i was sent and j chosen."""
    sigma: float
    """Standard deviation of the channel's additive Gaussian noise, > 0."""

    @classmethod
    def create(
        cls,
        tokens: Any,
        prior: Any | None = None,
        reward: Any | None = None,
        sigma: float = 0.5,
    ) -> Game:
        """Build a game from nested lists or arrays; prior defaults to uniform, R to I.

        Raises:
            ValueError: with what was wrong and what was expected.
        """
        t = _as_matrix(tokens, "tokens")
        z = t.shape[0]
        p = np.full(z, 1.0 / z) if prior is None else _as_vector(prior, "prior")
        r = np.eye(z) if reward is None else _as_matrix(reward, "reward")
        return cls(tokens=t, prior=p, reward=r, sigma=float(sigma))

    def __post_init__(self) -> None:
        z = self.tokens.shape[0]
        if self.tokens.ndim != 2 or z < 1 or self.tokens.shape[1] < 1:
            raise ValueError(f"tokens must be a (z, c) matrix, got shape {self.tokens.shape}")
        if not np.all(np.isfinite(self.tokens)):
            raise ValueError("tokens must be finite numbers")
        if self.tokens.min() < 0.0 or self.tokens.max() > 1.0:
            bad = np.argwhere((self.tokens < 0.0) | (self.tokens > 1.0))[0]
            raise ValueError(
                f"tokens must lie in the unit cube [0, 1]^c; T[{bad[0]}][{bad[1]}] = "
                f"{self.tokens[bad[0], bad[1]]:g}"
            )
        if self.prior.shape != (z,):
            raise ValueError(f"prior must have one entry per token ({z}), got {self.prior.shape}")
        if not np.all(np.isfinite(self.prior)) or self.prior.min() < 0.0:
            raise ValueError("prior must be non-negative probabilities")
        if abs(self.prior.sum() - 1.0) > PROB_TOLERANCE:
            raise ValueError(f"prior must sum to 1, got {self.prior.sum():.6g}")
        if self.reward.shape != (z, z):
            raise ValueError(f"reward must be ({z}, {z}) for {z} tokens, got {self.reward.shape}")
        if not np.all(np.isfinite(self.reward)):
            raise ValueError("reward must be finite numbers")
        if not (math.isfinite(self.sigma) and self.sigma > 0.0):
            raise ValueError(f"sigma must be a positive number, got {self.sigma}")

    @property
    def z(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def c(self) -> int:
        return int(self.tokens.shape[1])


def _as_matrix(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{name} must be a matrix of numbers (a list of equal-length rows)"
        ) from exc
    if array.ndim != 2:
        raise ValueError(f"{name} must be a matrix (a list of rows), got {array.ndim} dimension(s)")
    return array


def _as_vector(value: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a list of numbers") from exc
    if array.ndim != 1:
        raise ValueError(f"{name} must be a list of numbers, got {array.ndim} dimension(s)")
    return array


def bayes_choices(game: Game, messages: np.ndarray) -> np.ndarray:
    """The rational listener's choice for each message.

    Args:
        messages: shape (n, c).

    Returns:
        choices, shape (n,), int: ``argmax_j sum_k P(k | m) R[k, j]`` (ties: lowest j).
    """
    return _choices(game.tokens, game.prior, game.reward, game.sigma, messages)


def _choices(
    tokens: np.ndarray, prior: np.ndarray, reward: np.ndarray, sigma: float, messages: np.ndarray
) -> np.ndarray:
    """Bayes choices (n,) for messages (n, d) and tokens (z, d) in any coordinates."""
    sq = ((messages[:, None, :] - tokens[None, :, :]) ** 2).sum(axis=-1)  # (n, z)
    with np.errstate(divide="ignore"):
        log_post = -sq / (2.0 * sigma**2) + np.log(prior)[None, :]  # (n, z), unnormalized
    post = np.exp(log_post - log_post.max(axis=1, keepdims=True))
    post /= post.sum(axis=1, keepdims=True)
    return np.argmax(post @ reward, axis=1)  # (n,)


@dataclass(frozen=True)
class Estimate:
    """A Monte Carlo mean with its standard error."""

    expected_reward: float
    stderr: float
    trials: int


def monte_carlo(game: Game, trials: int, generator: np.random.Generator) -> Estimate:
    """Expected reward by simulation: sample i ~ P, m = T[i] + sigma * eps, listen, score.

    Example:
        >>> est = monte_carlo(Game.create(np.eye(3)), 1000, np.random.default_rng(0))
        >>> 0.8 < est.expected_reward < 1.0
        True
    """
    if trials < 2:
        raise ValueError(f"trials must be at least 2, got {trials}")
    total = 0.0
    total_sq = 0.0
    done = 0
    while done < trials:
        n = min(CHUNK, trials - done)
        sent = generator.choice(game.z, size=n, p=game.prior)  # (n,)
        messages = game.tokens[sent] + game.sigma * generator.standard_normal((n, game.c))
        rewards = game.reward[sent, bayes_choices(game, messages)]  # (n,)
        total += float(rewards.sum())
        total_sq += float((rewards**2).sum())
        done += n
    mean = total / trials
    var = max(total_sq / trials - mean**2, 0.0) * trials / (trials - 1)
    return Estimate(expected_reward=mean, stderr=math.sqrt(var / trials), trials=trials)


def exact_expected_reward(game: Game, grid_step: float = 0.01) -> float:
    """Expected reward without sampling, where feasible.

    z = 2 (or all tokens identical) has a closed form; otherwise the noise is projected
    onto the tokens' affine span (noise orthogonal to it leaves the posterior unchanged)
    and, if that span has dimension <= 2, integrated on a midpoint grid of ``grid_step``
    noise standard deviations (coarser if needed to stay under ``MAX_GRID_POINTS``) out
    to 7 of them beyond the tokens.

    Raises:
        ValueError: if the span has dimension > 2 (use :func:`monte_carlo`).
    """
    basis = _affine_basis(game.tokens)
    if basis.shape[1] == 0:
        return _constant_choice_value(game)
    if game.z == 2:
        return _closed_form_two(game)
    if basis.shape[1] > 2:
        raise ValueError(
            f"no exact value: the tokens span {basis.shape[1]} dimensions (at most 2 are "
            "integrated); use Monte Carlo (`protocomm theory simulate`)"
        )
    return _grid_integral(game, basis, grid_step)


def has_exact_value(game: Game) -> bool:
    """Whether :func:`exact_expected_reward` can compute this game."""
    return game.z == 2 or _affine_basis(game.tokens).shape[1] <= 2


def _affine_basis(tokens: np.ndarray) -> np.ndarray:
    """Orthonormal basis, shape (c, r), of span{T[k] - T[0]}."""
    diffs = tokens - tokens[0]  # (z, c)
    if diffs.shape[0] < 2:
        return np.zeros((tokens.shape[1], 0))
    _, s, vt = np.linalg.svd(diffs, full_matrices=False)
    rank = int((s > 1e-9 * max(1.0, s.max(initial=0.0))).sum())
    return vt[:rank].T


def _constant_choice_value(game: Game) -> float:
    """All tokens equal: the listener learns nothing and picks the best j under P."""
    scores = game.prior @ game.reward  # (z,)
    return float(scores[int(np.argmax(scores))])


def _closed_form_two(game: Game) -> float:
    """z = 2: the choice depends on the message's projection u on the tokens' line.

    With d = |T0 - T1| and u = (m - T1) . (T0 - T1) / d, u ~ N(d, s^2) when 0 is sent and
    N(0, s^2) when 1 is; the log posterior ratio is log(P0/P1) + d (u - d/2) / s^2, and
    j = 0 wins iff P(0|m) a >= P(1|m) b with a = R00 - R01, b = R11 - R10.
    """
    (p0, p1), r, s = game.prior, game.reward, game.sigma
    d = float(np.linalg.norm(game.tokens[0] - game.tokens[1]))
    a, b = r[0, 0] - r[0, 1], r[1, 1] - r[1, 0]
    # P(choose 0 | sent i) as a function of the rule "u >= tau" / "u <= tau" / always / never.
    if p0 == 0.0 or p1 == 0.0:
        return _constant_choice_value(game)
    log_ratio = math.log(p0 / p1)
    if a > 0 and b > 0:
        tau = d / 2 + s**2 / d * (math.log(b / a) - log_ratio)
        c0 = (ndtr((d - tau) / s), ndtr((0 - tau) / s))  # u >= tau
    elif a < 0 and b < 0:
        tau = d / 2 + s**2 / d * (math.log(b / a) - log_ratio)
        c0 = (ndtr((tau - d) / s), ndtr((tau - 0) / s))  # u <= tau
    elif a >= 0 and b <= 0:
        c0 = (1.0, 1.0)  # post0 * a >= post1 * b for every message (ties go to 0)
    else:
        c0 = (0.0, 0.0)
    value = p0 * (c0[0] * r[0, 0] + (1 - c0[0]) * r[0, 1])
    value += p1 * (c0[1] * r[1, 0] + (1 - c0[1]) * r[1, 1])
    return float(value)


def _grid_integral(game: Game, basis: np.ndarray, grid_step: float) -> float:
    """Integrate over the r <= 2 dimensional span on a midpoint grid."""
    coords = (game.tokens - game.tokens[0]) @ basis  # (z, r)
    r = basis.shape[1]
    lo, hi = coords.min(axis=0) - 7 * game.sigma, coords.max(axis=0) + 7 * game.sigma
    # A step of grid_step sigmas, coarsened if needed to keep the grid under MAX_GRID_POINTS.
    h = max(grid_step * game.sigma, float(np.prod(hi - lo)) ** (1 / r) / MAX_GRID_POINTS ** (1 / r))
    axes = [lo[k] + h * (np.arange(int(math.ceil((hi[k] - lo[k]) / h))) + 0.5) for k in range(r)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, r)  # (g, r)
    value = 0.0
    for start in range(0, points.shape[0], CHUNK):
        chunk = points[start : start + CHUNK]  # (n, r)
        choices = _choices(coords, game.prior, game.reward, game.sigma, chunk)  # (n,)
        sq = ((chunk[:, None, :] - coords[None, :, :]) ** 2).sum(axis=-1)  # (n, z)
        density = np.exp(-sq / (2 * game.sigma**2)) / (2 * math.pi * game.sigma**2) ** (r / 2)
        weights = density * game.prior[None, :] * h**r  # (n, z): P(i) p(m | i) dm
        value += float((weights * game.reward[:, choices].T).sum())
    return value


def one_hot(z: int) -> np.ndarray:
    """The identity tokens, shape (z, z)."""
    return np.eye(z)


# --- optimization ---------------------------------------------------------------------


@settings
class OptimizeConfig:
    """Projected gradient ascent on T through a softmax-listener surrogate."""

    steps: Annotated[int, Field(ge=0)] = 300
    """Adam steps."""
    lr: Annotated[float, Field(gt=0)] = 0.02
    """Adam learning rate on T (entries live in [0, 1])."""
    samples: Annotated[int, Field(ge=1)] = 1024
    """Noise samples per token per step (reparameterized, redrawn every step)."""
    temperature: Annotated[float, Field(gt=0)] = 0.05
    """Softmax temperature over the listener's expected rewards (towards 0: the Bayes
    listener)."""
    eval_every: Annotated[int, Field(ge=1)] = 20
    """Steps between checkpoints scored with the hard Bayes listener."""
    eval_samples: Annotated[int, Field(ge=1)] = 8192
    """Noise samples per token for checkpoint scores (common to all checkpoints)."""


@dataclass(frozen=True)
class OptimizeResult:
    """The best tokens found and the scores along the way."""

    tokens: np.ndarray
    """Best checkpoint, shape (z, c)."""
    initial_tokens: np.ndarray
    """Where the ascent started, shape (z, c)."""
    initial_score: float
    """Checkpoint score of the start (hard Bayes listener, common noise)."""
    best_score: float
    """Checkpoint score of the best tokens (>= initial_score by construction)."""
    history: list[tuple[int, float]] = field(default_factory=list)
    """(step, checkpoint score) pairs."""


def surrogate_reward(
    tokens: torch.Tensor,
    prior: torch.Tensor,
    reward: torch.Tensor,
    sigma: float,
    noise: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """Differentiable expected reward of a softmax listener.

    Every token i is sent with weight P[i] through the same noise draws; the listener
    chooses j with probability softmax_j(sum_k P(k|m) R[k, j] / temperature).

    Args:
        tokens: (z, c). prior: (z,). reward: (z, z). noise: (n, c), standard normal.

    Returns:
        scalar tensor, the expected reward.
    """
    messages = tokens[:, None, :] + sigma * noise[None, :, :]  # (z, n, c)
    sq = ((messages[:, :, None, :] - tokens[None, None, :, :]) ** 2).sum(-1)  # (z, n, z)
    log_post = torch.log_softmax(-sq / (2 * sigma**2) + torch.log(prior), dim=-1)
    scores = log_post.exp() @ reward  # (z, n, z): expected reward of each choice
    choice = torch.softmax(scores / temperature, dim=-1)  # (z, n, z)
    earned = (choice * reward[:, None, :]).sum(-1).mean(-1)  # (z,)
    return (prior * earned).sum()


def checkpoint_score(game: Game, noise: np.ndarray) -> float:
    """Bayes-listener reward with every token sent through the same noise (n, c)."""
    value = 0.0
    for i in range(game.z):
        if game.prior[i] == 0.0:
            continue
        choices = bayes_choices(game, game.tokens[i] + game.sigma * noise)
        value += game.prior[i] * float(game.reward[i, choices].mean())
    return value


def surrogate_gradient(game: Game, samples: int, temperature: float, seed: int) -> np.ndarray:
    """d(surrogate)/dT at the game's tokens, shape (z, c), from ``samples`` noise draws.

    At a constrained local maximum (KKT point) every entry at 1 has gradient >= 0 and
    every entry at 0 has gradient <= 0.
    """
    generator = torch.Generator().manual_seed(seed)
    tokens = torch.tensor(game.tokens, requires_grad=True)
    noise = torch.randn(samples, game.c, generator=generator, dtype=torch.float64)
    value = surrogate_reward(
        tokens,
        torch.tensor(game.prior),
        torch.tensor(game.reward),
        game.sigma,
        noise,
        temperature,
    )
    value.backward()
    assert tokens.grad is not None
    return tokens.grad.numpy().copy()


def optimize(game: Game, config: OptimizeConfig, seed: int) -> OptimizeResult:
    """Projected gradient ascent on T, starting from ``game.tokens``.

    Each step redraws reparameterized noise, ascends the surrogate with Adam and clips
    T back into the unit cube. Every ``eval_every`` steps the tokens are scored with the
    hard Bayes listener on a fixed noise sample; the best checkpoint (the start
    included) is returned, so the score never decreases.
    """
    generator = torch.Generator().manual_seed(seed)
    eval_noise = np.random.default_rng(seed).standard_normal((config.eval_samples, game.c))
    prior = torch.tensor(game.prior)
    reward = torch.tensor(game.reward)
    tokens = torch.tensor(game.tokens, requires_grad=True)  # (z, c)
    optimizer = torch.optim.Adam([tokens], lr=config.lr)
    best_tokens = game.tokens.copy()
    best = initial = checkpoint_score(game, eval_noise)
    history = [(0, initial)]
    for step in range(1, config.steps + 1):
        noise = torch.randn(config.samples, game.c, generator=generator, dtype=torch.float64)
        loss = -surrogate_reward(tokens, prior, reward, game.sigma, noise, config.temperature)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            tokens.clamp_(0.0, 1.0)
        if step % config.eval_every == 0 or step == config.steps:
            current = tokens.detach().numpy().copy()
            score = checkpoint_score(Game(current, game.prior, game.reward, game.sigma), eval_noise)
            history.append((step, score))
            log.info("step %d surrogate %.4f checkpoint %.4f", step, -loss.item(), score)
            if score > best:
                best, best_tokens = score, current
    return OptimizeResult(
        tokens=best_tokens,
        initial_tokens=game.tokens.copy(),
        initial_score=initial,
        best_score=best,
        history=history,
    )


# --- the appendix's counter-examples ----------------------------------------------------


@dataclass(frozen=True)
class AppendixCase:
    """One of the appendix's z = c = 3 counter-examples to one-hot optimality."""

    name: str
    prior: tuple[float, ...]
    reward: tuple[tuple[float, ...], ...]
    alternative: tuple[tuple[float, ...], ...]
    paper_one_hot: float
    paper_alternative: float


APPENDIX_SIGMA = 0.5
APPENDIX_TRIALS = 100_000
APPENDIX_CASES = (
    AppendixCase(
        name="uniform prior; non-identity reward",
        prior=(1 / 3, 1 / 3, 1 / 3),
        reward=((1, 1, 0), (1, 1, 0), (0, 0, 1)),
        alternative=((1, 1, 0), (1, 1, 0), (0, 0, 1)),
        paper_one_hot=0.91,
        paper_alternative=0.96,
    ),
    AppendixCase(
        name="non-uniform prior; identity reward",
        prior=(0.499, 0.499, 0.002),
        reward=((1, 0, 0), (0, 1, 0), (0, 0, 1)),
        alternative=((0, 0, 0), (1, 1, 1), (0.5, 0.5, 0.5)),
        paper_one_hot=0.92,
        paper_alternative=0.96,
    ),
)


Sigma = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Trials = Annotated[StrictInt, Field(ge=2)]
Seed = Annotated[StrictInt, Field(ge=0)]
Matrix = tuple[tuple[float, ...], ...]


@settings
class MonteCarloConfig:
    """The channel noise and the Monte Carlo draws that score a game."""

    sigma: Sigma = APPENDIX_SIGMA
    """Standard deviation of the channel's Gaussian noise."""
    trials: Trials = APPENDIX_TRIALS
    """Monte Carlo trials per score."""
    seed: Seed = 0
    """Seed of the Monte Carlo draws (and of optimize's noise and random start)."""


@settings
class GameSpec:
    """A game and the Monte Carlo draws that score it: the ``theory simulate`` spec.

    Example:
        >>> GameSpec(tokens=((0.0,), (1.0,)), sigma=0.3).game().z
        2
    """

    tokens: Matrix
    """T: z rows of c numbers in [0, 1]."""
    prior: tuple[float, ...] | None = None
    """P: z probabilities (None: uniform)."""
    reward: Matrix | None = None
    """R: a z-by-z matrix (None: the identity)."""
    sigma: Sigma = APPENDIX_SIGMA
    """Standard deviation of the channel's Gaussian noise."""
    trials: Trials = APPENDIX_TRIALS
    """Monte Carlo trials."""
    seed: Seed = 0
    """Seed of the Monte Carlo draws."""

    @model_validator(mode="after")
    def _is_a_game(self) -> GameSpec:
        self.game()  # Game checks shapes, the unit cube and the prior's sum
        return self

    def game(self) -> Game:
        return Game.create(self.tokens, self.prior, self.reward, self.sigma)


def evaluate(game: Game, trials: int, seed: int) -> dict[str, Any]:
    """Monte Carlo estimate plus the exact value when feasible, as a JSON-ready dict."""
    estimate = monte_carlo(game, trials, np.random.default_rng(seed))
    out: dict[str, Any] = {
        "expected_reward": round(estimate.expected_reward, 6),
        "stderr": round(estimate.stderr, 6),
    }
    if has_exact_value(game):
        out["exact"] = round(exact_expected_reward(game), 6)
    return out


def appendix_report(runs: MonteCarloConfig) -> dict[str, Any]:
    """One-hot vs the appendix's alternative tokens for both counter-examples."""
    cases = []
    for case in APPENDIX_CASES:
        row: dict[str, Any] = {"case": case.name, "prior": list(case.prior)}
        row["reward"] = [list(r) for r in case.reward]
        for label, tokens in (("one_hot", one_hot(3)), ("alternative", case.alternative)):
            game = Game.create(tokens, case.prior, case.reward, runs.sigma)
            row[label] = {
                "tokens": np.asarray(tokens).tolist(),
                **evaluate(game, runs.trials, runs.seed),
            }
        row["paper"] = {"one_hot": case.paper_one_hot, "alternative": case.paper_alternative}
        cases.append(row)
    return {
        "sigma": runs.sigma,
        "sigma_is": "standard deviation",
        "trials": runs.trials,
        "cases": cases,
    }


def parse_spec(spec: Any) -> GameSpec:
    """A ``simulate`` spec (JSON's dict) as a GameSpec; ConfigError says what is wrong."""
    if not isinstance(spec, dict):
        raise ConfigError('the spec must be a JSON object with at least a "tokens" field')
    return build(GameSpec, **spec)


def initial_tokens(init: Any, z: int, c: int, seed: int) -> np.ndarray:
    """Starting tokens, shape (z, c): "one-hot" (z <= c), "random" (uniform, seeded) or a matrix.

    Raises:
        ConfigError: for a start that does not fit z and c.
    """
    if z < 1 or c < 1:
        raise ConfigError(f"z and c must be at least 1, got z={z}, c={c}")
    if isinstance(init, str):
        if init == "one-hot":
            if z > c:
                raise ConfigError(
                    f"one-hot start needs z <= c, got z={z}, c={c}; use --init random"
                )
            return np.eye(z, c)
        if init == "random":
            return np.random.default_rng(seed).random((z, c))
        raise ConfigError(f'init must be "one-hot", "random" or a matrix, got {init!r}')
    try:
        tokens = _as_matrix(init, "init")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if tokens.shape != (z, c):
        raise ConfigError(f"init must be ({z}, {c}), got {tokens.shape}")
    return tokens


def optimize_report(
    game: Game, config: OptimizeConfig, seed: int, trials: int = APPENDIX_TRIALS
) -> dict[str, Any]:
    """Run :func:`optimize` and score start and result as in :func:`evaluate`."""
    result = optimize(game, config, seed)
    best = Game(result.tokens, game.prior, game.reward, game.sigma)
    out: dict[str, Any] = {
        "sigma": game.sigma,
        "prior": game.prior.tolist(),
        "reward": game.reward.tolist(),
        "tokens": np.round(result.tokens, 4).tolist(),
        **evaluate(best, trials, seed + 1),
        "initial": {
            "tokens": np.round(game.tokens, 4).tolist(),
            **evaluate(game, trials, seed + 1),
        },
        "steps": config.steps,
    }
    if game.z == game.c:
        out["one_hot"] = evaluate(
            Game(one_hot(game.z), game.prior, game.reward, game.sigma), trials, seed + 1
        )
    return out
