"""Fixtures the game-study tests share (tests/app and tests/browser): committed teams that
hear and speak about the fixture's pictures as they do about CIFAR-10's.

The fixture's pictures are made up, so each gets the committed 10-D features of a real
test-split image of its class: the committed teams (models/teams) then play as trained.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from live_server import serve_in_thread
from service_fixtures import make_settings

from agents import data, features, registry
from app.main import create_app

REPO = Path(__file__).resolve().parents[2]
LISTENS_AND_SPEAKS = "teams/proto-bert-direct-cat-truck-s0"
"""3-D Sentence-BERT tokens, holds out cat and truck: partners both roles."""
SPEAKS_2D = "teams/proto-free-all-s0"
"""The paper's human-study recipe (2-D tokens, all classes): speaks, reads no language."""
ONE_HOT = "teams/onehot-cat-truck-s0"
"""10-D one-hot tokens, no language: partners neither role."""
GAME_TEAMS = (LISTENS_AND_SPEAKS, SPEAKS_2D, ONE_HOT)


@pytest.fixture(scope="session")
def game_models(installed: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models directory: real features for the fixture's pictures, the language PCA and
    three committed teams."""
    data_dir, fixture_models = installed
    models = tmp_path_factory.mktemp("game-models")
    shutil.copytree(fixture_models / "language", models / "language")
    real = features.load_features(REPO / "models")
    tensors = {}
    for split in data.SPLITS:
        labels = np.asarray(data.load_split(split, data_dir).labels, dtype=np.int64)
        table, real_labels = real.split(split)
        rows = np.empty(len(labels), dtype=np.int64)
        for cls in range(len(data.CLASSES)):
            (mine,) = np.nonzero(labels == cls)
            rows[mine] = np.nonzero(real_labels == cls)[0][: len(mine)]
        tensors[split] = torch.from_numpy(np.ascontiguousarray(table[rows]))
        tensors[f"{split}_labels"] = torch.from_numpy(labels.astype(np.uint8))
    registry.save(
        "features", "cifar10", tensors, {"test_fixture": True}, {}, models, pca_sha256="f" * 64
    )
    for team in GAME_TEAMS:
        shutil.copytree(REPO / "models" / team, models / team)
    return models


def app_on(installed: tuple[Path, Path], models: Path, url: str, embedder: object) -> TestClient:
    """The service on ``models`` and the database ``url``, sharing the session's MiniLM."""
    app = create_app(make_settings(installed, url, models_dir=models))
    app.state.resources._embedder = embedder
    return TestClient(app)


@pytest.fixture(name="client")
def game_client(
    installed: tuple[Path, Path],
    game_models: Path,
    database_url: str,
    embedder: object,
) -> Iterator[TestClient]:
    """``client``: the service on the game models (committed teams hearing real features)."""
    with app_on(installed, game_models, database_url, embedder) as test_client:
        yield test_client
    test_client.app.state.engine.dispose()  # type: ignore[attr-defined]


@dataclass
class GameServer:
    url: str
    app: Any


@pytest.fixture
def game_server(
    installed: tuple[Path, Path],
    game_models: Path,
    embedder: object,
    tmp_path: Path,
) -> Iterator[GameServer]:
    """The real app under uvicorn (the browser tests), on the game models and a fresh
    SQLite database."""
    settings = make_settings(installed, f"sqlite:///{tmp_path / 'game.db'}", models_dir=game_models)
    app = create_app(settings)
    app.state.resources._embedder = embedder
    with serve_in_thread(app) as url:
        yield GameServer(url, app)
