"""Request and response schemas. Public families never carry answers, classes or teams."""

from __future__ import annotations

import unicodedata
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

from agents import data

DEFAULT_PAIRS: tuple[tuple[str, str], ...] = (
    ("cat", "truck"),
    ("dog", "automobile"),
    ("horse", "ship"),
    ("deer", "airplane"),
)
"""Four animal-vehicle held-out pairs (the paper used four but does not name them)."""


def clean_source(value: str | None) -> str | None:
    """A page text as it is stored: line breaks as ``\\n``, no control characters but
    newlines and tabs (NUL, escape: nothing a page can show); None when blank (the default).
    """
    if value is None:
        return None
    value = value.replace("\r\n", "\n").replace("\r", "\n")
    kept = "".join(ch for ch in value if ch in "\n\t" or unicodedata.category(ch) != "Cc")
    return kept if kept.strip() else None


def _as_utc(moment: datetime) -> datetime:
    """The database stores UTC; SQLite hands it back without its offset."""
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


UtcDatetime = Annotated[datetime, AfterValidator(_as_utc)]
"""A response's datetime, always sent with its UTC offset."""


def _image_id(value: str) -> str:
    data.parse_image_id(value)  # ValueError (a 422 that says what an id looks like)
    return value


ImageId = Annotated[
    str,
    AfterValidator(_image_id),
    Field(json_schema_extra={"pattern": data.IMAGE_ID_PATTERN}, examples=["test-00001"]),
]
"""A CIFAR-10 image id exactly as the dataset writes it (ASCII digits only, so an id has
one spelling and two different ids are two different images)."""


class ErrorItem(BaseModel):
    """One problem with a request: where it is and what is wrong."""

    model_config = ConfigDict(use_attribute_docstrings=True)

    loc: list[str | int]
    """The path to the offending value, e.g. ``["body", "texts", 0]``."""
    msg: str
    type: str
    """The machine-readable kind of problem (pydantic's error types, ``json_invalid``, ...)."""


class ErrorResponse(BaseModel):
    """Every error the service answers with (4xx and 5xx), validation or otherwise."""

    model_config = ConfigDict(use_attribute_docstrings=True)

    detail: str
    """One sentence saying what was wrong and what to do."""
    errors: list[ErrorItem] = []
    """For invalid requests, each problem found; empty for the other errors."""


BASELINE = "baseline"
"""A human group's ``fallback`` that names the Sentence-BERT-PCA baseline."""


class ConditionCreate(BaseModel):
    """A group: a registered team (``team``) or the Sentence-BERT-PCA baseline (``baseline``)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9 _.\-]*$")
    team: str | None = Field(default=None, max_length=200)
    baseline: bool = False
    adapt: bool = False
    # Game studies: the agent learns each participant's words as they play
    # (app.services.game.adaptation); the speaker and alternate roles only.
    partner: Literal["agent", "human"] = "agent"
    # Game studies: "human" pairs the group's participants to play each other
    # (app.services.game.pairs); "agent" plays the group's team or the baseline.
    fallback: str | None = Field(default=None, max_length=200)
    # A "human" group's fallback partner, a team or "baseline": plays a participant nobody
    # arrived for in time (wait_policy "fallback") or whose partner left (dropout_policy
    # "takeover"). The baseline speaks by saying the class (its label token).

    @model_validator(mode="after")
    def _one_source(self) -> ConditionCreate:
        if self.partner == "human":
            if self.team is not None or self.baseline or self.adapt:
                raise ValueError(
                    f"condition {self.name!r} pairs people (partner: human): it names no team "
                    "or baseline (name a fallback team instead) and cannot adapt"
                )
            return self
        if self.fallback is not None:
            raise ValueError(
                f"condition {self.name!r}: only a partner: human group has a fallback team"
            )
        if self.baseline == (self.team is not None):
            raise ValueError("a condition names exactly one of `team` or `baseline: true`")
        return self


STUDY_NAME_MAX = 200
"""Most characters in a study's name."""


ABANDON_AFTER_MIN = 60
"""The default ``abandon_after``: MTurk's default assignment duration (one hour), and more than
Prolific's maximum time (2 + X + 2√X minutes for an estimated X) for studies of up to 40
minutes."""


