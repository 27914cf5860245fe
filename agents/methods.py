"""The reference-game methods, defined once: what each one's speaker is made of.

Both trainers (MADDPG in :mod:`agents.team`, direct in :mod:`agents.direct`), the sweeps
and the service read this table; nothing else spells a method's properties.

    proto-bert  prototype tokens fixed to the Sentence-BERT label tokens, MSE grounding
    proto-hand  prototype tokens fixed to the paper's hand-crafted label tokens
    cont-bert   continuous (tanh) messages grounded on the Sentence-BERT label tokens
    onehot      one-hot messages (c = 10) grounded on the class labels
    proto-free  learnable tokens, cross-entropy grounding of the softmax layer only
                (the human-study models: c = 2, all ten classes, sigma 0.2)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

MethodName = Literal["proto-bert", "proto-hand", "cont-bert", "onehot", "proto-free"]
Head = Literal["lexicon-prototype", "learned-prototype", "continuous", "one-hot"]
Embedder = Literal["bert", "hand"]


@dataclass(frozen=True)
class Method:
    """One row of the method table."""

    name: MethodName
    label: str
    """How result tables name it (the paper's row labels)."""
    head: Head
    """The speaker's communication head: prototypes fixed to label tokens, learnable
    prototypes, continuous messages, or one-hot messages."""
    embedder: Embedder | None
    """The language embedder whose label tokens ground it; None: class indices."""
    channel_dim: int
    """The paper's channel dimension c for it."""
    grounding_loss: Literal["mse", "ce"]
    """Speaker grounding: MSE to the label message, or cross-entropy on the softmax layer."""
    lexicon_offset: float | None
    """Where the lexicon map centers label tokens: 0.5 puts prototypes inside the unit
    cube, 0 matches tanh messages; None: no lexicon (no language channel)."""
    one_token_per_class: bool
    """Its z is fixed at one prototype per class."""

    @property
    def grounds_listener(self) -> bool:
        """Its class messages are fixed, so the listener can be grounded on them."""
        return self.head != "learned-prototype"

    @property
    def reads_language(self) -> bool:
        """Captions reach its listener through the language embedder."""
        return self.embedder is not None


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("proto-bert", "Proto (BERT)", "lexicon-prototype", "bert", 3, "mse", 0.5, True),
        Method("proto-hand", "Proto (Hand)", "lexicon-prototype", "hand", 3, "mse", 0.5, True),
        Method("cont-bert", "Cont (BERT)", "continuous", "bert", 3, "mse", 0.0, False),
        Method("onehot", "One-hot", "one-hot", None, 10, "mse", None, False),
        Method(
            "proto-free",
            "Proto (free, human study)",
            "learned-prototype",
            None,
            3,
            "ce",
            None,
            True,
        ),
    )
}
NAMES: tuple[str, ...] = tuple(METHODS)


def method(name: str) -> Method:
    """The table's row for ``name``; KeyError names the known methods."""
    try:
        return METHODS[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}") from None


def reading(embedder: Embedder | None = None) -> tuple[str, ...]:
    """The methods whose listeners read language (through ``embedder``, when given)."""
    return tuple(
        m.name for m in METHODS.values() if m.reads_language and embedder in (None, m.embedder)
    )
