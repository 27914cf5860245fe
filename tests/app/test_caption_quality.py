"""Caption data quality: three visible, different labels, and a caption-texts.csv that
`protocomm train --captions` reads back exactly (no spreadsheet quoting, no workers who
failed an attention check unless asked for)."""

from __future__ import annotations

import csv
import io
import json
import re
import sys
import unicodedata
from pathlib import Path

import pytest
import regex
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from study_helpers import TRIAL_FORM, consent_and_start, create_study, enter

from agents import data, evaluation
from app import cli
from app.config import Settings
from app.services.errors import Invalid
from app.services.participation.runs import clean_labels
from app.services.text.plain import invisible, plain_text, visible_text

CHECK = re.compile(r"type the word <strong>(\w+)</strong>")
INVISIBLE = [
    "\u200b",  # zero-width space
    "\u200c",  # zero-width non-joiner
    "\u200d",  # zero-width joiner
    "\u2060",  # word joiner
    "\ufeff",  # byte order mark
    "\u00ad",  # soft hyphen
    "\u202e",  # right-to-left override
    "\u2066",  # left-to-right isolate
    "\u200f",  # right-to-left mark
    "\u3164",  # Hangul filler
    "\ufe0f",  # variation selector 16
    "\U000e0041",  # tag letter A
]


# --- normalization ------------------------------------------------------------------------


@pytest.mark.parametrize("ch", INVISIBLE)
def test_invisible_characters_are_removed(ch: str) -> None:
    assert visible_text(f"{ch}c{ch}a{ch}t{ch}", "label 1") == "cat"
    assert visible_text(ch * 3, "label 1") == ""


def test_nfkc_and_whitespace() -> None:
    assert visible_text("Ｃａｔ", "label 1") == "Cat"  # full-width letters
    assert visible_text("ﬁsh", "label 1") == "fish"  # ligature
    assert visible_text("\u00a0\u3000 big\u2003\u00a0dog\n", "label 1") == "big dog"
    assert visible_text("e\u200b\u0301", "label 1") == "\u00e9"  # composed once joined
    assert visible_text(" \t\u00a0\u2028 ", "label 1") == ""


def test_plain_text_guarantees_are_kept() -> None:
    with pytest.raises(Invalid, match="label 2 is not valid Unicode"):
        visible_text("cat\ud800", "label 2")
    assert visible_text("a\x00b\x9bc\x7f", "label 1") == "abc"
    assert plain_text("a\u200bb", "caption") == "a\u200bb"  # the listener's captions: as before


def test_every_default_ignorable_character_is_invisible() -> None:
    """The hand-kept ranges plus category Cf cover Unicode's Default_Ignorable_Code_Point."""
    ignorable = regex.compile(r"\p{Default_Ignorable_Code_Point}")
    missed = [
        hex(point)
        for point in range(sys.maxunicode + 1)
        if ignorable.match(chr(point)) and not invisible(chr(point))
    ]
    assert missed == []


@given(st.text(max_size=30))
def test_visible_text_is_stable_and_visible(text: str) -> None:
    try:
        once = visible_text(text, "label 1")
    except Invalid:
        return  # a lone surrogate
    assert visible_text(once, "label 1") == once
    assert once == unicodedata.normalize("NFKC", once) == once.strip()
    assert not any(invisible(ch) or unicodedata.category(ch) == "Cc" for ch in once)


# --- three different labels ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("labels", "message"),
    [
        (["airplane", "airplane", "airplane"], "label 2 repeats label 1"),
        (["Airplane", "jet", "AIRPLANE"], "label 3 repeats label 1"),
        (["plane", "jet", "JET"], "label 3 repeats label 2"),
        (["straße", "STRASSE", "road"], "label 2 repeats label 1"),  # casefold
        (["ｃａｔ", "cat", "kitten"], "label 2 repeats label 1"),  # NFKC
        (["cat", "c\u200bat\u00ad", "kitten"], "label 2 repeats label 1"),  # invisible
        (["big  dog", "big dog", "puppy"], "label 2 repeats label 1"),
        (["cat", "\u200b", "kitten"], "label 2 is empty"),
        (["\u00a0\u3000", "cat", "kitten"], "label 1 is empty"),
        (["cat", "kitten", "\ufeff\u2060\u3164"], "label 3 is empty"),
    ],
)
def test_labels_must_be_three_visible_different_words(labels: list[str], message: str) -> None:
    with pytest.raises(Invalid, match=message):
        clean_labels(labels, 60)