class StudyCreate(BaseModel):
    """What an experimenter fills in to create a study."""

    # The docstrings under the fields become their descriptions (the admin forms' hints).
    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    name: str = Field(min_length=1, max_length=STUDY_NAME_MAX)
    kind: Literal["caption", "token", "game"]
    """``caption`` collection, ``token`` interpretation, or a live reference ``game``."""
    trials_per_participant: int = Field(default=10, ge=1, le=200)
    attention_checks: int = Field(default=0, ge=0, le=20)
    completion_code: str | None = Field(default=None, max_length=100)
    redirect_url: str | None = Field(default=None, max_length=500)
    conditions: list[ConditionCreate] = Field(default_factory=list, max_length=20)
    split: Literal["train", "test"] | None = None
    """Images' split; defaults: train for captions (as in the paper), test for tokens."""
    classes: list[str] = Field(default_factory=lambda: list(data.CLASSES))
    """Caption collection: the classes whose images are shown."""
    pairs: list[tuple[str, str]] = Field(default_factory=lambda: list(DEFAULT_PAIRS))
    """Token interpretation: held-out (animal, vehicle) pairs for teams trained on all classes."""
    seed: int = Field(default=0, ge=0)
    completion_codes: Literal["per-participant", "fixed"] = "per-participant"
    """``per-participant``: each finisher gets their own verifiable code (an HMAC of study and
    worker); ``fixed``: everyone is shown ``completion_code`` (the default when one is given)."""
    abandon_after: int | None = Field(default=ABANDON_AFTER_MIN, ge=1, le=10_080)
    """Minutes after their start at which a participant who has not finished counts as
    abandoned: their design slot goes to the next starter, so those who finish stay balanced
    (they may still finish, late). Set it to the platform's timeout: MTurk's assignment
    duration, Prolific's maximum time. Empty: slots are never given back."""
    consent_text: str | None = Field(default=None, max_length=20_000)
    """The consent page's text (Markdown, sanitised); empty: the service's default text."""
    instructions_text: str | None = Field(default=None, max_length=20_000)
    """The instructions page's text (Markdown, sanitised); empty: the default for the kind."""
    researcher_contact: str | None = Field(default=None, max_length=500)
    """Who participants contact with questions (shown on the consent page)."""
    ethics_approval: str | None = Field(default=None, max_length=500)
    """The ethics board and approval number (shown on the consent page)."""
    roles: Literal["speaker", "listener", "alternate"] | None = None
    """Game studies, the participant's role: ``speaker`` (they describe the marked picture and
    the agent picks), ``listener`` (the agent speaks and they pick) or ``alternate`` (blocks)."""
    block_rounds: int = Field(default=5, ge=1, le=200)
    """Game studies with alternating roles: rounds per block."""
    candidates: int = Field(default=2, ge=2, le=5)
    """Game studies: pictures per round, each of another class (2 as in the paper)."""
    sigma: float = Field(default=0.0, ge=0.0, le=1.0)
    """Game studies: channel noise (standard deviation) on the message the agent hears."""
    bonus_per_point: float | None = Field(default=None, ge=0.0, le=100.0)
    """Game studies: bonus per point of reward, exported per worker (bonuses.csv); empty: none."""
    currency: str = Field(default="USD", min_length=1, max_length=12, pattern=r"^[^\s<>]+$")
    """The currency of bonuses and pay, as participants see it beside amounts (USD, GBP, €)."""
    max_wait_s: int = Field(default=120, ge=5, le=3600)
    """Games between people: the longest anyone waits in the lobby for a partner (seconds)."""
    wait_policy: Literal["release", "fallback"] = "release"
    """Games between people, when nobody arrives in time: ``release`` (finish with a code and
    the waiting pay) or ``fallback`` (play the group's fallback team)."""
    waiting_pay: float | None = Field(default=None, ge=0.0, le=100.0)
    """Games between people: pay for a participant released from the lobby (bonuses.csv)."""
    grace_s: int = Field(default=30, ge=5, le=600)
    """Games between people: how long a partner may be away before the dropout policy applies."""
    dropout_policy: Literal["end", "takeover"] = "end"
    """Games between people, when a partner leaves: ``end`` (the other finishes with a code and
    pro-rata pay) or ``takeover`` (the group's fallback team plays the missing seat)."""
    exclude_pilots: Literal["yes", "no"] = "yes"
    """Analysis: leave out pilot runs (the pilot bots), as the paper's sample has none."""
    exclude_duplicates: Literal["yes", "no"] = "yes"
    """Analysis: leave out a worker id's later runs (entered again, e.g. from another
    platform); the paper counts unique workers."""
    exclude_failed_checks: Literal["yes", "no"] = "no"
    """Analysis: leave out participants who failed an attention check (the paper had none)."""
    time_filter_sds: float = Field(default=3.0, ge=0.0, le=10.0)
    """Analysis: drop answers whose completion time lies outside the mean +- this many SDs
    (the paper's 3); 0 keeps every answer."""

    @field_validator("redirect_url")
    @classmethod
    def _http_url(cls, value: str | None) -> str | None:
        if value and not value.startswith(("https://", "http://")):
            raise ValueError("redirect_url must start with https:// or http://")
        return value or None

    @field_validator("consent_text", "instructions_text", "researcher_contact", "ethics_approval")
    @classmethod
    def _page_text(cls, value: str | None) -> str | None:
        return clean_source(value)

    @field_validator("classes")
    @classmethod
    def _known_classes(cls, value: list[str]) -> list[str]:
        unknown = [c for c in value if c not in data.CLASSES]
        if unknown or not value:
            raise ValueError(f"classes must be CIFAR-10 class names {data.CLASSES}, got {unknown}")
        return list(dict.fromkeys(value))

    @field_validator("pairs")
    @classmethod
    def _animal_vehicle(cls, value: list[tuple[str, str]]) -> list[tuple[str, str]]:
        if not value:
            raise ValueError("pairs must name at least one (animal, vehicle) pair")
        for animal, vehicle in value:
            if animal not in data.ANIMALS or vehicle not in data.VEHICLES:
                raise ValueError(f"each pair is (animal, vehicle); got ({animal!r}, {vehicle!r})")
        return value

    @model_validator(mode="after")
    def _conditions_fit_kind(self) -> StudyCreate:
        names = [c.name for c in self.conditions]
        if len(set(names)) != len(names):
            raise ValueError("condition names must be unique")
        if self.kind == "token" and not self.conditions:
            raise ValueError("a token-interpretation study needs at least one condition")
        if self.kind == "caption" and any(c.baseline or c.team for c in self.conditions):
            raise ValueError("caption-collection studies have no teams or baseline conditions")
        if self.kind == "game":
            self._check_game()
        elif any(c.adapt for c in self.conditions):
            raise ValueError("adapt applies to game studies: their agents learn as they play")
        if self.completion_code and "completion_codes" not in self.model_fields_set:
            self.completion_codes = "fixed"  # naming one code meant everyone's, as before
        if self.completion_codes == "fixed" and not self.completion_code:
            raise ValueError('completion_codes "fixed" needs the completion_code to show everyone')
        if self.completion_codes == "per-participant" and self.completion_code:
            raise ValueError(
                'completion_code is for completion_codes "fixed"; leave it empty for '
                "per-participant codes"
            )
        return self

    def _check_game(self) -> None:
        if not self.conditions:
            raise ValueError("a game study needs at least one condition (a team or the baseline)")
        if self.roles is None:
            raise ValueError("a game study needs roles: speaker, listener or alternate")
        if self.attention_checks:
            raise ValueError(
                "game studies have no attention checks: every round's feedback shows whether "
                "the participant follows"
            )
        self._check_people()
        if self.roles == "listener" and any(c.adapt for c in self.conditions):
            raise ValueError(
                "adapt: the agent learns a participant's words in the rounds where they speak, "
                "and roles 'listener' has none; use roles 'speaker' or 'alternate'"
            )

    def _check_people(self) -> None:
        people = [c for c in self.conditions if c.partner == "human"]
        if not people:
            return
        if self.roles != "alternate":
            raise ValueError(
                "people play each other in turns: a study with a partner: human group needs "
                f"roles 'alternate' (got {self.roles!r})"
            )
        uses: list[tuple[str, str, str]] = [(self.wait_policy, "fallback", "wait_policy")]
        uses.append((self.dropout_policy, "takeover", "dropout_policy"))
        for policy, needs, name in uses:
            missing = [c.name for c in people if policy == needs and c.fallback is None]
            if missing:
                raise ValueError(
                    f"{name} {needs!r} plays the group's fallback team, and {missing[0]!r} "
                    "names none: add `fallback: TEAM` to the group or choose another policy"
                )

    @property
    def resolved_split(self) -> str:
        return self.split or ("train" if self.kind == "caption" else "test")

    def study_config(self) -> dict[str, object]:
        """The settings kept in ``Study.config`` (everything that is not a column of its own)."""
        config = self.model_dump(mode="json", exclude=set(STUDY_COLUMNS) | {"conditions"})
        config["split"] = self.resolved_split
        return config


