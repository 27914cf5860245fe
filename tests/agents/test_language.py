"""The real MiniLM model, offline, through the fixed PCA; and the hand-crafted table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents import data, language
from agents.cli import main


@pytest.fixture(scope="module")
def encoder() -> language.SentenceEncoder:
    """The torch backend (the trace); the ONNX one is tested in test_onnx_encoder.py."""
    return language.SentenceEncoder(language.EncoderConfig(backend="torch"))


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


def test_minilm_loads_offline_and_ranks_puppy_near_dog(encoder, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    raw = encoder.encode(["puppy", "dog", "ship"])
    assert raw.shape == (3, 384)
    assert float(raw[0] @ raw[1]) > float(raw[0] @ raw[2])


def test_traced_encode_gives_what_sentence_transformers_gives(encoder):
    rng = np.random.default_rng(0)
    words = ["cat", "a", "very", "small", "grey", "kitten", "über", "🚚", "on", "the", "left"]
    texts = [" ".join(rng.choice(words, rng.integers(1, 40))) for _ in range(150)] + ["x"]
    assert encoder.traced is not None
    mine = encoder.encode(texts)  # three batches of 64, longest first, back in order
    theirs = encoder.model.encode(texts, batch_size=64, convert_to_numpy=True)
    np.testing.assert_array_equal(mine, theirs)
    # Alone, the caption is padded to another length than in its batch of 64, so the matrix
    # products take other shapes; on some CPUs (AVX2) that moves the last bits (8e-8 seen).
    np.testing.assert_allclose(encoder.encode(texts[7:8]), theirs[7:8], rtol=0, atol=1e-6)
    assert encoder.encode([]).shape == (0, 384)


def test_a_failed_trace_falls_back_to_sentence_transformers(encoder, monkeypatch, caplog):
    def refuse(*args, **kwargs):
        raise RuntimeError("tracing is not supported here")

    untraced = language.SentenceEncoder(language.EncoderConfig(backend="torch"))
    untraced.__dict__["model"] = encoder.model  # the loaded model, without loading it again
    monkeypatch.setattr(language.torch.jit, "trace", refuse)
    assert untraced.traced is None
    assert "MiniLM runs untraced" in caplog.text and "not supported" in caplog.text
    texts = ["puppy", "a dog on the grass"]
    np.testing.assert_array_equal(untraced.encode(texts), encoder.encode(texts))


def test_committed_pca_keeps_the_ranking_in_3d(encoder):
    embedder = language.load_embedder("bert", encoder=encoder)
    puppy, dog, ship = embedder.embed(["puppy", "dog", "ship"])
    assert _distance(puppy, dog) < _distance(puppy, ship)
    tokens = language.label_tokens(embedder)
    assert tokens.shape == (10, 3)
    vehicles = [i for i, c in enumerate(data.CLASSES) if c in data.VEHICLES]
    animals = [i for i, c in enumerate(data.CLASSES) if c in data.ANIMALS]
    # The first component separates vehicles from animals, as in the paper's figure.
    assert tokens[vehicles, 0].min() > tokens[animals, 0].max()


def test_build_pca_is_deterministic_and_matches_the_committed_one(tmp_path, encoder):
    assert len(language.pca_sentences()) == 68
    built = language.build_pca(tmp_path, encoder)
    fresh = language.load_embedder("bert", tmp_path, encoder)
    committed = language.load_embedder("bert", encoder=encoder)
    assert built.metrics["explained_variance"] > 0.3
    np.testing.assert_allclose(fresh.components, committed.components, atol=1e-4)


def test_hand_embedder_is_the_paper_table():
    hand = language.load_embedder("hand")
    np.testing.assert_allclose(
        hand.embed(["plane", "horse"]), [[0.25, 0.9, 0.35], [0.75, 0.25, 0.4]], atol=1e-6
    )
    np.testing.assert_array_equal(hand.embed(["airplane"]), hand.embed(["plane"]))
    with pytest.raises(language.LanguageError, match="knows only"):
        hand.embed(["puppy"])


def test_bad_texts_are_refused():
    hand = language.load_embedder("hand")
    for bad in ([""], ["   "], ["x" * 1001], "dog", [3]):
        with pytest.raises(language.LanguageError):
            hand.embed(bad)  # type: ignore[arg-type]
    with pytest.raises(language.LanguageError, match="unknown embedder"):
        language.load_embedder("glove")


def test_embed_cli_prints_a_3d_token(capsys):
    assert main(["embed", "a small dog", "--embedder", "bert"]) == 0
    line = json.loads(capsys.readouterr().out.strip())
    assert line["text"] == "a small dog" and len(line["token"]) == 3
    assert main(["embed", "puppy", "--embedder", "hand"]) == 2
    assert "knows only" in capsys.readouterr().err


def test_missing_pca_names_the_fix(tmp_path):
    with pytest.raises(Exception, match="protocomm language build"):
        language.load_embedder("bert", tmp_path)
