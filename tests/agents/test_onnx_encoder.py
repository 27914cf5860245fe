"""MiniLM on ONNX Runtime: the same embeddings and choices as torch, its cache, its fallbacks.

One export is made for the module (into a throwaway cache, from the torch model the
module loads once); the tests that need a cache of their own copy it.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from agents import features, language, onnx_encoder, team
from agents.onnx_encoder import MODEL_FILE, SIDECAR_FILE

# fmt: off
WORDS = (
    "a", "the", "small", "big", "red", "grey", "furry", "wet", "shiny", "wooden", "old", "tiny",
    "cat", "kitten", "dog", "puppy", "bird", "frog", "toad", "horse", "pony", "deer", "plane",
    "jet", "car", "truck", "ship", "boat", "on", "in", "left", "right", "of", "picture",
    "flying", "over", "sea", "road", "Über", "naïve", "🚚", ",", ".", "!", "?",
)
# fmt: on
FP32 = f"{onnx_encoder.STEM}-fp32"
TEAM = "teams/proto-bert-direct-all-s0"


def captions(n: int = 200, seed: int = 0) -> list[str]:
    """``n`` captions of 1 to 40 words (class names, synonyms, other words, punctuation)."""
    rng = np.random.default_rng(seed)
    return [" ".join(rng.choice(WORDS, rng.integers(1, 41))) for _ in range(n)]


@pytest.fixture(scope="module")
def torch_encoder() -> language.SentenceEncoder:
    return language.SentenceEncoder(language.EncoderConfig(backend="torch"))


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx-cache")


def onnx_on(
    cache_dir: Path, model: object | None = None, **config: object
) -> language.SentenceEncoder:
    """An ONNX encoder on ``cache_dir``; ``model``: the loaded torch model to export from."""
    encoder = language.SentenceEncoder(language.EncoderConfig(cache_dir=cache_dir, **config))
    if model is not None:
        encoder.__dict__["model"] = model  # the module's loaded model, not a second load
    return encoder


@pytest.fixture(scope="module")
def onnx(cache: Path, torch_encoder: language.SentenceEncoder) -> language.SentenceEncoder:
    encoder = onnx_on(cache, torch_encoder.model, threads=1)  # module-wide: one thread, as CI
    assert encoder.load() == "onnx"
    return encoder


@pytest.fixture(scope="module")
def reference(torch_encoder: language.SentenceEncoder) -> np.ndarray:
    """``SentenceTransformer.encode`` of the 200 captions, (200, 384)."""
    return torch_encoder.library_encode(captions())


def copy_cache(cache: Path, tmp_path: Path) -> Path:
    shutil.copytree(cache / FP32, tmp_path / FP32)
    return tmp_path


def corrupt(path: Path) -> None:
    payload = bytearray(path.read_bytes())
    payload[len(payload) // 2] ^= 0xFF  # one byte in the weights: still a loadable file
    path.write_bytes(bytes(payload))


def test_onnx_gives_what_sentence_transformers_gives(onnx, reference):
    texts = captions()
    assert {1, 40} <= {len(text.split(" ")) for text in texts} <= set(range(1, 41))
    np.testing.assert_allclose(onnx.encode(texts), reference, rtol=0, atol=1e-5)  # batches of 64
    np.testing.assert_allclose(onnx.encode(texts, batch_size=7), reference, rtol=0, atol=1e-5)
    lone = np.concatenate([onnx.encode([text]) for text in texts[:20]])  # unpadded
    np.testing.assert_allclose(lone, reference[:20], rtol=0, atol=1e-5)
    assert onnx.encode([]).shape == (0, 384)


def test_a_team_listening_to_onnx_tokens_chooses_as_with_torch(onnx, torch_encoder):
    texts = captions()
    listener = team.load_team(TEAM)
    test_x = features.load_features().test  # (10000, 10)
    pairs = np.random.default_rng(1).choice(len(test_x), (len(texts), 2), replace=False)
    candidates = test_x[pairs]  # (200, 2, 10)
    chosen = {}
    for name, encoder in (("onnx", onnx), ("torch", torch_encoder)):
        tokens = language.load_embedder("bert", encoder=encoder).embed(texts)  # (200, 3)
        probabilities = listener.listen(listener.language_messages(tokens), candidates)
        chosen[name] = np.asarray(probabilities)  # (200, 2)
    np.testing.assert_array_equal(chosen["onnx"].argmax(1), chosen["torch"].argmax(1))
    np.testing.assert_allclose(chosen["onnx"], chosen["torch"], atol=1e-4)


def test_a_second_load_reuses_the_cached_export(onnx, cache):
    before = (cache / FP32 / MODEL_FILE).stat()
    again = onnx_on(cache)  # no torch model to export from: it must not need one
    assert again.load() == "onnx"
    assert "model" not in again.__dict__  # neither exported nor loaded through torch
    after = (cache / FP32 / MODEL_FILE).stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    texts = captions(8)
    np.testing.assert_array_equal(again.encode(texts), onnx.encode(texts))


def test_threads_default_to_torchs_and_can_be_set(cache, onnx):
    default = onnx_on(cache)
    assert default.onnx is not None and default.onnx.threads == 1  # conftest: torch runs on one
    two = onnx_on(cache, threads=2)
    assert two.onnx is not None and two.onnx.threads == 2
    assert two.onnx.session.get_session_options().intra_op_num_threads == 2


def test_a_corrupt_export_is_made_again(cache, tmp_path, torch_encoder, reference, caplog):
    mine = copy_cache(cache, tmp_path)
    corrupt(mine / FP32 / MODEL_FILE)
    encoder = onnx_on(mine, torch_encoder.model)
    with caplog.at_level(logging.INFO, logger="agents"):
        assert encoder.load() == "onnx"
    assert (
        "does not match the sha256" in caplog.text
        and "exporting MiniLM to ONNX again" in caplog.text
    )
    assert (
        onnx_encoder.check(mine / FP32, onnx_encoder.source_identity(language.model_path(), "fp32"))
        is None
    )
    np.testing.assert_allclose(encoder.encode(captions()[:16]), reference[:16], atol=1e-5)


def refuse_to_export(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise RuntimeError("exporting is not supported here")

    monkeypatch.setattr(onnx_encoder.torch.onnx, "export", refuse)


def fallback_lines(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "not ONNX Runtime" in r.getMessage()]


@pytest.mark.parametrize("damage", ["corrupt", "delete"])
def test_a_damaged_export_that_cannot_be_remade_is_refused_and_torch_runs(
    damage, cache, tmp_path, torch_encoder, monkeypatch, caplog
):
    mine = copy_cache(cache, tmp_path)
    path = mine / FP32 / MODEL_FILE
    if damage == "corrupt":
        corrupt(path)
    else:
        path.unlink()
    refuse_to_export(monkeypatch)
    encoder = onnx_on(mine, torch_encoder.model)
    assert encoder.load() == "torch"
    (line,) = fallback_lines(caplog)
    problem = "does not match the sha256" if damage == "corrupt" else f"{path} is missing"
    assert problem in line and "exporting it again failed" in line and "not supported" in line
    texts = captions(8)
    np.testing.assert_array_equal(encoder.encode(texts), torch_encoder.encode(texts))


def test_a_missing_export_that_cannot_be_made_falls_back_to_torch(
    tmp_path, torch_encoder, monkeypatch, caplog
):
    refuse_to_export(monkeypatch)
    encoder = onnx_on(tmp_path, torch_encoder.model)
    assert encoder.load() == "torch"
    (line,) = fallback_lines(caplog)
    assert "the export failed" in line and "not supported here" in line
    texts = captions(4)
    np.testing.assert_array_equal(encoder.encode(texts), torch_encoder.encode(texts))


def test_without_onnxruntime_torch_runs(cache, torch_encoder, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime fails
    encoder = onnx_on(cache, torch_encoder.model)
    assert encoder.load() == "torch"
    (line,) = fallback_lines(caplog)
    assert "onnxruntime is not installed" in line


def test_an_export_of_other_weights_or_versions_is_stale(cache, tmp_path):
    mine = copy_cache(cache, tmp_path)
    source = onnx_encoder.source_identity(language.model_path(), "fp32")
    assert onnx_encoder.check(mine / FP32, source) is None
    sidecar = mine / FP32 / SIDECAR_FILE
    recorded = json.loads(sidecar.read_text())
    recorded["source"]["model_sha256"] = "0" * 64
    recorded["source"]["torch"] = "1.8.1"
    sidecar.write_text(json.dumps(recorded))
    problem = onnx_encoder.check(mine / FP32, source)
    assert (
        problem is not None and "other weights or library versions (model_sha256, torch)" in problem
    )
    sidecar.write_text("{not json")
    assert "not a readable export sidecar" in str(onnx_encoder.check(mine / FP32, source))
    sidecar.unlink()
    assert "no ONNX export" in str(onnx_encoder.check(mine / FP32, source))


def test_the_torch_backend_never_touches_the_cache(tmp_path, torch_encoder):
    encoder = language.SentenceEncoder(
        language.EncoderConfig(backend="torch", cache_dir=tmp_path / "onnx")
    )
    encoder.__dict__["model"] = torch_encoder.model
    assert encoder.backend == "torch" and encoder.load() == "torch"
    assert encoder.onnx is None and not (tmp_path / "onnx").exists()


def test_int8_is_an_option_close_to_fp32(cache, onnx, reference):
    int8 = onnx_on(cache, onnx.model, backend="onnx-int8")
    assert int8.load() == "onnx-int8"
    sidecar = json.loads((cache / f"{onnx_encoder.STEM}-int8" / SIDECAR_FILE).read_text())
    assert sidecar["variant"] == "int8" and "onnxruntime" in sidecar["source"]
    quantized = int8.encode(captions())
    cosine = (quantized * reference).sum(axis=1)  # both normalized
    assert cosine.min() > 0.9 and not np.allclose(quantized, reference, atol=1e-5)
