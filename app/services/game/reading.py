"""Messages the agent cannot read: a participant's message that carries almost no meaning
for Sentence-BERT (``agents.language.Readability``: emoji, other scripts, other languages,
random letters) is sent back once, with a request for English, before the agent plays it.

The request is stored as a refusal, not a round: an event of kind ``refusal``
(``REFUSAL_EVENT``) in the game log (``GameEvent``, with the message and its scores),
exported as refusals.csv. The second
message of the round is played as it is, readable or not: the participant was told once.

Only agent listeners that read by Sentence-BERT ask (the baseline's and the teams' "bert"
embedder); the hand-crafted embedder refuses every word but its ten outright. An adaptive
listener (``Condition.adapt``) learns the participant's own words, in whatever language,
so it plays every message; so do pilots (a simulated participant cannot answer). A person
who listens (a game between people) reads the message as it is: nothing is sent back.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from agents import language
from app.models import REFUSAL_EVENT, GameEvent, utcnow
from app.services.assets.resources import Resources
from app.services.errors import Invalid
from app.services.participation.runs import Run

ASK = (
    "The agent reads English only, and it finds almost no meaning in your message. "
    "Please describe your picture in English, in a few words. "
    "(If you send a message again, the agent plays it as it is.)"
)


def reads_by_sentence_bert(team: Any | None) -> bool:
    """Whether the round's listener (``team``, None: the baseline) reads through MiniLM."""
    return team is None or team.embedder == "bert"


def asked(session: Session, run: Run, index: int) -> bool:
    """Whether this participant's round ``index`` already sent a message back."""
    found = session.scalar(
        select(GameEvent.id).where(
            GameEvent.participant_id == run.id,
            GameEvent.kind == REFUSAL_EVENT,
            GameEvent.round == index,
        )
    )
    return found is not None


def ask_once(session: Session, run: Run, index: int, res: Resources, text: str) -> None:
    """Send an unreadable message back, the first time in a round (stored, committed).

    Raises: Invalid (the request for English) when ``text`` carries almost no meaning for
        Sentence-BERT and the round has not asked yet.
    """
    score = res.readability(text)
    if score.readable or asked(session, run, index):
        return
    session.add(
        GameEvent(
            study_id=run.study.id,
            participant_id=run.id,
            kind=REFUSAL_EVENT,
            round=index,
            at=utcnow(),
            data={
                "message": text,
                "similarity": score.similarity,
                "known_words": score.known_words,
                "threshold": language.READABLE_SIMILARITY,
            },
        )
    )
    session.commit()
    raise Invalid(ASK)