def test_stored_labels_are_the_normalised_ones() -> None:
    assert clean_labels(["Ｃａｔ\u200b", " ﬁsh ", "big\u00a0dog"], 60) == ["Cat", "fish", "big dog"]
    assert clean_labels(["cat", "cats", "Kitten"], 60) == ["cat", "cats", "Kitten"]
    assert clean_labels(["㎏", "b", "c"], 2) == ["kg", "b", "c"]
    with pytest.raises(Invalid, match="label 1 is longer than 5"):
        clean_labels(["㎏㎏㎏", "b", "c"], 5)  # the limit holds for what is stored: "kgkgkg"


# --- the participant's page ---------------------------------------------------------------


def caption_study(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    body: dict[str, object] = {
        "name": "Captions",
        "kind": "caption",
        "trials_per_participant": 3,
        "classes": ["cat", "ship", "frog"],
        "conditions": [],
    }
    body.update(spec)
    return create_study(client, admin, **body)


def test_the_page_says_what_is_wrong_and_keeps_what_was_typed(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = caption_study(client, admin)
    page = enter(client, study["slug"], participant="dup")
    consent_and_start(client, page)
    action = TRIAL_FORM.search(client.get(page).text).group(1)  # type: ignore[union-attr]
    same = client.post(
        action, data={"label_1": "airplane", "label_2": "airplane", "label_3": "Airplane"}
    )
    assert same.status_code == 422
    assert "label 2 repeats label 1: give three different words" in same.text
    assert same.text.count('value="airplane"') == 2 and 'value="Airplane"' in same.text
    hidden = client.post(action, data={"label_1": "dog", "label_2": "\u200b", "label_3": "pup"})
    assert hidden.status_code == 422 and "label 2 is empty" in hidden.text
    assert 'value="dog"' in hidden.text and 'value="pup"' in hidden.text
    assert "Picture 1 of 3" in client.get(page).text  # nothing was recorded
    export = f"/api/v1/studies/{study['id']}/export/captions.csv?include_partial=true"
    assert client.get(export, headers=admin).text.count("\n") == 1  # the header only
    ok = client.post(action, data={"label_1": "Ｄｏｇ\u200b", "label_2": "ﬁdo", "label_3": "pup"})
    assert ok.status_code == 200
    row = next(csv.DictReader(io.StringIO(client.get(export, headers=admin).text)))
    assert (row["label_1"], row["label_2"], row["label_3"]) == ("Dog", "fido", "pup")


# --- caption-texts.csv: the training file -------------------------------------------------

HOSTILE = [
    ["-2+3", "=1", "+cmd|' /C calc'!A0"],
    ['say "cheese"', "a, b, c", "line\nbreak"],
    ["naïve café", "🐱 кошка 猫", "ﬁsh\u200b"],
    ["@SUM(A1:A9)", "'quoted'", "\t tab\r"],
]
"""Labels as typed: formula starts, quotes, commas, a newline, non-ASCII and emoji."""
STORED = {"line\nbreak": "line break", "ﬁsh\u200b": "fish", "\t tab\r": "tab"}
"""What those labels are stored (and exported) as, where that differs from what was typed."""


def run_participant(
    client: TestClient, slug: str, worker: str, triples: list[list[str]], pass_check: bool
) -> list[list[str]]:
    """Answer every trial; returns the labels given to the scored (non-check) trials in order."""
    page = enter(client, slug, participant=worker)
    consent_and_start(client, page)
    answered: list[list[str]] = []
    while action := TRIAL_FORM.search(html := client.get(page).text):
        check = CHECK.search(html)
        if check:
            labels = [check.group(1) if pass_check else "wrong", "check", "word"]
        else:
            labels = triples[len(answered) % len(triples)]
            answered.append(labels)
        form = {f"label_{i + 1}": v for i, v in enumerate(labels)}
        assert client.post(action.group(1), data=form).status_code == 200, labels
    return answered


def expected_texts(
    client: TestClient, admin: dict[str, str], study_id: int, answers: dict[str, list[list[str]]]
) -> dict[int, list[str]]:
    """Class index -> the stored labels, from what each worker typed and captions.csv's classes."""
    url = f"/api/v1/studies/{study_id}/export/captions.csv"
    rows = list(csv.DictReader(io.StringIO(client.get(url, headers=admin).text)))
    texts: dict[int, list[str]] = {}
    for worker, typed in answers.items():
        scored = [r for r in rows if r["worker_id"] == worker and r["attention_check"] == "0"]
        assert len(scored) == len(typed)
        for row, labels in zip(scored, typed):
            cls = data.CLASSES.index(row["class"])
            texts.setdefault(cls, []).extend(STORED.get(label, label) for label in labels)
    return {cls: sorted(t) for cls, t in texts.items()}


def read_back(client: TestClient, admin: dict[str, str], url: str, path: Path) -> dict:
    """Download ``url`` to ``path`` and read it with `protocomm train --captions`'s reader."""
    response = client.get(url, headers=admin)
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/csv")
    path.write_bytes(response.content)
    return {cls: sorted(t) for cls, t in evaluation.load_captions(path).items()}


def test_caption_texts_read_back_exactly_without_failed_workers(
    client: TestClient, admin: dict[str, str], tmp_path: Path
) -> None:
    study = caption_study(client, admin, trials_per_participant=4, attention_checks=1)
    good = run_participant(client, study["slug"], "good", HOSTILE, pass_check=True)
    run_participant(client, study["slug"], "careless", [["fails", "the", "check"]], False)
    url = f"/api/v1/studies/{study['id']}/export/caption-texts.csv"
    kept = read_back(client, admin, url, tmp_path / "default.csv")
    assert kept == expected_texts(client, admin, study["id"], {"good": good})
    all_labels = {t for texts in kept.values() for t in texts}
    assert {"-2+3", "=1", "+cmd|' /C calc'!A0", "@SUM(A1:A9)", "'quoted'"} <= all_labels
    assert {'say "cheese"', "a, b, c", "naïve café", "🐱 кошка 猫", "line break"} <= all_labels
    assert not {"fails", "wrong", "check"} & all_labels
    assert (tmp_path / "default.csv").read_bytes().startswith(b"class,text\n")  # no BOM
    everyone = read_back(client, admin, f"{url}?include_failed_checks=true", tmp_path / "all.csv")
    careless = [["fails", "the", "check"]] * 4
    both = expected_texts(client, admin, study["id"], {"good": good, "careless": careless})
    assert everyone == both and "fails" in {t for texts in everyone.values() for t in texts}
    # captions.csv stays safe to open in a spreadsheet.
    sheet = client.get(f"/api/v1/studies/{study['id']}/export/captions.csv", headers=admin).text
    assert "'-2+3" in sheet and "'=1" in sheet and "'@SUM" in sheet


def test_a_team_trains_on_the_exported_captions(
    client: TestClient,
    admin: dict[str, str],
    settings: Settings,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`protocomm train --captions caption-texts.csv` with a tiny budget, on the service's data."""
    study = caption_study(client, admin, trials_per_participant=10, classes=list(data.CLASSES))
    labels = [[f"-{i}+3", f"={i} naïve", f"🐱 {i}"] for i in range(10)]
    run_participant(client, study["slug"], "trainer", labels, pass_check=True)
    path = tmp_path / "caption-texts.csv"
    url = f"/api/v1/studies/{study['id']}/export/caption-texts.csv"
    assert sorted(read_back(client, admin, url, path)) == list(range(10))
    monkeypatch.setenv("PROTOCOMM_MODELS_DIR", str(settings.models_dir))
    argv = ["train", "--method", "proto-bert", "--holdout", "cat", "truck", "--episodes", "100"]
    flags = ["--examples", "20", "--trials", "20", "--captions", str(path), "--no-save"]
    assert cli.main([*argv, *flags]) == 0
    printed = capsys.readouterr().out
    metrics = json.loads(printed[printed.index("{") :])
    assert 0 <= metrics["caption_in"] <= 1 and 0 <= metrics["caption_out"] <= 1
