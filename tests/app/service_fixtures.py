"""Service and browser test fixtures: a small CIFAR-10 cache, features, a throwaway database.

The image cache and the features are tiny but real (written through agents.data and
agents.registry); the language PCA is the committed artifact and the embedder the real
MiniLM, loaded once per test session. Every test gets its own database: a SQLite file
in its tmp_path, or a uniquely named PostgreSQL database that is dropped afterwards.
"""

from __future__ import annotations

import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from PIL import Image
from sqlalchemy import create_engine, text
from study_helpers import ADMIN_TOKEN

from agents import data, registry
from app.config import Settings
from app.main import create_app

PER_CLASS = {"train": 6, "test": 8}
PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
REPO = Path(__file__).resolve().parents[2]


def _write_images(root: Path) -> None:
    rng = np.random.default_rng(0)
    for split, n in PER_CLASS.items():
        for c, cls in enumerate(data.CLASSES):
            folder = root / split / cls
            folder.mkdir(parents=True)
            for i in range(n):
                pixels = np.full((32, 32, 3), 20 * c, dtype=np.uint8)
                pixels[:4] = rng.integers(0, 255, size=(4, 32, 3), dtype=np.uint8)
                Image.fromarray(pixels).save(folder / f"{i}.png")


def _write_features(models: Path) -> None:
    rng = np.random.default_rng(1)
    centers = rng.normal(size=(10, 10)).astype(np.float32) * 3
    tensors = {}
    for split, n in PER_CLASS.items():
        labels = np.repeat(np.arange(10), n)
        tensors[split] = torch.from_numpy(
            centers[labels] + rng.normal(size=(len(labels), 10)).astype(np.float32)
        )
        tensors[f"{split}_labels"] = torch.from_numpy(labels.astype(np.uint8))
    registry.save(
        "features", "cifar10", tensors, {"test_fixture": True}, {}, models, pca_sha256="f" * 64
    )


@pytest.fixture(scope="session")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(data_dir, models_dir) with a small CIFAR-10 cache, features and the language PCA."""
    root = tmp_path_factory.mktemp("installed")
    tree, data_dir, models = root / "tree", root / "data", root / "models"
    _write_images(tree)
    data.import_path(tree, data_dir)
    _write_features(models)
    shutil.copytree(REPO / "models" / "language", models / "language")
    return data_dir, models


@pytest.fixture(scope="session")
def embedder(installed: tuple[Path, Path]) -> object:
    """The real Sentence-BERT + PCA embedder, loaded once for the whole session."""
    from agents import language

    loaded = language.load_embedder("bert", installed[1])
    loaded.embed(["warm up"])
    return loaded


@pytest.fixture(scope="session")
def teams(installed: tuple[Path, Path], embedder: object) -> dict[str, str]:
    """Tiny but really trained teams in the models directory, by role -> team id.

    ``human``: proto-free, c = 2, all classes, with per-class most frequent tokens (the
    paper's human-study recipe, a few episodes); ``human-spoken``: the same team without
    class tokens (the service must ask its speaker); ``zero-shot``: proto-bert holding out
    cat and truck (reads captions); ``hand``: proto-hand (reads only the paper's label
    words).
    """
    from dataclasses import replace

    from agents import features, language
    from agents import team as team_module

    models = installed[1]
    feats = features.load_features(models)
    train_x, train_y = feats.train, feats.train_labels
    human_cfg = team_module.TeamConfig(
        method="proto-free", comm_dim=2, sigma=0.2, episodes=100, grounding_examples=20
    )
    human = team_module.train_team(human_cfg, train_x, train_y).team
    tokens = team_module.most_frequent_tokens(human, feats.test, feats.test_labels, runs=200)
    saved = team_module.save_team(replace(human, class_tokens=tokens), {}, models)
    spoken = team_module.save_team(
        replace(human, id="teams/proto-free-spoken", class_tokens=None), {}, models
    )
    bert_cfg = team_module.TeamConfig(
        method="proto-bert", holdout=("cat", "truck"), episodes=100, grounding_examples=20
    )
    labels = np.asarray(language.label_tokens(embedder))  # type: ignore[arg-type]
    zero = team_module.save_team(
        team_module.train_team(bert_cfg, train_x, train_y, labels).team, {}, models
    )
    hand_cfg = team_module.TeamConfig(method="proto-hand", episodes=100, grounding_examples=20)
    hand_labels = np.asarray(language.label_tokens(language.HandEmbedder()))
    hand = team_module.save_team(
        team_module.train_team(hand_cfg, train_x, train_y, hand_labels).team, {}, models
    )
    return {
        "human": saved.id,
        "human-spoken": spoken.id,
        "zero-shot": zero.id,
        "hand": hand.id,
    }


def _postgres_database() -> Iterator[str]:
    name = f"protocomm_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # the server is part of the test environment: fail loudly
        admin.dispose()
        raise RuntimeError(f"PostgreSQL at 127.0.0.1:5432 is not reachable: {exc}") from exc
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A throwaway database for one test (SQLite file or a fresh PostgreSQL database)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'study.db'}"
    else:
        yield from _postgres_database()


def make_settings(installed: tuple[Path, Path], database_url: str, **overrides: object) -> Settings:
    data_dir, models = installed
    values: dict[str, object] = {
        "data_dir": data_dir,
        "models_dir": models,
        "database_url": database_url,
        "admin_token": ADMIN_TOKEN,
        "preload_embedder": False,
    }
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture
def settings(installed: tuple[Path, Path], database_url: str) -> Settings:
    return make_settings(installed, database_url)


@pytest.fixture
def client(settings: Settings, embedder: object, teams: dict[str, str]) -> Iterator[TestClient]:
    app = create_app(settings)
    app.state.resources._embedder = embedder  # share the session's loaded MiniLM
    with TestClient(app) as test_client:
        yield test_client
    app.state.engine.dispose()


@pytest.fixture
def admin() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_TOKEN}"}