STUDY_COLUMNS = (
    "name",
    "kind",
    "trials_per_participant",
    "attention_checks",
    "completion_code",
    "redirect_url",
)
"""The StudyCreate fields stored in columns of ``studies``; the others go to ``Study.config``."""


class ConditionPublic(BaseModel):
    name: str
    source: str
    team_id: str | None
    team_sha256: str | None
    adapt: bool = False
    partner: str = "agent"
    """"human" for a group whose participants play each other (its team: the fallback)."""
    fallback: str | None = None
    """A human group's fallback: "team" (``team_id``), "baseline", or none."""


class StudyPublic(BaseModel):
    """A study as experimenters see it (admin API)."""

    id: int
    slug: str
    name: str
    kind: str
    status: str
    trials_per_participant: int
    attention_checks: int
    completion_code: str | None
    redirect_url: str | None
    config: dict[str, object]
    created_at: UtcDatetime
    archived_at: UtcDatetime | None = None
    """When the study was archived (off the list, data kept); None while it is listed."""
    owner: str | None = None
    """The user who created it; None: made before accounts or with the admin token (only
    admins see such a study)."""
    conditions: list[ConditionPublic]
    entry_url: str


class StatusChange(BaseModel):
    status: Literal["open", "paused", "closed"]


class GroupCounts(BaseModel):
    started: int
    completed: int
    responses: int
    accuracy: float | None


