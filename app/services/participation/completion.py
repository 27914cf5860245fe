"""How a participant finishes: their completion code and the way back to the platform.

Codes are per participant by default: an HMAC of the study and the worker under the
deployment's completion-code key (kept in the ``secrets`` table), so a code can
be recomputed to verify it and cannot be guessed or shared. A study with the "fixed"
scheme shows its one ``completion_code`` to everyone. MTurk participants post their
assignment back to ``turkSubmitTo``; Prolific participants are redirected to
``redirect_url``.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
from collections.abc import Collection
from dataclasses import dataclass
from urllib.parse import urlsplit

from sqlalchemy.orm import Session, joinedload

from app.models import Participant, Secret, Study
from app.services.auth import COMPLETION_KEY
from app.services.errors import Invalid

CODE_KEY_LABEL = b"protocomm completion codes"
"""Domain separation: the code key is used for nothing but codes."""
CODE_CHARS = 12
"""Base32 characters in a code (60 bits): collisions and guesses are out of reach."""
EXTERNAL_SUBMIT = "/mturk/externalSubmit"


def code_key(session: Session) -> bytes:
    """The deployment's completion-code key (from the secret that
    app.services.auth.load_secrets creates at the first start)."""
    row = session.get(Secret, COMPLETION_KEY)
    if row is None:
        raise RuntimeError("the completion-code key is missing; start the service once")
    return derive_key(row.value)


def derive_key(secret: str) -> bytes:
    """The HMAC key for codes, from the ``completion_key`` secret's value."""
    return hmac.new(secret.encode(), CODE_KEY_LABEL, hashlib.sha256).digest()


def participant_code(key: bytes, study_id: int, worker_key: str) -> str:
    """A worker's own code for a study, e.g. ``"K7QD-2MZX-B4TA"``.

    Args:
        worker_key: the participant's stored ``worker_key`` (``platform:id``, the id hashed
            when worker ids are hashed).
    """
    digest = hmac.new(key, f"{study_id}:{worker_key}".encode(), hashlib.sha256).digest()
    chars = base64.b32encode(digest).decode()[:CODE_CHARS]
    return "-".join(chars[i : i + 4] for i in range(0, CODE_CHARS, 4))


def scheme(study: Study) -> str:
    """``"per-participant"`` or ``"fixed"``; studies made before the setting existed
    showed their one code (fixed) when they had one."""
    default = "fixed" if study.completion_code else "per-participant"
    return str(study.config.get("completion_codes", default))


def code_for(key: bytes, study: Study, participant: Participant) -> str | None:
    """The code a finished participant is shown (None for a fixed scheme without a code)."""
    if scheme(study) == "fixed":
        return study.completion_code
    return participant_code(key, study.id, participant.worker_key)


def verify(key: bytes, study: Study, participant: Participant, code: str) -> bool:
    """Whether ``code`` is the one this participant was given (case and spaces ignored)."""
    expected = code_for(key, study, participant)
    given = "".join(code.split()).upper()
    return expected is not None and hmac.compare_digest(given, expected.upper())


def turk_submit_origin(value: str, allowed: Collection[str]) -> str:
    """MTurk's ``turkSubmitTo`` as an origin, if it is one of ``allowed``.

    Raises: Invalid for any other value (a finished assignment is posted there).

    Example:
        >>> turk_submit_origin("https://workersandbox.mturk.com/", ["https://workersandbox.mturk.com"])
        'https://workersandbox.mturk.com'
    """
    parts = urlsplit(value.strip())
    origin = f"{parts.scheme}://{parts.netloc}".lower()
    extra = parts.path.strip("/") or parts.query or parts.fragment or "@" in parts.netloc
    if extra or origin not in allowed:
        raise Invalid(
            "turkSubmitTo must be MTurk's submit host (https://www.mturk.com or "
            "https://workersandbox.mturk.com); open the task from MTurk"
        )
    return origin


@dataclass(frozen=True)
class Completion:
    """What the done page offers: the code, and the way back to the platform."""

    code: str | None
    submit_url: str | None
    """MTurk's external-submit URL (the page posts ``assignmentId`` and the code there)."""
    assignment_id: str | None
    redirect_url: str | None
    """Where other platforms (Prolific) take the participant back."""


def completion(session: Session, participant_id: int, key: bytes) -> Completion:
    """The done page's code and way back for a finished participant (``key``: ``code_key``'s,
    which the app keeps from its start)."""
    participant = session.get(Participant, participant_id, options=[joinedload(Participant.study)])
    assert participant is not None
    study = participant.study
    code = code_for(key, study, participant)
    if participant.turk_submit_to and participant.assignment_id:  # MTurk's entry kept both
        submit = participant.turk_submit_to + EXTERNAL_SUBMIT
        return Completion(code, submit, participant.assignment_id, None)
    return Completion(code, None, None, study.redirect_url)
