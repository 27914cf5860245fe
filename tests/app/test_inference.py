"""Nobody can infer an answer from their own pages, their feedback or the public agent API:
a solver that reads only what a participant's browser gets, and may call every public
endpoint itself (without a key, and with the browser key a jsPsych page carries), scores at
chance over a whole study: token trials for the baseline and trained teams, and game
listener rounds.

The solver sees every page of a run (the public MTurk preview, consent, instructions, each
trial or round and each round's feedback), the SVG maps in them, the image URLs and bytes,
and which picture shows which class (what a person sees; looked up in the database). It
tries every trick that needs no understanding of the maps:

- remembering where each labeled class was drawn on any page and matching the "?" to it once
  maps are aligned on their common labels (or ruling a class out);
- asking the API for the same map with other pictures (``/api/v1/speaker/map`` with every
  team it lists, and the baseline), or for the label words' tokens (``/api/v1/embed``, the
  tokens of ``listener/predict``), and aligning those points to the page's;
- matching its pictures to the public images, then asking the study's agents about them;
- regularities of position, class, key order and file size, and in games counting the
  target's positions and classes shown by the feedback (the least used so far is next).

The same solver scores far above chance on the old service (each map labels the other pairs'
classes; the API serves every team, token and picture; a game deals positions exactly within
each participant), so these tests can fail.
"""

from __future__ import annotations

import io
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from game_fixtures import LISTENS_AND_SPEAKS, SPEAKS_2D, game_models  # noqa: F401 - a fixture
from PIL import Image
from service_fixtures import make_settings
from sqlalchemy import select
from sqlalchemy.orm import Session
from study_helpers import CHOICE, TRIAL_FORM, create_study, enter

from agents import data, language
from app.main import create_app
from app.models import Condition, Study, Trial
from app.services import design, start
from app.services.agent_api import disclosure
from app.services.assets.resources import Resources
from app.services.design import TrialSpec

PARTICIPANTS_PER_GROUP = 8  # two rotations of the four default pairs
TRIALS = 8
CHECKS = 2
ALIGN_TOLERANCE = 1.5
"""Drawing units: maps of one space agree this well after alignment (coordinates are
rounded to 0.1); a made-up map does not."""
MATCH_TOLERANCE = 3.0
"""A "?" this close to a remembered labeled point is taken to be that class."""
SVG = re.compile(r"<svg\b.*?</svg>", re.DOTALL)
IMAGE_URL = re.compile(r'src="(/[^"]+\.png)"')
NS = "{http://www.w3.org/2000/svg}"

LAB = "https://lab.example.org"
"""The origin of a lab's jsPsych page, whose browser key the solver copies."""
CALLERS = ("no key", "browser key")

Point = tuple[float, float]


@dataclass(frozen=True)
class SeenMap:
    """A map as drawn on a page: labeled points by class, and the "?" if there is one."""

    labels: dict[str, Point]
    marker: Point | None


def read_maps(html: str) -> list[SeenMap]:
    """Every communication map in a page, read from its SVG alone."""
    maps = []
    for svg in SVG.findall(html):
        root = ET.fromstring(svg)
        circles = [c for c in root.iter(f"{NS}circle")]
        known = [
            (float(c.get("cx", 0)), float(c.get("cy", 0)))
            for c in circles
            if "known" in c.get("class", "")
        ]
        new = [
            (float(c.get("cx", 0)), float(c.get("cy", 0)))
            for c in circles
            if "new" in c.get("class", "")
        ]
        texts = [t for t in root.iter(f"{NS}text") if "label" in t.get("class", "").split()]
        assert len(texts) == len(known), "every labeled point has one label, in the same order"
        labels = {}
        for point, text in zip(known, texts, strict=True):
            for name in "".join(text.itertext()).split("/"):
                if name.strip():
                    labels[name.strip()] = point
        maps.append(SeenMap(labels, new[0] if new else None))
    return maps


