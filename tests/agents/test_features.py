"""The feature pipeline end to end on a small subset, and resuming a build."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents import data, features, registry

TINY = features.FeatureConfig(width=4, epochs=2, batch_size=16, pca_dims=10, threads=1)


@pytest.fixture
def tiny_cache(tmp_path, image_tree_tarball):
    root = tmp_path / "data"
    data.import_path(image_tree_tarball(), root)
    return root


def test_build_saves_classifier_pca_and_10d_features(tmp_path, tiny_cache):
    models = tmp_path / "models"
    metrics = features.build(TINY, tiny_cache, models, tmp_path / "ckpt")
    assert 0.0 <= metrics["test_accuracy"] <= 1.0 and metrics["epochs"] == 2
    loaded = features.load_features(models)
    assert loaded.train.shape == (30, 10) and loaded.test.shape == (20, 10)
    np.testing.assert_array_equal(loaded.test_labels, np.repeat(np.arange(10), 2))
    pca = registry.find("features/pca", models)
    assert loaded.pca_sha256 == pca.sha256
    # The stored features are the PCA projection of the classifier's penultimate layer.
    _, weights = registry.load("features/classifier", root=models)
    model = features.ResNet9(TINY.width)
    model.load_state_dict(weights)
    _, p = registry.load(pca, root=models)
    raw = features.extract(model, np.asarray(data.load_split("test", tiny_cache).images))
    projected = features.project(raw, p["mean"].numpy(), p["components"].numpy())
    np.testing.assert_allclose(projected, loaded.test, atol=1e-4)


def test_training_resumes_from_its_checkpoint(tmp_path, tiny_cache):
    train, test = data.load_split("train", tiny_cache), data.load_split("test", tiny_cache)
    ckpt = tmp_path / "ckpt"
    one = features.FeatureConfig(**{**TINY.__dict__, "epochs": 2})
    full, _ = features.train_classifier(one, train, test, ckpt)
    state = json.loads((ckpt / "state.json").read_text())
    assert state["epoch"] == 2
    resumed, _ = features.train_classifier(one, train, test, ckpt)  # nothing left to do
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_pca_is_orthonormal_and_ordered():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 20)) * np.linspace(5, 0.1, 20)
    mean, components, ratio = features.fit_pca(x.astype(np.float32), 10)
    np.testing.assert_allclose(components @ components.T, np.eye(10), atol=1e-5)
    assert np.all(np.diff(ratio) <= 1e-7)
    with pytest.raises(ValueError, match="PCA needs"):
        features.fit_pca(x[:, :5], 10)


def test_augment_outputs_are_crops_of_the_padded_image_or_their_mirrors():
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(16, 3, 32, 32)
    out = features.augment(x, generator)
    assert out.shape == x.shape
    padded = torch.nn.functional.pad(x, (4, 4, 4, 4), mode="reflect")
    for i in range(len(x)):
        windows = [padded[i, :, dy : dy + 32, dx : dx + 32] for dy in range(9) for dx in range(9)]
        assert any(torch.equal(out[i], w) or torch.equal(out[i], w.flip(2)) for w in windows)


def test_missing_features_name_the_fix(tmp_path):
    with pytest.raises(registry.ArtifactError, match="protocomm features build"):
        features.load_features(tmp_path)
