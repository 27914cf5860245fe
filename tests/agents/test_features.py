"""The feature pipeline end to end on a small subset, and resuming a build."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents import data, features, registry
from agents.config import build
from agents.errors import ConfigError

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
    full, _ = features.train_classifier(TINY, train, test, ckpt)
    state = json.loads((ckpt / "state.json").read_text())
    assert state["epoch"] == 2
    resumed, _ = features.train_classifier(TINY, train, test, ckpt)  # nothing left to do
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


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"width": 0}, "width: input should be greater than or equal to 1"),
        ({"label_smoothing": 1.0}, "label_smoothing: input should be less than 1"),
        ({"warmup_fraction": 1.5}, "warmup_fraction: input should be less than or equal to 1"),
        ({"width": 1, "pca_dims": 10}, "pca_dims (10) cannot exceed the 8 feature dimensions"),
    ],
)
def test_bad_settings_are_refused_in_one_sentence(values: dict, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        build(features.FeatureConfig, **values)
    assert str(caught.value).startswith(message)


def test_the_paper_recipe_is_the_default() -> None:
    assert features.FeatureConfig() == features.FeatureConfig(
        width=32, epochs=24, batch_size=512, lr=0.2, pca_dims=10, seed=0, threads=0
    )