def align(source: SeenMap, target: SeenMap) -> Callable[[Point], Point] | None:
    """The affine map that carries ``source``'s labels onto ``target``'s, if one fits all
    their common labels (at least four) within ALIGN_TOLERANCE; None otherwise."""
    common = sorted(set(source.labels) & set(target.labels))
    if len(common) < 4:
        return None
    src = np.array([[*source.labels[c], 1.0] for c in common])
    dst = np.array([target.labels[c] for c in common])
    fit, *_ = np.linalg.lstsq(src, dst, rcond=None)  # (3, 2)
    if np.abs(src @ fit - dst).max() > ALIGN_TOLERANCE:
        return None
    return lambda p: tuple(np.array([*p, 1.0]) @ fit)


@dataclass
class Solver:
    """Everything one participant's browser has received so far, and the tricks."""

    public_images: dict[bytes, str]
    maps: list[SeenMap] = field(default_factory=list)
    image_bytes: list[bytes] = field(default_factory=list)

    def read_page(self, client: TestClient, html: str) -> list[bytes]:
        """Remember a page's maps and fetch its images, as a browser would."""
        self.maps.extend(read_maps(html))
        pictures = [client.get(url).content for url in IMAGE_URL.findall(html)]
        self.image_bytes.extend(pictures)
        return pictures

    def remembered(self, current: SeenMap) -> dict[str, list[Point]]:
        """Where each class was ever drawn, carried into the current map's frame."""
        places: dict[str, list[Point]] = {c: [p] for c, p in current.labels.items()}
        for earlier in self.maps:
            carry = align(earlier, current)
            if carry is None:
                continue
            for cls, point in earlier.labels.items():
                places.setdefault(cls, []).append(carry(point))
        return places

    def memory(self, current: SeenMap, classes: list[str]) -> int | None:
        """Pick the picture whose class was drawn where the "?" is; or, when one picture's
        class was drawn elsewhere and the other's never, the other. None: no clue."""
        assert current.marker is not None
        places = self.remembered(current)
        at_marker = [
            i
            for i, cls in enumerate(classes)
            if any(math.dist(p, current.marker) <= MATCH_TOLERANCE for p in places.get(cls, []))
        ]
        if len(at_marker) == 1:
            return at_marker[0]
        known = [i for i, cls in enumerate(classes) if cls in places]
        if not at_marker and len(known) == 1:
            return 1 - known[0]
        return None


@dataclass
class PublicApi:
    """The agent API as a participant can call it: without a key, or with the browser key of
    a lab's jsPsych page (copied from its source) and that page's ``Origin``."""

    client: TestClient
    headers: dict[str, str]
    _pixels: dict[str, np.ndarray] | None = None

    def post(self, path: str, body: dict) -> dict | None:
        """The answer, or None for a refusal (which the solver simply notes)."""
        answer = self.client.post(path, json=body, headers=self.headers)
        assert answer.status_code < 500, answer.text
        return answer.json() if answer.status_code == 200 else None

    def teams(self) -> list[dict]:
        listed = self.client.get("/api/v1/teams", headers=self.headers)
        assert listed.status_code == 200, listed.text
        return list(listed.json())

    def image_ids(self, cls: str) -> list[str]:
        listing = self.client.get(
            "/api/v1/images", params={"class": cls, "limit": 1000}, headers=self.headers
        )
        assert listing.status_code == 200, listing.text
        return [image["id"] for image in listing.json()["images"]]

    def pixels(self) -> dict[str, np.ndarray]:
        """Every public image, decoded, by id (fetched once)."""
        if self._pixels is None:
            self._pixels = {}
            for cls in data.CLASSES:
                for image_id in self.image_ids(cls):
                    png = self.client.get(f"/images/{image_id}.png", headers=self.headers)
                    self._pixels[image_id] = decoded(png.content)
        return self._pixels

    def match(self, picture: bytes) -> str | None:
        """The public image a page's picture is (marked pixels differ by at most one)."""
        shown = decoded(picture)
        for image_id, pixels in self.pixels().items():
            if np.abs(pixels - shown).max() <= 1:
                return image_id
        return None

    def class_points(self, labeled_on_page: list[str]) -> list[SeenMap]:
        """Every map of class points the API gives away: each 2-D team's map (and the
        baseline's) drawn for two pictures of classes the page labels, so that the classes
        the page hides are labeled; and the label words' tokens (embed, or predict's)."""
        shown = [self.image_ids(c)[0] for c in labeled_on_page[:2]]
        found = []
        for team in [t["id"] for t in self.teams() if t["comm_dim"] == 2] + ["baseline"]:
            drawn = self.post(
                "/api/v1/speaker/map", {"team": team, "image_ids": shown, "target": 0}
            )
            if drawn is not None:
                found.append(SeenMap({c: tuple(p) for c, p in drawn["labeled"].items()}, None))
        embedded = self.post("/api/v1/embed", {"texts": list(language.LABELS)})
        tokens = embedded["tokens"] if embedded is not None else self._predicted_tokens(shown)
        if tokens is not None:
            found.append(SeenMap({c: tuple(t[:2]) for c, t in zip(data.CLASSES, tokens)}, None))
        return found

    def _predicted_tokens(self, pair: list[str]) -> list[list[float]] | None:
        """The label words' tokens as ``listener/predict`` answers carry them, if it does."""
        readers = [t["id"] for t in self.teams() if t["method"].endswith("bert")]
        tokens = []
        for word in language.LABELS:
            heard = None
            for team in readers:
                heard = self.post(
                    "/api/v1/listener/predict", {"caption": word, "image_ids": pair, "team": team}
                )
                if heard is not None:
                    break
            if heard is None or heard["token"] is None:
                return None
            tokens.append(heard["token"])
        return tokens


