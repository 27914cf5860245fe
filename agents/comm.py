"""Communication heads (channels): prototype tokens, one-hot tokens, continuous vectors.

A head turns the raw output of an agent's communication network, ``(batch, head.in_dim)``,
into the message it sends, ``(batch, c)``. Heads hold no task knowledge; the network that
feeds them lives in :mod:`agents.nets` and the game that scores them in :mod:`agents.envs`.

Prototype head (the paper's section 3.3): logits over ``z`` prototypes, a Gumbel-softmax
sample that is exactly one-hot in the forward pass and carries the soft relaxation's
gradient in the backward pass (straight-through), times a token matrix ``T`` of shape
``(z, c)``, squashed to the unit cube by a sigmoid::

    d = one_hot(argmax(g + logits))      # forward; backward uses softmax((g + logits) / temp)
    t = sigmoid(d @ T)                   # (batch, c), inside (0, 1)^c

``T`` is either learnable or fixed ("lexicon-setting"). Fixed tokens are stored as a
buffer of *pre-sigmoid* values: gradients flow through ``T`` to the logits but ``T`` is
never updated.

What "fixed to the label embeddings" means under the sigmoid: Sentence-BERT+PCA label
tokens lie roughly in [-0.5, 0.5]^3, and ``sigmoid`` of them would crowd all ten into
[0.38, 0.62]^3, where the channel noise (sigma = 0.05) confuses neighbors and a listener
learns slowly. We therefore place the embeddings in the cube with one fixed *similarity*
transform, :class:`LexiconMap` (a single scale and a shift, fitted on the ten label
tokens so that they span [0.05, 0.95] along their widest dimension), which preserves the
embedding geometry up to scale, and store ``T = logit(map(e))`` so that the emitted token
for prototype ``k`` is exactly ``map(e_k)``. The same map carries any other language
embedding (a caption, the word "animal") into the channel at evaluation time. Continuous
agents are grounded on the same map centered on 0 (``offset=0``), so both methods see
identical token geometry and spread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

EPS = 1e-20


def gumbel_noise(shape: torch.Size, generator: torch.Generator | None) -> torch.Tensor:
    """Gumbel(0, 1) samples of the given shape from an explicit generator."""
    uniform = torch.rand(shape, generator=generator)
    return -torch.log(-torch.log(uniform + EPS) + EPS)


def gumbel_softmax(
    logits: torch.Tensor,
    temperature: float,
    generator: torch.Generator | None,
    greedy: bool = False,
) -> torch.Tensor:
    """Straight-through Gumbel-softmax.

    Args:
        logits: (batch, k) unnormalized log-probabilities.
        temperature: softmax temperature of the relaxation (0.1 agent-only, 1.0 human-agent).
        generator: source of the Gumbel noise; ignored when ``greedy``.
        greedy: argmax of the logits, no noise (evaluation).

    Returns:
        (batch, k) exactly one-hot rows; the gradient is the soft sample's.
    """
    if greedy:
        index = logits.argmax(dim=-1)
        hard = F.one_hot(index, logits.shape[-1]).to(logits.dtype)
        soft = torch.softmax(logits / temperature, dim=-1)
    else:
        noisy = logits + gumbel_noise(logits.shape, generator)
        soft = torch.softmax(noisy / temperature, dim=-1)  # (batch, k)
        hard = F.one_hot(soft.argmax(dim=-1), logits.shape[-1]).to(logits.dtype)
    return hard - soft.detach() + soft  # forward: hard; backward: d soft


class PrototypeHead(nn.Module):
    """z prototypes in a c-dimensional unit cube, chosen by straight-through Gumbel-softmax.

    Args:
        z: number of prototypes (>= 1).
        c: channel dimension (>= 1).
        temperature: Gumbel-softmax temperature.
        tokens: optional (z, c) pre-sigmoid values; initial values of a learnable ``T``, or
            the fixed lexicon when ``learn_tokens`` is False.
        learn_tokens: whether ``T`` is a parameter the optimizer updates.
        generator: seeds the random initial ``T`` when ``tokens`` is None.
    """

    def __init__(
        self,
        z: int,
        c: int,
        temperature: float = 1.0,
        tokens: torch.Tensor | None = None,
        learn_tokens: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        _check_dims(z=z, c=c)
        _check_temperature(temperature)
        if tokens is None:
            if not learn_tokens:
                raise ValueError("a fixed token matrix (learn_tokens=False) needs tokens")
            tokens = torch.randn(z, c, generator=generator)
        tokens = torch.as_tensor(tokens, dtype=torch.float32).clone()
        if tuple(tokens.shape) != (z, c):
            raise ValueError(f"tokens must be (z, c) = ({z}, {c}), got {tuple(tokens.shape)}")
        self.in_dim, self.out_dim, self.temperature = z, c, temperature
        self.learn_tokens = learn_tokens
        if learn_tokens:
            self.tokens = nn.Parameter(tokens)  # (z, c), pre-sigmoid
        else:
            self.register_buffer("tokens", tokens)  # (z, c), pre-sigmoid, never updated

    def choose(
        self, logits: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        """(batch, z) logits -> (batch, z) one-hot prototype choice (straight-through)."""
        _check_width(logits, self.in_dim, "logits")
        return gumbel_softmax(logits, self.temperature, generator, greedy)

    def forward(
        self, logits: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        """(batch, z) logits -> (batch, c) tokens inside the unit cube."""
        choice = self.choose(logits, generator, greedy)  # (batch, z)
        return torch.sigmoid(choice @ self.tokens)  # (batch, c)

    def vocabulary(self) -> torch.Tensor:
        """The z tokens the head can emit, (z, c) inside the unit cube."""
        return torch.sigmoid(self.tokens.detach())

    @classmethod
    def lexicon(cls, tokens: torch.Tensor, temperature: float = 1.0) -> PrototypeHead:
        """A head whose fixed tokens are exactly ``tokens`` (z, c), which must lie in (0, 1)."""
        tokens = torch.as_tensor(tokens, dtype=torch.float32)
        if tokens.dim() != 2 or not bool(((tokens > 0) & (tokens < 1)).all()):
            raise ValueError("lexicon tokens must be a (z, c) matrix strictly inside (0, 1)")
        return cls(
            tokens.shape[0],
            tokens.shape[1],
            temperature,
            tokens=torch.logit(tokens),
            learn_tokens=False,
        )


@dataclass(frozen=True)
class LexiconMap:
    """A fixed similarity transform from language embeddings into a channel's range.

    ``map(e) = offset + scale * (e - center)``; fitted once on the ten label tokens.
    """

    center: tuple[float, ...]
    """(c,) midpoint of the label tokens' bounding box."""
    scale: float
    """One scale for every dimension (so distances keep their ratios)."""
    offset: float
    """0.5 for the prototype unit cube, 0.0 for the continuous (-1, 1) range."""

    @classmethod
    def fit(cls, label_tokens: np.ndarray, offset: float, span: float = 0.9) -> LexiconMap:
        """Fit on (k, c) label tokens so their widest dimension spans ``span``."""
        tokens = np.asarray(label_tokens, dtype=np.float64)
        if tokens.ndim != 2 or len(tokens) < 2:
            raise ValueError(f"label tokens must be (k >= 2, c), got {tokens.shape}")
        low, high = tokens.min(axis=0), tokens.max(axis=0)
        width = float((high - low).max())
        if width <= 0:
            raise ValueError("label tokens are all identical; nothing to map")
        center = tuple(float(v) for v in (low + high) / 2)
        return cls(center=center, scale=span / width, offset=offset)

    def __call__(self, embeddings: np.ndarray) -> np.ndarray:
        """(n, c) embeddings -> (n, c) messages (clipped to the channel's range)."""
        e = np.asarray(embeddings, dtype=np.float32)
        if e.ndim != 2 or e.shape[1] != len(self.center):
            raise ValueError(f"embeddings must be (n, {len(self.center)}), got {e.shape}")
        mapped = self.offset + self.scale * (e - np.asarray(self.center, dtype=np.float32))
        low, high = (1e-3, 1 - 1e-3) if self.offset > 0 else (-0.999, 0.999)
        return np.clip(mapped, low, high).astype(np.float32)


