"""The server starts on a fresh machine and says what is missing and how to fix it."""

from __future__ import annotations

import gc
import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect

from app import db
from app.config import Settings
from app.main import create_app


def test_starts_without_models_or_data(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    settings = Settings(
        data_dir=tmp_path / "empty-data",
        models_dir=tmp_path / "empty-models",
        database_url=f"sqlite:///{tmp_path / 'fresh.db'}",
        preload_embedder=True,
    )
    with caplog.at_level(logging.WARNING):
        app = create_app(settings)
    log = caplog.text
    assert "protocomm data import PATH" in log and "protocomm features build" in log
    assert "generated the admin token" in log
    with TestClient(app) as client:
        health = client.get("/health").json()
        assert health["status"] == "degraded"
        fixes = {m["fix"] for m in health["missing"]}
        assert any("protocomm data import" in f for f in fixes)
        assert "protocomm features build" in fixes
        assert "protocomm language build" in fixes
        home = client.get("/").text
        assert "protocomm features build" in home
        assert client.get("/images/test-00001.png").status_code == 503
        response = client.post("/api/v1/embed", json={"texts": ["a dog"]})
        assert response.status_code == 503 and "language build" in response.json()["detail"]
    # The generated token is logged only at the first start.
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        create_app(settings)
    assert "generated the admin token" not in caplog.text


def test_production_refuses_weak_settings() -> None:
    with pytest.raises(ValueError, match="at least 16"):
        Settings(environment="production", admin_token="short", database_url="sqlite://")
    with pytest.raises(ValueError, match="DATABASE_URL"):
        Settings(environment="production")


def test_what_start_up_loaded_is_left_out_of_garbage_collection(tmp_path: Path) -> None:
    """Full collections walking the loaded models stalled requests; start-up freezes them."""
    gc.unfreeze()
    settings = Settings(
        data_dir=tmp_path / "data",
        models_dir=tmp_path / "models",
        database_url=f"sqlite:///{tmp_path / 'db.sqlite'}",
        preload_embedder=False,
    )
    app = create_app(settings)
    assert gc.get_freeze_count() > 0
    app.state.engine.dispose()


def test_torch_threads_share_the_cores_among_the_workers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr("os.cpu_count", lambda: 8)
    monkeypatch.delenv("WEB_CONCURRENCY", raising=False)
    assert Settings().resolved_torch_threads == 8
    monkeypatch.setenv("WEB_CONCURRENCY", "3")  # what `protocomm serve --workers 3` sets
    assert Settings().resolved_torch_threads == 2
    monkeypatch.setenv("WEB_CONCURRENCY", "16")
    assert Settings().resolved_torch_threads == 1
    assert Settings(torch_threads=4).resolved_torch_threads == 4  # PROTOCOMM_TORCH_THREADS


def test_migrations_upgrade_and_downgrade(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.db'}"
    engine = db.make_engine(url)
    db.migrate(engine)
    db.migrate(engine)  # idempotent
    tables = set(inspect(engine).get_table_names())
    assert {"studies", "conditions", "participants", "trials", "secrets"} <= tables
    from alembic import command

    command.downgrade(db.alembic_config(url), "base")
    assert set(inspect(create_engine(url)).get_table_names()) <= {"alembic_version"}


def test_concurrent_starts_migrate_once(tmp_path: Path) -> None:
    """Several workers starting at once on one SQLite file (uvicorn --workers N)."""
    import threading

    url = f"sqlite:///{tmp_path / 'shared.db'}"
    errors: list[BaseException] = []

    def start() -> None:
        try:
            db.migrate(db.make_engine(url))
        except BaseException as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=start) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert "trials" in inspect(create_engine(url)).get_table_names()


def test_openapi_documents_the_listener_api(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path,
        models_dir=tmp_path,
        database_url=f"sqlite:///{tmp_path / 'o.db'}",
        preload_embedder=False,
    )
    with TestClient(create_app(settings)) as client:
        paths = client.get("/openapi.json").json()["paths"]
        for path in (
            "/api/v1/listener/predict",
            "/api/v1/listener/predict/batch",
            "/api/v1/embed",
            "/api/v1/images",
            "/api/v1/teams",
            "/api/v1/studies",
        ):
            assert path in paths
        assert not any(p.startswith("/p/") for p in paths)  # participant pages stay out
        assert client.get("/docs").status_code == 200


def test_migrations_match_the_models(database_url: str) -> None:
    """The tables the migrations build are exactly the SQLAlchemy models (no drift)."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from app.models import Base

    engine = db.make_engine(database_url)
    db.migrate(engine)
    with engine.connect() as connection:
        diff = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    engine.dispose()
    assert diff == []