def decoded(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png))).astype(np.int16)


def point_of_answer(maps: list[SeenMap], current: SeenMap, classes: list[str]) -> int | None:
    """Carry the points of the API's maps into the page's frame; pick the picture whose
    class lies nearest the "?". None: no map of the API fits the page's."""
    assert current.marker is not None
    for seen in maps:
        carry = align(seen, current)
        if carry is None or not all(c in seen.labels for c in classes):
            continue
        distance = [math.dist(carry(seen.labels[c]), current.marker) for c in classes]
        return int(np.argmin(distance))
    return None


def regularities(keys: list[str], classes: list[str], pictures: list[bytes]) -> dict[str, int]:
    """Answers from position, class, key order and file size alone."""
    animal = next(i for i, c in enumerate(classes) if c not in data.VEHICLES)
    return {
        "first picture": 0,
        "second picture": 1,
        "the animal": animal,
        "the vehicle": 1 - animal,
        "smaller key": int(keys[1] < keys[0]),
        "smaller file": int(len(pictures[1]) < len(pictures[0])),
    }


@dataclass
class Tally:
    right: int = 0
    trials: int = 0

    def add(self, correct: bool) -> None:
        self.right += correct
        self.trials += 1

    def at_chance(self) -> bool:
        """Within the two-sided 99.9% binomial interval around one half."""
        return abs(self.right - self.trials / 2) <= 3.29 * math.sqrt(self.trials) / 2 + 1


@dataclass
class StudyScore:
    """Per condition: how often each trick answered right."""

    memory_used: dict[str, Tally] = field(default_factory=dict)
    memory_on_checks: dict[str, Tally] = field(default_factory=dict)
    api_used: dict[str, Tally] = field(default_factory=dict)
    solver: dict[str, Tally] = field(default_factory=dict)  # memory, the API, else the first
    tricks: dict[str, dict[str, Tally]] = field(default_factory=dict)
    trials: dict[str, int] = field(default_factory=dict)
    trial_images: list[bytes] = field(default_factory=list)
    preview_images: list[bytes] = field(default_factory=list)


def public_images(client: TestClient, split: str) -> dict[bytes, str]:
    """Every image the public endpoint serves for the study's split, by its bytes (the
    listing names the public pictures; the solver asks for every id of the split too)."""
    served = {}
    for cls in data.CLASSES:
        listing = client.get("/api/v1/images", params={"class": cls, "split": split, "limit": 1000})
        for image in listing.json()["images"]:
            served[client.get(f"/images/{image['id']}.png").content] = image["id"]
    count = len(client.app.state.resources.split(split))  # type: ignore[attr-defined]
    for index in range(count):
        answer = client.get(f"/images/{split}-{index:05d}.png")
        if answer.status_code == 200:
            served[answer.content] = f"{split}-{index:05d}"
    return served