class StudyCounts(BaseModel):
    study_id: int
    status: str
    participants: int
    completed: int
    groups: dict[str, GroupCounts]


class ListenerRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    caption: str
    image_ids: list[ImageId] = Field(min_length=2, max_length=2)
    team: str | None = None


class ListenerResponse(BaseModel):
    choice: str
    probabilities: list[float]
    token: list[float] | None
    """The caption's 3-D language token; null for clients that are not experimenters while
    an open study shows the Sentence-BERT-PCA baseline (app.services.agent_api.disclosure)."""
    team: str


class ListenerBatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    items: list[ListenerRequest] = Field(min_length=1)


class ListenerBatchResponse(BaseModel):
    results: list[ListenerResponse]


class EmbedRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    texts: list[str] = Field(min_length=1, max_length=256)


class EmbedResponse(BaseModel):
    tokens: list[list[float]]
    pca_version: str


class ImageInfo(BaseModel):
    id: str
    class_name: str = Field(serialization_alias="class")
    url: str


class ImageList(BaseModel):
    images: list[ImageInfo]


class TeamInfo(BaseModel):
    id: str
    method: str
    sha256: str
    holdout: list[str] | None
    comm_dim: int


class EvaluateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    team: str
    trials: int = Field(default=500, ge=10, le=5000)
    seed: int = Field(default=0, ge=0)
    include_pilot: bool = False
    include_failed_checks: bool = False
    """Use the labels of workers who failed an attention check too."""


class CaptionEvaluation(BaseModel):
    team: str
    study_id: int
    scores: dict[str, float]
    caption_in_vs_out: dict[str, Any] | None = None
    """Caption Out against Caption In by the participant-clustered test (each captioner a
    cluster; agents.stats.clustered's JSON), on the very trials of the scores."""