class OneHotHead(nn.Module):
    """c one-hot tokens chosen by straight-through Gumbel-softmax (the one-hot baseline)."""

    def __init__(self, c: int, temperature: float = 1.0) -> None:
        super().__init__()
        _check_dims(c=c)
        _check_temperature(temperature)
        self.in_dim = self.out_dim = c
        self.temperature = temperature

    def forward(
        self, logits: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        """(batch, c) logits -> (batch, c) one-hot tokens."""
        _check_width(logits, self.in_dim, "logits")
        return gumbel_softmax(logits, self.temperature, generator, greedy)


class ContinuousHead(nn.Module):
    """Real-valued messages bounded to (-1, 1) by tanh (the continuous baseline)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        _check_dims(c=c)
        self.in_dim = self.out_dim = c

    def forward(
        self, raw: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        """(batch, c) raw outputs -> (batch, c) messages in (-1, 1); deterministic."""
        _check_width(raw, self.in_dim, "raw outputs")
        return torch.tanh(raw)


def _check_dims(**dims: int) -> None:
    for name, value in dims.items():
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def _check_temperature(temperature: float) -> None:
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature!r}")


def _check_width(x: torch.Tensor, width: int, what: str) -> None:
    if x.dim() != 2 or x.shape[1] != width:
        raise ValueError(f"{what} must be (batch, {width}), got {tuple(x.shape)}")