def run_study(
    client: TestClient, admin: dict[str, str], conditions: list[dict], api: PublicApi
) -> StudyScore:
    study = create_study(
        client, admin, trials_per_participant=TRIALS, attention_checks=CHECKS, conditions=conditions
    )
    public = public_images(client, "test")
    preview = client.get(
        f"/s/{study['slug']}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H"}
    ).text
    engine = client.app.state.engine  # type: ignore[attr-defined]
    score = StudyScore()
    for n in range(PARTICIPANTS_PER_GROUP * len(conditions)):
        solver = Solver(public)
        score.preview_images = solver.read_page(client, preview)
        page = enter(client, study["slug"], workerId=f"W{n}", assignmentId=f"A{n}", hitId="H")
        solver.read_page(client, client.get(page).text)  # consent
        html = client.post(f"{page}/consent", data={"agree": "yes"}).text  # instructions
        solver.read_page(client, html)
        html = client.post(f"{page}/start").text
        while (action := TRIAL_FORM.search(html)) is not None:
            pictures = solver.read_page(client, html)
            score.trial_images.extend(pictures)
            (current,) = read_maps(html)
            keys = CHOICE.findall(html)
            with Session(engine) as session:
                trial = session.scalars(
                    select(Trial).where(Trial.public_id == action.group(1).rsplit("/", 1)[1])
                ).one()
                group = trial.participant.condition.name  # type: ignore[union-attr]
                # What a person sees: which picture shows which class. The answer stays hidden.
                classes = [
                    str(trial.target_class if i == trial.target_image else trial.distractor_class)
                    for i in trial.image_ids
                ]
                right = trial.image_ids.index(str(trial.target_image))
                attention = trial.attention
            guess = solver.memory(current, classes)
            if attention:
                score.memory_on_checks.setdefault(group, Tally()).add(guess == right)
            else:
                score.trials[group] = score.trials.get(group, 0) + 1
                if guess is not None:
                    score.memory_used.setdefault(group, Tally()).add(guess == right)
                asked = point_of_answer(api.class_points(list(current.labels)), current, classes)
                if asked is not None:
                    score.api_used.setdefault(group, Tally()).add(asked == right)
                    guess = asked if guess is None else guess
                score.solver.setdefault(group, Tally()).add(
                    (0 if guess is None else guess) == right
                )
                for name, pick in regularities(keys, classes, pictures).items():
                    score.tricks.setdefault(group, {}).setdefault(name, Tally()).add(pick == right)
            response = client.post(action.group(1), data={"choice": keys[guess or 0]})
            assert response.status_code == 200
            html = response.text
        assert not set(solver.image_bytes) & set(public), "a picture is byte-identical to /images"
    return score


def two_d_conditions(client: TestClient, teams: dict[str, str]) -> list[dict]:
    """The baseline and every fixture team that a token study can show (2-D)."""
    res = client.app.state.resources  # type: ignore[attr-defined]
    conditions: list[dict] = [{"name": "baseline", "baseline": True}]
    for role, team_id in teams.items():
        if res.teams[team_id].comm_dim == 2:
            conditions.append({"name": role, "team": team_id})
    return conditions


@pytest.fixture
def lab(
    installed: tuple[Path, Path], database_url: str, embedder: object, teams: dict[str, str]
) -> Iterator[TestClient]:
    """The service at its defaults (the API open), with a lab's jsPsych page allowed to
    call it from another origin (so that a browser key exists to be copied)."""
    app = create_app(make_settings(installed, database_url, cors_origins=[LAB]))
    app.state.resources._embedder = embedder  # the session's loaded MiniLM
    with TestClient(app) as client:
        yield client
    app.state.engine.dispose()


def public_api(client: TestClient, admin: dict[str, str], caller: str) -> PublicApi:
    """The API as a participant reaches it: with no key, or with the lab's browser key."""
    if caller == "no key":
        return PublicApi(client, {})
    made = client.post(
        "/api/v1/api-keys", json={"label": "jsPsych", "origins": [LAB]}, headers=admin
    )
    assert made.status_code == 201, made.text
    return PublicApi(client, {"Authorization": f"Bearer {made.json()['key']}", "Origin": LAB})


