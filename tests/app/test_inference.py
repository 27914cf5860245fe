"""Nobody can infer an answer from their own pages: a solver that reads only what a
participant's browser gets scores at chance over a whole study, for every condition kind.

The solver sees every page of a run (the public MTurk preview, consent, instructions and
each trial), the SVG maps in them, the image URLs and bytes, the public image endpoint,
and which picture shows which class (what a person sees; looked up in the database). It
tries every trick that needs no understanding of the maps: remembering where each
labeled class was drawn on any page and matching the "?" to it once maps are aligned on
their common labels (or ruling a class out), matching image bytes to the public images,
and regularities of position, class, key order and file size. The same solver scores far
above chance on a deliberately leaky design (each map labels the other pairs' classes,
as the service once did), so this test can fail.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session
from study_helpers import CHOICE, TRIAL_FORM, create_study, enter

from agents import data
from app.models import Condition, Study, Trial
from app.services import design
from app.services.design import TrialSpec
from app.services.resources import Resources

PARTICIPANTS_PER_GROUP = 8  # two rotations of the four default pairs
TRIALS = 6
CHECKS = 2
ALIGN_TOLERANCE = 1.5
"""Drawing units: maps of one space agree this well after alignment (coordinates are
rounded to 0.1); a made-up map does not."""
MATCH_TOLERANCE = 3.0
"""A "?" this close to a remembered labeled point is taken to be that class."""
SVG = re.compile(r"<svg\b.*?</svg>", re.DOTALL)
IMAGE_URL = re.compile(r'src="(/[^"]+\.png)"')
NS = "{http://www.w3.org/2000/svg}"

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
    solver: dict[str, Tally] = field(default_factory=dict)  # memory, else the first picture
    tricks: dict[str, dict[str, Tally]] = field(default_factory=dict)
    trials: dict[str, int] = field(default_factory=dict)
    trial_images: list[bytes] = field(default_factory=list)
    preview_images: list[bytes] = field(default_factory=list)


def public_images(client: TestClient, split: str) -> dict[bytes, str]:
    """Every image the public endpoint serves for the study's split, by its bytes."""
    served = {}
    for cls in data.CLASSES:
        listing = client.get("/api/v1/images", params={"class": cls, "split": split, "limit": 1000})
        for image in listing.json()["images"]:
            served[client.get(f"/images/{image['id']}.png").content] = image["id"]
    return served


def run_study(client: TestClient, admin: dict[str, str], conditions: list[dict]) -> StudyScore:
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


# What a participant can read does not depend on the database: these run on SQLite only.
@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_own_pages_leave_a_solver_at_chance(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    conditions = two_d_conditions(client, teams)
    assert {"baseline", "human", "human-spoken"} <= {c["name"] for c in conditions}
    score = run_study(client, admin, conditions)
    assert set(score.trials) == {c["name"] for c in conditions}
    for group, trials in score.trials.items():
        assert trials == PARTICIPANTS_PER_GROUP * TRIALS
        # The solver reads the maps: it answers every attention check from memory...
        checks = score.memory_on_checks[group]
        assert checks.right == checks.trials == PARTICIPANTS_PER_GROUP * CHECKS, group
        # ...but nothing on any page places a class whose "?" must be interpreted.
        assert group not in score.memory_used, (group, score.memory_used.get(group))
        assert score.solver[group].at_chance(), (group, score.solver[group])
        for name, tally in score.tricks[group].items():
            assert tally.at_chance(), (group, name, tally)
    # No two pictures of the study's trials, or of trials and preview, share their bytes.
    pictures = score.trial_images + score.preview_images
    assert len(pictures) == len(score.trials) * PARTICIPANTS_PER_GROUP * (TRIALS + CHECKS) * 2 + 2
    assert len(set(pictures)) == len(pictures)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_the_solver_beats_chance_on_a_leaky_design(
    client: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The old design: trials alternate between two pairs and each map labels every class
    but its own trial's pair, so a class held out in one trial is labeled in another."""
    honest = design.participant_trials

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

    monkeypatch.setattr(design, "participant_trials", leaky)
    score = run_study(
        client,
        admin,
        [{"name": "baseline", "baseline": True}, {"name": "human", "team": teams["human"]}],
    )
    for group in ("baseline", "human"):
        used = score.memory_used[group]
        assert used.trials >= score.trials[group] / 2 and used.right == used.trials, used
        solver = score.solver[group]
        assert not solver.at_chance() and solver.right > solver.trials / 2, (group, solver)


def test_keyed_pictures_look_the_same_but_have_their_own_bytes() -> None:
    import io

    from PIL import Image

    from app.services import images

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
