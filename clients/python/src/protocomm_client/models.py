"""The service's answers as frozen dataclasses (the JSON field names, typed)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any


@dataclass(frozen=True)
class Prediction:
    """A listener's answer: the picked image id, each candidate's probability (in the order
    sent), the caption's 3-D language token (None when the service withholds it: for a
    client that is not an experimenter while a study shows the baseline) and the team."""

    choice: str
    probabilities: list[float]
    token: list[float] | None
    team: str

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Prediction:
        return cls(body["choice"], body["probabilities"], body["token"], body["team"])


@dataclass(frozen=True)
class Embedding:
    """Texts' 3-D language tokens (Sentence-BERT + the fixed PCA) and the PCA's version."""

    tokens: list[list[float]]
    pca_version: str


@dataclass(frozen=True)
class Image:
    """A CIFAR-10 image's stable id, class and PNG address."""

    id: str
    class_name: str
    url: str


@dataclass(frozen=True)
class Team:
    """A registered team: its method, checkpoint hash, held-out classes, token size."""

    id: str
    method: str
    sha256: str
    holdout: list[str] | None
    comm_dim: int


@dataclass(frozen=True)
class SpeakerMap:
    """A team's 2-D token about a target picture, on an SVG map of its class tokens."""

    team: str
    token: list[float]
    labeled: dict[str, list[float]]
    svg: str
    pca_version: str


@dataclass(frozen=True)
class Condition:
    """A study's group: the baseline, a team at a checkpoint, or people who play each other
    (``partner`` "human"; ``fallback`` "team" or "baseline" says who plays in their place)."""

    name: str
    source: str
    team_id: str | None
    team_sha256: str | None
    adapt: bool = False
    partner: str = "agent"
    fallback: str | None = None

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Condition:
        # Fields a newer service adds are left out, so this client keeps reading its studies.
        return cls(**{k: body[k] for k in cls.__dataclass_fields__ if k in body})


@dataclass(frozen=True)
class Study:
    """A study as the experimenters' API shows it."""

    id: int
    slug: str
    name: str
    kind: str
    status: str
    trials_per_participant: int
    attention_checks: int
    completion_code: str | None
    redirect_url: str | None
    config: dict[str, Any]
    created_at: datetime
    conditions: list[Condition]
    entry_url: str
    owner: str | None = None
    """The user who created it (None: made before accounts or with the admin token)."""

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Study:
        values = {k: body[k] for k in cls.__dataclass_fields__ if k in body}
        values["created_at"] = datetime.fromisoformat(body["created_at"])
        values["conditions"] = [Condition.from_json(c) for c in body["conditions"]]
        return cls(**values)


@dataclass(frozen=True)
class GroupCounts:
    """One group's live counts: participants started and completed, answered trials, raw
    accuracy (None before any scored answer)."""

    started: int
    completed: int
    responses: int
    accuracy: float | None


@dataclass(frozen=True)
class StudyCounts:
    """A study's live counts, per group."""

    study_id: int
    status: str
    participants: int
    completed: int
    groups: dict[str, GroupCounts] = field(default_factory=dict)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> StudyCounts:
        groups = {name: GroupCounts(**g) for name, g in body["groups"].items()}
        return cls(
            body["study_id"], body["status"], body["participants"], body["completed"], groups
        )


@dataclass(frozen=True)
class CaptionEvaluation:
    """A listener team's scores on a caption study's labels (``caption_in``, ...)."""

    team: str
    study_id: int
    scores: dict[str, float]


@dataclass(frozen=True)
class ApiKey:
    """An API key's description; ``key`` itself only in the answer that created it.
    ``origins``: a browser key's page origins (None: any client)."""

    id: str
    label: str
    created_at: datetime
    origins: list[str] | None = None
    key: str | None = None

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> ApiKey:
        return cls(
            body["id"],
            body["label"],
            datetime.fromisoformat(body["created_at"]),
            body.get("origins"),
            body.get("key"),
        )


@dataclass(frozen=True)
class PersonalToken:
    """A personal API token of the caller's account; ``token`` itself only in the answer
    that created it. It acts with the account's role and studies until ``expires_at``."""

    id: int
    name: str
    created_at: datetime
    expires_at: datetime
    revoked: bool
    token: str | None = None

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> PersonalToken:
        return cls(
            body["id"],
            body["name"],
            datetime.fromisoformat(body["created_at"]),
            datetime.fromisoformat(body["expires_at"]),
            body["revoked"],
            body.get("token"),
        )