def the_old_api(monkeypatch: pytest.MonkeyPatch) -> None:
    """The API as it was: every team, every language token (and, for games, every picture)."""
    monkeypatch.setattr(disclosure, "in_use", lambda session: disclosure.InUse())


# What a participant can read does not depend on the database: these run on SQLite only.
@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize("caller", CALLERS)
def test_own_pages_and_the_public_api_leave_a_solver_at_chance(
    lab: TestClient, admin: dict[str, str], teams: dict[str, str], caller: str
) -> None:
    conditions = two_d_conditions(lab, teams)
    assert {"baseline", "human", "human-spoken"} <= {c["name"] for c in conditions}
    score = run_study(lab, admin, conditions, public_api(lab, admin, caller))
    assert set(score.trials) == {c["name"] for c in conditions}
    for group, trials in score.trials.items():
        assert trials == PARTICIPANTS_PER_GROUP * TRIALS
        # The solver reads the maps: it answers every attention check from memory...
        checks = score.memory_on_checks[group]
        assert checks.right == checks.trials == PARTICIPANTS_PER_GROUP * CHECKS, group
        # ...but nothing on any page, nor anything the API tells this caller, places a class
        # whose "?" must be interpreted.
        assert group not in score.memory_used, (group, score.memory_used.get(group))
        assert group not in score.api_used, (group, score.api_used.get(group))
        assert score.solver[group].at_chance(), (group, score.solver[group])
        for name, tally in score.tricks[group].items():
            assert tally.at_chance(), (group, name, tally)
    overall = (
        sum(t.right for t in score.solver.values()),
        sum(t.trials for t in score.solver.values()),
    )
    assert overall[1] >= 160 and overall[0] <= 0.55 * overall[1], overall
    # No two pictures of the study's trials, or of trials and preview, share their bytes.
    pictures = score.trial_images + score.preview_images
    assert len(pictures) == len(score.trials) * PARTICIPANTS_PER_GROUP * (TRIALS + CHECKS) * 2 + 2
    assert len(set(pictures)) == len(pictures)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize("caller", CALLERS)
def test_the_solver_beats_chance_through_the_old_api(
    lab: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
    caller: str,
) -> None:
    """The API that served every team and token: the study's map drawn for other pictures
    labels the participant's hidden pair, and the label words' tokens are the baseline's."""
    the_old_api(monkeypatch)
    conditions = two_d_conditions(lab, teams)
    score = run_study(lab, admin, conditions, public_api(lab, admin, caller))
    for group in score.trials:
        used = score.api_used[group]
        assert used.trials == score.trials[group] and used.right >= 0.8 * used.trials, used
        solver = score.solver[group]
        assert not solver.at_chance() and solver.right > solver.trials / 2, (group, solver)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_the_solver_beats_chance_on_a_leaky_design(
    lab: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The old design: trials alternate between two pairs and each map labels every class
    but its own trial's pair, so a class held out in one trial is labeled in another."""
    honest = start.participant_trials

    def leaky(study: Study, cond: Condition, slot: int, res: Resources) -> list[TrialSpec]:
        source = design.token_source(study, cond, res)
        mixed = [
            a if i % 2 == 0 else b
            for i, (a, b) in enumerate(
                zip(honest(study, cond, slot, res), honest(study, cond, slot + 1, res), strict=True)
            )
        ]
        for spec in mixed:
            if not spec.attention:
                spec.labelled_tokens = source.labeled(
                    (str(spec.target_class), str(spec.distractor_class))
                )
        return mixed

    monkeypatch.setattr(start, "participant_trials", leaky)
    score = run_study(
        lab,
        admin,
        [{"name": "baseline", "baseline": True}, {"name": "human", "team": teams["human"]}],
        public_api(lab, admin, "no key"),
    )
    for group in ("baseline", "human"):
        used = score.memory_used[group]
        assert used.trials >= score.trials[group] / 2 and used.right == used.trials, used
        solver = score.solver[group]
        assert not solver.at_chance() and solver.right > solver.trials / 2, (group, solver)


def test_keyed_pictures_look_the_same_but_have_their_own_bytes() -> None:
    import io

    from PIL import Image

    from app.services.assets import images

    rng = np.random.default_rng(0)
    picture = rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8)
    picture[0, :4] = [[0, 0, 0], [255, 255, 255], [0, 255, 0], [255, 0, 255]]  # the clipped ends
    public = images.png_bytes(picture)
    keyed = {key: images.keyed_png_bytes(picture, key) for key in ("a", "b", "c", "d")}
    assert keyed["a"] == images.keyed_png_bytes(picture, "a")  # stable per key
    assert len(set(keyed.values())) == 4 and public not in keyed.values()
    for png in keyed.values():
        decoded = np.asarray(Image.open(io.BytesIO(png))).astype(int)
        moved = np.abs(decoded - picture.astype(int))
        assert moved.max() == 1 and 1 <= (moved > 0).sum() <= images.MARKED_VALUES
        assert Image.open(io.BytesIO(png)).info == {}  # no metadata


