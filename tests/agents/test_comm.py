"""Communication heads: straight-through one-hot, gradients, fixed lexicons, ranges."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import comm
from agents.nets import Actor


def _logits(batch: int = 64, z: int = 10, seed: int = 0) -> torch.Tensor:
    return torch.randn(batch, z, generator=torch.Generator().manual_seed(seed)) * 3


def test_gumbel_softmax_forward_is_exactly_one_hot() -> None:
    sample = comm.gumbel_softmax(_logits(), 1.0, torch.Generator().manual_seed(1))
    assert set(sample.unique().tolist()) == {0.0, 1.0}
    assert torch.equal(sample.sum(dim=1), torch.ones(64))


def test_prototype_gradients_reach_logits_and_learnable_tokens() -> None:
    head = comm.PrototypeHead(10, 3, temperature=1.0, generator=torch.Generator().manual_seed(0))
    logits = _logits().requires_grad_(True)
    tokens = head(logits, torch.Generator().manual_seed(2))
    (tokens * torch.linspace(-1, 1, 3)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    assert head.tokens.grad is not None and head.tokens.grad.abs().sum() > 0


def test_prototype_emits_one_of_its_tokens() -> None:
    head = comm.PrototypeHead(10, 3, generator=torch.Generator().manual_seed(0))
    tokens = head(_logits(), torch.Generator().manual_seed(3))
    vocabulary = head.vocabulary()
    # cdist's default matrix-product formula loses ~sqrt(eps) = 2e-4 at distance 0.
    exact = "donot_use_mm_for_euclid_dist"
    distances = torch.cdist(tokens.detach(), vocabulary, compute_mode=exact)  # (batch, z)
    assert torch.allclose(distances.min(dim=1).values, torch.zeros(64), atol=1e-6)


def test_fixed_tokens_are_bit_identical_after_training() -> None:
    lexicon = torch.rand(10, 3, generator=torch.Generator().manual_seed(0)) * 0.9 + 0.05
    head = comm.PrototypeHead.lexicon(lexicon)
    before = head.tokens.clone()
    actor = Actor(10, head)
    optimizer = torch.optim.Adam(actor.parameters(), lr=0.1)
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(32, 10, generator=generator)
    for _ in range(20):
        loss = ((actor(x, generator) - 0.5) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert torch.equal(head.tokens, before)
    assert "tokens" not in dict(actor.named_parameters())
    assert torch.allclose(head.vocabulary(), lexicon, atol=1e-6)  # emits exactly the lexicon


def test_fixed_tokens_still_pass_gradients_to_logits() -> None:
    head = comm.PrototypeHead.lexicon(torch.full((4, 2), 0.5) + torch.arange(4)[:, None] * 0.1)
    logits = _logits(8, 4).requires_grad_(True)
    head(logits, torch.Generator().manual_seed(0)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_tokens_stay_inside_the_unit_cube() -> None:
    head = comm.PrototypeHead(10, 3, tokens=torch.randn(10, 3) * 50)
    tokens = head(_logits() * 10, torch.Generator().manual_seed(0))
    assert bool(((tokens >= 0) & (tokens <= 1)).all())


def test_greedy_mode_is_the_argmax_without_noise() -> None:
    head = comm.OneHotHead(10)
    logits = _logits()
    first = head(logits, torch.Generator().manual_seed(0), greedy=True)
    second = head(logits, torch.Generator().manual_seed(99), greedy=True)
    assert torch.equal(first, second)
    assert torch.equal(first.argmax(dim=1), logits.argmax(dim=1))


def test_continuous_head_is_bounded_by_tanh() -> None:
    out = comm.ContinuousHead(3)(torch.randn(100, 3) * 100)
    assert bool((out.abs() <= 1).all())


@pytest.mark.parametrize("z", [0, -1])
def test_z_below_one_is_refused(z: int) -> None:
    with pytest.raises(ValueError, match="z must be an integer >= 1"):
        comm.PrototypeHead(z, 3)


def test_bad_temperature_and_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="temperature"):
        comm.OneHotHead(3, temperature=0.0)
    with pytest.raises(ValueError, match=r"logits must be \(batch, 10\)"):
        comm.PrototypeHead(10, 3)(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="inside"):
        comm.PrototypeHead.lexicon(torch.ones(10, 3))


def test_lexicon_map_keeps_the_geometry_and_fills_the_cube() -> None:
    rng = np.random.default_rng(0)
    labels = rng.normal(size=(10, 3)).astype(np.float32) * 0.3
    mapping = comm.LexiconMap.fit(labels, offset=0.5)
    mapped = mapping(labels)
    assert mapped.min() >= 0.05 - 1e-6 and mapped.max() <= 0.95 + 1e-6
    widest = (mapped.max(axis=0) - mapped.min(axis=0)).max()
    assert widest == pytest.approx(0.9, abs=1e-5)
    before = np.linalg.norm(labels[0] - labels[1]) / np.linalg.norm(labels[2] - labels[3])
    after = np.linalg.norm(mapped[0] - mapped[1]) / np.linalg.norm(mapped[2] - mapped[3])
    assert after == pytest.approx(before, rel=1e-4)
    centered = comm.LexiconMap.fit(labels, offset=0.0)(labels)
    assert np.allclose(centered + 0.5, mapped, atol=1e-6)
