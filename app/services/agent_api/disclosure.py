"""What the public agent API may disclose while studies run: the closed door between a
study and the endpoints a participant could call themselves.

A study hides things from its participants: where a token study's held-out classes lie on
its map, what a game's agent will pick or say before the participant plays, which dataset
picture a trial shows. The agent endpoints (listener, embed, speaker map, images, teams)
could give each of them away to a participant who reads the API docs: the map of the
study's team with other pictures labels the participant's hidden classes, the study's
team heard through ``listener/choose`` answers for the agent, and a picture matched to its
public id names its class. So a client that is *not* an experimenter — a request without
a key, or with a browser key, which a jsPsych page carries in its own source — gets:

- no team that an open study uses (a token or game study that is not closed): such teams
  are not listed, heard or drawn;
- no language token while an open study shows the Sentence-BERT-PCA baseline (a token
  study's baseline map, a game's baseline listener), since the baseline's points are the
  label words' own tokens: ``/api/v1/embed`` and the baseline's map are refused, and
  listener answers carry no ``token``;
- images of the public pool only (``app.services.assets.pools``): studies draw their pictures
  from the other pool, so no participant's picture is a public image with an id.

Experimenter credentials (the admin token or login, or a server key: one without origins)
get everything. What open studies use is read from the database, and each worker keeps it
for ``remember_s`` seconds (its own changes forget it at once).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Condition, Study
from app.services.errors import Forbidden, NotFound

HIDING_KINDS = ("token", "game")
"""Study kinds whose participants must not learn from the API what their pages hide
(caption studies show pictures and ask for words: nothing to give away)."""
TEAMS_LIST = "GET /api/v1/teams lists the teams this client may use"
WHY_SEALED = (
    "a team that an open study uses is served only with an experimenter's key, so that its "
    "participants cannot ask it for their answers"
)


@dataclass(frozen=True)
class InUse:
    """What the open studies show their participants: teams, and whether the baseline."""

    teams: frozenset[str] = frozenset()
    baseline: bool = False


@dataclass(frozen=True)
class Access:
    """What one API request may be told. ``everything`` for experimenters; otherwise the
    teams and language tokens of open studies are withheld, and only public images served."""

    everything: bool
    in_use: InUse = InUse()

    @property
    def language_tokens(self) -> bool:
        """Whether the request may see language tokens (Sentence-BERT + the fixed PCA)."""
        return self.everything or not self.in_use.baseline

    def allows_team(self, team_id: str) -> bool:
        return self.everything or team_id not in self.in_use.teams

    def check_team(self, team_id: str) -> None:
        """Raises: NotFound for a team this request may not use (as for an unknown team)."""
        if not self.allows_team(team_id):
            raise NotFound(
                f"team {team_id!r} is not available to this client ({WHY_SEALED}); {TEAMS_LIST}"
            )

    def check_language(self) -> None:
        """Raises: Forbidden when language tokens are withheld from this request."""
        if not self.language_tokens:
            raise Forbidden(
                "language tokens are served only with an experimenter's key while an open "
                "study shows the Sentence-BERT-PCA baseline (its map points are the label "
                "words' tokens)"
            )

    def visible(self, team_ids: Iterable[str]) -> list[str]:
        """The teams of ``team_ids`` this request may see, in their order."""
        return [team_id for team_id in team_ids if self.allows_team(team_id)]


EVERYTHING = Access(everything=True)


def in_use(session: Session) -> InUse:
    """The teams, and the baseline, of every token and game study that is not closed."""
    rows = session.execute(
        select(Condition.source, Condition.team_id)
        .join(Study, Study.id == Condition.study_id)
        .where(Study.status != "closed", Study.kind.in_(HIDING_KINDS))
    ).all()
    teams = frozenset(str(team) for source, team in rows if source == "team" and team)
    return InUse(teams, any(source == "baseline" for source, _ in rows))


class OpenStudies:
    """What open studies use (``InUse``), read at most every ``remember_s`` seconds.

    A study created, edited or reopened through another worker is withheld there within
    ``remember_s``; the worker that changed it calls ``forget`` and withholds it at once.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        remember_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._sessions, self.remember_s, self._clock = sessions, remember_s, clock
        self._known: tuple[InUse, float] | None = None  # (what, until)
        self._lock = threading.Lock()

    def cached(self) -> InUse | None:
        """What open studies use, if read lately; None when a lookup is due (``current``)."""
        with self._lock:
            known = self._known
        return known[0] if known is not None and known[1] > self._clock() else None

    def current(self) -> InUse:
        """What open studies use; may query the database (call it from a thread)."""
        if (known := self.cached()) is not None:
            return known
        until = self._clock() + self.remember_s
        with self._sessions() as session:
            found = in_use(session)
        with self._lock:
            self._known = (found, until)
        return found

    def forget(self) -> None:
        """Read the studies afresh on the next request (after this worker changed one)."""
        with self._lock:
            self._known = None