# --- game listener rounds -------------------------------------------------------------------

GAME_ROUNDS = 20
GAME_PEOPLE = 8
"""Participants per condition: 160 listener rounds each, as the issue asks."""
FEEDBACK_TARGET = re.compile(
    r'id="(?:picked|meant)">\s*<img class="pixel" src="/p/[^/]+/img/([^"]+)\.png"'
)
NEXT_ROUND = re.compile(r'id="next" href="(/p/[^"]+)"')


@dataclass
class Feedback:
    """What one participant's feedback pages showed so far: the target's position and class."""

    positions: list[int] = field(default_factory=list)
    classes: list[str] = field(default_factory=list)

    def least_used_position(self, k: int) -> int:
        """The position with the most rounds left, if positions were dealt evenly."""
        counts = [self.positions.count(p) for p in range(k)]
        return counts.index(min(counts))

    def least_used_class(self, shown: list[str]) -> int:
        """The picture whose class was the target least often (most rounds left)."""
        counts = [self.classes.count(c) for c in shown]
        return counts.index(min(counts))


def game_api_guess(api: PublicApi, pictures: list[bytes], current: SeenMap) -> int | None:
    """Match the round's pictures to public ids, then ask every 2-D team the API lists what it
    says about each; the picture whose token lands on the page's "?" is the target."""
    ids = [api.match(picture) for picture in pictures]
    if any(i is None for i in ids) or current.marker is None:
        return None
    for team in [t["id"] for t in api.teams() if t["comm_dim"] == 2]:
        for i in range(len(ids)):
            drawn = api.post("/api/v1/speaker/map", {"team": team, "image_ids": ids, "target": i})
            if drawn is None:
                break
            said = SeenMap(
                {c: tuple(p) for c, p in drawn["labeled"].items()}, tuple(drawn["token"])
            )
            carry = align(said, current)
            if carry is not None and math.dist(carry(said.marker), current.marker) <= 1.0:
                return i
    return None


def run_game(
    client: TestClient, admin: dict[str, str], conditions: list[dict], api: PublicApi
) -> dict[str, Tally]:
    """Every listener round of a k = 2 game study, played by the solver: per trick, its score
    over all conditions; "solver" is the API's answer where it has one, else the count."""
    made = client.post(
        "/api/v1/studies",
        json={
            "name": "Game",
            "kind": "game",
            "roles": "listener",
            "candidates": 2,
            "trials_per_participant": GAME_ROUNDS,
            "conditions": conditions,
        },
        headers=admin,
    )
    assert made.status_code == 201, made.text
    res = client.app.state.resources  # type: ignore[attr-defined]
    tricks = {name: Tally() for name in ("solver", "api", "position count", "class count")}
    for n in range(GAME_PEOPLE * len(conditions)):
        page = enter(client, made.json()["slug"], workerId=f"G{n}", assignmentId=f"A{n}", hitId="H")
        client.post(f"{page}/consent", data={"agree": "yes"})
        html = client.post(f"{page}/start").text
        seen = Feedback()
        while (action := TRIAL_FORM.search(html)) is not None:
            keys = CHOICE.findall(html)
            pictures = [client.get(url).content for url in IMAGE_URL.findall(html)]
            (current,) = read_maps(html)
            with Session(client.app.state.engine) as session:  # type: ignore[attr-defined]
                trial = session.scalars(
                    select(Trial).where(Trial.public_id == action.group(1).rsplit("/", 1)[1])
                ).one()
                right = trial.image_ids.index(str(trial.target_image))
                # What a person sees: which picture shows which class.
                classes = [res.image_class(i) for i in trial.image_ids]
            asked = game_api_guess(api, pictures, current)
            counted = seen.least_used_position(len(keys))
            tricks["position count"].add(counted == right)
            tricks["class count"].add(seen.least_used_class(classes) == right)
            if asked is not None:
                tricks["api"].add(asked == right)
            guess = counted if asked is None else asked
            tricks["solver"].add(guess == right)
            feedback = client.post(action.group(1), data={"choice": keys[guess]}).text
            (target_key,) = FEEDBACK_TARGET.findall(feedback)[-1:]
            seen.positions.append(keys.index(target_key))
            seen.classes.append(classes[keys.index(target_key)])
            html = client.get(NEXT_ROUND.search(feedback).group(1)).text  # type: ignore[union-attr]
    return tricks


