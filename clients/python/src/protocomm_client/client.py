"""``Client``: typed calls for every public and experimenter endpoint of the service."""

from __future__ import annotations

import csv
import io
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import TracebackType
from typing import Any, Literal

import httpx

from protocomm_client.errors import Unreachable, error_for, retry_after
from protocomm_client.models import (
    ApiKey,
    CaptionEvaluation,
    Embedding,
    Image,
    PersonalToken,
    Prediction,
    SpeakerMap,
    Study,
    StudyCounts,
    Team,
)

log = logging.getLogger(__name__)

RETRY_STATUSES = frozenset({503})
"""Answers sent again: the service stores nothing of a request it answers 503 (the
database is briefly down, or the worker has too many connections), so any call may be
repeated, a POST included."""
Export = Literal["responses", "captions", "caption-texts", "rounds", "bonuses"]
StudyStatus = Literal["open", "paused", "closed"]
PredictItem = tuple[str, Sequence[str]] | tuple[str, Sequence[str], str | None]
"""(caption, [image a, image b]) or (caption, [image a, image b], team)."""


class Client:
    """The protocomm service at ``url``, with an API key, a personal API token (``pcu_…``:
    the account's role and studies) or the admin token as ``key``.

    Public calls (listener, embed, images, teams, speaker maps) need a key only when the
    service runs with ``PROTOCOMM_API_ACCESS=keys``; experimenter calls (studies, counts,
    exports, analysis, API keys) need the admin token or a personal token. A 503 is sent again up to
    ``retries`` times, after the ``Retry-After`` the service asks for (else ``backoff_s``,
    doubling each time), never waiting longer than ``max_wait_s`` at once; so is a request
    that could not connect. Any other error status raises a ``ClientError`` (4xx) or
    ``ServerError`` (5xx) whose message is the service's own sentence.

    Example:
        >>> with Client("http://127.0.0.1:8000") as pc:  # doctest: +SKIP
        ...     pc.predict("a small fluffy kitten", ["test-03000", "test-09000"]).choice
        'test-03000'
    """

    def __init__(
        self,
        url: str,
        key: str | None = None,
        *,
        timeout_s: float = 60.0,
        retries: int = 4,
        backoff_s: float = 0.5,
        max_wait_s: float = 30.0,
        batch_size: int = 256,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        # A cookie jar: a client that proved the admin token keeps the service's device
        # cookie, so others' failed logins from a shared address do not lock it out.
        self._http = httpx.Client(
            base_url=url.rstrip("/"), headers=headers, timeout=timeout_s, transport=transport
        )
        self.retries, self.backoff_s, self.max_wait_s = retries, backoff_s, max_wait_s
        self.batch_size = batch_size
        self._sleep = sleep
        self.attempts = 0
        """Requests sent so far, retries included (what a test or a log can check)."""

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # --- the transport: retries and errors ---------------------------------------------------

    def request(
        self,
        method: str,
        path: str,
        *,
        params: Mapping[str, Any] | None = None,
        json: Any = None,
    ) -> httpx.Response:
        """Send one request, retrying a 503 or a failed connection; returns a 2xx answer.

        Raises: ClientError (4xx) or ServerError (5xx) with the service's message;
            Unreachable when no connection could be made.
        """
        clean = {k: v for k, v in (params or {}).items() if v is not None}
        for attempt in range(self.retries + 1):
            self.attempts += 1
            try:
                response = self._http.request(method, path, params=clean, json=json)
            except (httpx.ConnectError, httpx.ConnectTimeout) as exc:  # nothing was sent
                if attempt == self.retries:
                    raise Unreachable(f"cannot connect to {self._http.base_url}: {exc}") from exc
                wait, why = self._backoff(attempt), f"cannot connect ({exc})"
            else:
                if response.is_success:
                    return response
                if response.status_code not in RETRY_STATUSES or attempt == self.retries:
                    raise error_for(response)
                asked = retry_after(response)
                wait = asked if asked is not None else self._backoff(attempt)
                why = f"{response.status_code} {error_for(response).detail}"
            wait = min(wait, self.max_wait_s)
            log.info(
                "%s %s: %s; retrying in %.1f s (%d of %d)",
                method, path, why, wait, attempt + 1, self.retries,
            )  # fmt: skip
            self._sleep(wait)
        raise AssertionError("unreachable")  # the loop returns or raises

    def _backoff(self, attempt: int) -> float:
        return float(self.backoff_s * 2**attempt)

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    # --- public: the agents ------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """``{"status": "ok" | "degraded", "missing": [...], ...}``."""
        return dict(self._json("GET", "/health"))

    def teams(self) -> list[Team]:
        """The registered teams."""
        return [Team(**t) for t in self._json("GET", "/api/v1/teams")]

    def images(
        self, class_name: str, split: str = "test", limit: int = 20, offset: int = 0
    ) -> list[Image]:
        """Stable ids of one class's images (``limit`` at most 1000)."""
        params = {"class": class_name, "split": split, "limit": limit, "offset": offset}
        body = self._json("GET", "/api/v1/images", params=params)
        return [Image(i["id"], i["class"], i["url"]) for i in body["images"]]

    def image_png(self, image_id: str) -> bytes:
        """An image's PNG bytes."""
        return self.request("GET", f"/images/{image_id}.png").content

    def predict(
        self, caption: str, image_ids: Sequence[str], team: str | None = None
    ) -> Prediction:
        """Which of two images ``caption`` describes, by ``team``'s listener (None: the
        service's default listener)."""
        body = {"caption": caption, "image_ids": list(image_ids), "team": team}
        return Prediction.from_json(self._json("POST", "/api/v1/listener/predict", json=body))

    def predict_batch(self, items: Iterable[PredictItem]) -> list[Prediction]:
        """Many predictions, sent in batches of ``batch_size`` (the service's
        ``PROTOCOMM_MAX_BATCH``, 256 by default); answers in the order of ``items``."""
        bodies = [
            {
                "caption": item[0],
                "image_ids": list(item[1]),
                "team": item[2] if len(item) > 2 else None,
            }
            for item in items
        ]
        results = []
        for start in range(0, len(bodies), self.batch_size):
            chunk = {"items": bodies[start : start + self.batch_size]}
            answer = self._json("POST", "/api/v1/listener/predict/batch", json=chunk)
            results += [Prediction.from_json(r) for r in answer["results"]]
        return results

    def choose(self, caption: str, image_ids: Sequence[str], team: str | None = None) -> Prediction:
        """Which of 2 to 10 images ``caption`` describes, by ``team``'s listener hearing
        every pair in both orders (as in the live game)."""
        body = {"caption": caption, "image_ids": list(image_ids), "team": team}
        return Prediction.from_json(self._json("POST", "/api/v1/listener/choose", json=body))

    def embed(self, texts: Sequence[str]) -> Embedding:
        """Texts' 3-D language tokens (at most 256 texts)."""
        body = self._json("POST", "/api/v1/embed", json={"texts": list(texts)})
        return Embedding(body["tokens"], body["pca_version"])

    def speaker_map(self, team: str, image_ids: Sequence[str], target: int) -> SpeakerMap:
        """``team``'s token about ``image_ids[target]`` on a map of its class tokens that
        leaves the candidates' classes unlabeled (``team`` may be ``"baseline"``)."""
        body = {"team": team, "image_ids": list(image_ids), "target": target}
        return SpeakerMap(**self._json("POST", "/api/v1/speaker/map", json=body))

    # --- experimenters: studies --------------------------------------------------------------

    def studies(self) -> list[Study]:
        """Every study."""
        return [Study.from_json(s) for s in self._json("GET", "/api/v1/studies")]

    def study(self, study_id: int) -> Study:
        return Study.from_json(self._json("GET", f"/api/v1/studies/{study_id}"))

    def create_study(self, spec: Mapping[str, Any] | None = None, **fields: Any) -> Study:
        """A new study from the fields of the service's ``StudyCreate`` (``spec`` and/or
        keywords), e.g. ``create_study(name="Pilot", kind="token", conditions=[...])``."""
        body = {**(spec or {}), **fields}
        return Study.from_json(self._json("POST", "/api/v1/studies", json=body))

    def edit_study(self, study_id: int, **changes: Any) -> Study:
        """Change settings until the first real participant starts (409 afterwards)."""
        return Study.from_json(self._json("PATCH", f"/api/v1/studies/{study_id}", json=changes))

    def set_status(self, study_id: int, status: StudyStatus) -> Study:
        """Open, pause (no new participants) or close (no more answers) a study."""
        path = f"/api/v1/studies/{study_id}/status"
        return Study.from_json(self._json("POST", path, json={"status": status}))

    def counts(self, study_id: int, include_pilot: bool = False) -> StudyCounts:
        """Live counts per group."""
        params = {"include_pilot": include_pilot}
        body = self._json("GET", f"/api/v1/studies/{study_id}/counts", params=params)
        return StudyCounts.from_json(body)

    def export_csv(
        self,
        study_id: int,
        what: Export = "responses",
        *,
        include_pilot: bool = False,
        include_partial: bool = False,
        include_failed_checks: bool = False,
    ) -> str:
        """An export's CSV text: ``responses`` (one row per answered trial), ``captions``,
        ``caption-texts``, or a game study's ``rounds`` and ``bonuses``."""
        params = {
            "include_pilot": include_pilot,
            "include_partial": include_partial,
            "include_failed_checks": include_failed_checks,
        }
        path = f"/api/v1/studies/{study_id}/export/{what}.csv"
        return self.request("GET", path, params=params).text

    def export_rows(
        self, study_id: int, what: Export = "responses", **flags: bool
    ) -> list[dict[str, str]]:
        """An export as rows (dicts of the CSV's columns, all strings; no pandas needed:
        ``pandas.DataFrame(rows)`` makes a frame of them)."""
        return list(csv.DictReader(io.StringIO(self.export_csv(study_id, what, **flags))))

    def responses(self, study_id: int, **flags: bool) -> list[dict[str, str]]:
        """``responses.csv`` as rows: one per answered trial of the participants who finished
        (``include_partial=True``, ``include_pilot=True`` for more)."""
        return self.export_rows(study_id, "responses", **flags)

    def analysis(
        self,
        study_id: int,
        baseline: str | None = None,
        exclude: Sequence[str] = (),
        *,
        time_filter: bool | None = None,
        include_pilot: bool = False,
        drop_failed_checks: bool | None = None,
        include_partial: bool = False,
        block_rounds: int | None = None,
    ) -> dict[str, Any]:
        """The service's analysis (as ``protocomm analyze --json``): accuracy, Wilson
        intervals and binomial tests per group, the participant-clustered tests against
        ``baseline`` (the primary ones) beside the paper's chi-square, and the participant
        flow. ``time_filter`` and ``drop_failed_checks`` override the study's exclusion
        rules; None keeps them."""
        params: dict[str, Any] = {
            "baseline": baseline,
            "exclude": list(exclude),
            "time_filter": time_filter,
            "include_pilot": include_pilot,
            "drop_failed_checks": drop_failed_checks,
            "include_partial": include_partial,
            "block_rounds": block_rounds,
        }
        return dict(self._json("GET", f"/api/v1/studies/{study_id}/analysis", params=params))

    def power(
        self,
        study_id: int,
        effect: float | None = None,
        *,
        baseline: str | None = None,
        other: str | None = None,
        role: str | None = None,
        reps: int = 1000,
        seed: int = 0,
    ) -> dict[str, Any]:
        """The power of the clustered test between two groups (as ``protocomm power
        --json``), simulated from the study's participants or pilot runs, for the observed
        difference or ``effect``; with the participants per group for 80% and 90% power."""
        params: dict[str, Any] = {
            "effect": effect,
            "baseline": baseline,
            "other": other,
            "role": role,
            "reps": reps,
            "seed": seed,
        }
        return dict(self._json("GET", f"/api/v1/studies/{study_id}/power", params=params))

    def evaluate(
        self,
        study_id: int,
        team: str,
        trials: int = 500,
        seed: int = 0,
        include_pilot: bool = False,
    ) -> CaptionEvaluation:
        """Score a listener team on a caption study's labels (Caption In / Out)."""
        body = {"team": team, "trials": trials, "seed": seed, "include_pilot": include_pilot}
        answer = self._json("POST", f"/api/v1/studies/{study_id}/evaluate", json=body)
        return CaptionEvaluation(**answer)

    # --- experimenters: API keys -------------------------------------------------------------

    def api_keys(self) -> list[ApiKey]:
        """The created keys (without the keys)."""
        return [ApiKey.from_json(k) for k in self._json("GET", "/api/v1/api-keys")]

    def create_api_key(self, label: str, origins: Sequence[str] | None = None) -> ApiKey:
        """A new key (``.key`` is shown only now); with ``origins``, a browser key that
        works only from those pages (each also in ``PROTOCOMM_CORS_ORIGINS``)."""
        body: dict[str, Any] = {"label": label}
        if origins is not None:
            body["origins"] = list(origins)
        return ApiKey.from_json(self._json("POST", "/api/v1/api-keys", json=body))

    def revoke_api_key(self, key_id: str) -> None:
        self.request("DELETE", f"/api/v1/api-keys/{key_id}")

    # --- experimenters: personal API tokens ---------------------------------------------------

    def tokens(self) -> list[PersonalToken]:
        """The calling account's tokens (without the tokens)."""
        return [PersonalToken.from_json(t) for t in self._json("GET", "/api/v1/tokens")]

    def create_token(self, name: str, days: int = 90) -> PersonalToken:
        """A new token of the calling account, valid ``days`` days (``.token`` only now)."""
        body = {"name": name, "days": days}
        return PersonalToken.from_json(self._json("POST", "/api/v1/tokens", json=body))

    def revoke_token(self, token_id: int) -> None:
        self.request("DELETE", f"/api/v1/tokens/{token_id}")