@pytest.fixture
def game_lab(
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811 - the fixture
    database_url: str,
    embedder: object,
) -> Iterator[TestClient]:
    """The game's committed teams on the service at its defaults, with a lab's page allowed."""
    settings = make_settings(installed, database_url, models_dir=game_models, cors_origins=[LAB])
    app = create_app(settings)
    app.state.resources._embedder = embedder
    with TestClient(app) as client:
        yield client
    app.state.engine.dispose()


GAME_CONDITIONS = [
    {"name": "two-d", "team": SPEAKS_2D},
    {"name": "language", "team": LISTENS_AND_SPEAKS},
]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.parametrize("caller", CALLERS)
def test_game_listener_rounds_leave_a_solver_at_chance(
    game_lab: TestClient, admin: dict[str, str], caller: str
) -> None:
    tricks = run_game(game_lab, admin, GAME_CONDITIONS, public_api(game_lab, admin, caller))
    assert tricks["api"].trials == 0  # no picture is a public one, no agent of the study answers
    for name, tally in tricks.items():
        if name != "api":
            assert tally.trials == GAME_PEOPLE * GAME_ROUNDS * len(GAME_CONDITIONS), name
            assert tally.at_chance(), (name, tally)
    solver = tricks["solver"]
    assert solver.trials >= 160 and solver.right <= 0.55 * solver.trials, solver


def the_old_game(monkeypatch: pytest.MonkeyPatch) -> None:
    """The game as it was: every picture public, and each participant's target positions
    dealt exactly evenly over their rounds of each role."""
    everything = lambda self, split: np.ones(len(self.split(split)), dtype=bool)  # noqa: E731
    monkeypatch.setattr(Resources, "public_pictures", everything)
    monkeypatch.setattr(Resources, "study_pictures", everything)
    honest = design.game_order

    def evenly(study: Study, group: int, slot: int, holdout: Any) -> list[design.GameRound]:
        rounds = honest(study, group, slot, holdout)
        k = int(study.config["candidates"])
        rng = np.random.default_rng([group, slot])
        for role in design.ROLES:
            mine = [i for i, played in enumerate(rounds) if played.role == role]
            for i, position in zip(mine, rng.permutation([j % k for j in range(len(mine))])):
                rounds[i] = replace(rounds[i], target_position=int(position))
        return rounds

    monkeypatch.setattr(design, "game_order", evenly)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_the_game_solver_wins_on_the_old_service(
    game_lab: TestClient, admin: dict[str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    the_old_api(monkeypatch)
    the_old_game(monkeypatch)
    tricks = run_game(game_lab, admin, GAME_CONDITIONS, public_api(game_lab, admin, "no key"))
    counted, asked = tricks["position count"], tricks["api"]
    assert not counted.at_chance() and counted.right > counted.trials / 2, counted
    # The 2-D team answers through the API about the very pictures shown; the 3-D one cannot.
    assert asked.trials == GAME_PEOPLE * GAME_ROUNDS and asked.right >= 0.9 * asked.trials, asked
    assert tricks["solver"].right > 0.7 * tricks["solver"].trials, tricks["solver"]
