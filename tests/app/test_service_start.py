"""The server starts on a fresh machine and says what is missing and how to fix it."""

from __future__ import annotations

import functools
import gc
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from live_server import REPO, free_port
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


def test_list_settings_are_comma_separated_or_json(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PROTOCOMM_EXTRA_TURK_SUBMIT_ORIGINS", "http://localhost:8100")
    monkeypatch.setenv("PROTOCOMM_TRUSTED_PROXIES", "127.0.0.1, 10.0.0.0/8")
    monkeypatch.setenv("PROTOCOMM_CORS_ORIGINS", '["https://lab.example.org"]')
    monkeypatch.setenv("PROTOCOMM_FRAME_ANCESTORS", "'self', https://worker.mturk.com")
    settings = Settings()
    assert settings.extra_turk_submit_origins == ["http://localhost:8100"]
    assert settings.trusted_proxies == ["127.0.0.1", "10.0.0.0/8"]
    assert settings.cors_origins == ["https://lab.example.org"]
    assert settings.frame_ancestors == ["'self'", "https://worker.mturk.com"]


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


def test_the_encoder_setting_picks_minilms_backend(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pydantic import ValidationError

    from agents import language
    from app.services.assets.resources import Resources

    assert Settings().encoder == "onnx"
    monkeypatch.setenv("PROTOCOMM_ENCODER", "torch")
    monkeypatch.setenv("PROTOCOMM_TORCH_THREADS", "3")
    settings = Settings(data_dir=tmp_path)
    encoder = Resources(settings)._sentence_encoder()
    assert encoder.config == language.EncoderConfig(
        backend="torch", threads=3, cache_dir=tmp_path / "onnx"
    )
    monkeypatch.setenv("PROTOCOMM_ENCODER", "tensorrt")
    with pytest.raises(ValidationError, match="onnx-int8"):
        Settings()


def test_health_names_the_encoder_that_runs(client: TestClient) -> None:
    assert client.get("/health").json()["encoder"] == "onnx"  # the default, loaded in the fixture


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


# --- the database cannot be used at start: one sentence, exit status 2 ----------------------


def _unwritable_directory(tmp_path: Path) -> Path:
    """A directory this process cannot create files in: mode 0555, or, for root (whom modes do
    not stop), sysfs, where nobody may create files."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        (folder / "probe").touch()
    except PermissionError:
        return folder
    (folder / "probe").unlink()
    return Path("/sys")


def _closed_port(_tmp_path: Path) -> str:
    return f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/test"


def _unknown_role(_tmp_path: Path) -> str:
    return "postgresql+psycopg://no_such_role@127.0.0.1:5432/test"


def _unknown_database(_tmp_path: Path) -> str:
    return "postgresql+psycopg://postgres@127.0.0.1:5432/no_such_database"


def _read_only_sqlite_directory(tmp_path: Path) -> str:
    return f"sqlite:///{_unwritable_directory(tmp_path) / 'study.db'}"


def _not_a_sqlite_file(tmp_path: Path) -> str:
    notes = tmp_path / "notes.db"
    notes.write_text("a text file, not a database\n" * 100)
    return f"sqlite:///{notes}"


START_FAILURES = [
    pytest.param(_closed_port, "cannot be reached: connection refused", id="closed-port"),
    pytest.param(
        _unknown_role, 'has no role "no_such_role"', id="unknown-role", marks=pytest.mark.postgres
    ),
    pytest.param(
        _unknown_database,
        'has no database "no_such_database"; create it',
        id="unknown-database",
        marks=pytest.mark.postgres,
    ),
    pytest.param(
        _read_only_sqlite_directory,
        "cannot write the SQLite database",
        id="read-only-sqlite-directory",
    ),
    # These gave tracebacks (and exit 1), or an int() error for the port.
    pytest.param(_not_a_sqlite_file, "notes.db is not a SQLite database", id="not-sqlite"),
    pytest.param(
        lambda _: "postgresql://:bad",
        "('postgresql://:bad') is not a database URL (its port is not a number)",
        id="malformed-url",
    ),
    pytest.param(
        lambda _: "mysql://u:secret@db.example/study",
        "('mysql://u:***@db.example/study') names a mysql database; the service uses sqlite",
        id="mysql",
    ),
    pytest.param(lambda _: "foo://", "('foo://') names a foo database", id="unknown-scheme"),
    pytest.param(
        lambda _: "postgresql+nosuchdriver://u@127.0.0.1/test",
        "asks for the postgresql driver 'nosuchdriver', which is not installed",
        id="unknown-driver",
    ),
]


def _start_env(tmp_path: Path, url: str) -> dict[str, str]:
    return {
        "PROTOCOMM_DATABASE_URL": url,
        "PROTOCOMM_DATA_DIR": str(tmp_path / "data"),
        "PROTOCOMM_MODELS_DIR": str(tmp_path / "models"),
        "PROTOCOMM_ADMIN_TOKEN": "x" * 20,
        "PROTOCOMM_PRELOAD_EMBEDDER": "false",
    }


def _assert_one_sentence(stderr: str, expected: str, names: str = "PROTOCOMM_DATABASE_URL") -> None:
    assert "Traceback" not in stderr, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("protocomm: error: ") and expected in lines[0], stderr
    assert names in lines[0]
    assert "secret" not in lines[0]  # a password is never repeated


@pytest.mark.parametrize(("database", "expected"), START_FAILURES)
def test_serve_names_why_the_database_cannot_be_used(
    database: Callable[[Path], str],
    expected: str,
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`protocomm serve` (one worker) on a database it cannot use: the cause, exit 2."""
    from app import cli

    for name, value in _start_env(tmp_path, database(tmp_path)).items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("WEB_CONCURRENCY", "1")  # restored afterwards: serve sets it
    assert cli.main(["serve", "--port", str(free_port()), "--log-level", "warning"]) == 2
    _assert_one_sentence(capfd.readouterr().err, expected)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("database", "expected", "workers"),
    [
        pytest.param(_closed_port, "connection refused", 1, id="closed-port-1-worker"),
        pytest.param(_closed_port, "connection refused", 2, id="closed-port-2-workers"),
        pytest.param(
            _read_only_sqlite_directory,
            "cannot write the SQLite database",
            2,
            id="read-only-sqlite-directory-2-workers",
        ),
        pytest.param(_not_a_sqlite_file, "is not a SQLite database", 2, id="not-sqlite-2-workers"),
        pytest.param(lambda _: "mysql://u@h/db", "names a mysql database", 1, id="mysql-process"),
    ],
)
def test_serve_process_exits_2_with_the_cause(
    database: Callable[[Path], str], expected: str, workers: int, tmp_path: Path
) -> None:
    """The real command in a child process; with --workers 2 every worker fails its start, so
    the supervisor ends the server with the workers' reason instead of restarting them."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", **_start_env(tmp_path, database(tmp_path))}
    args = [sys.executable, "-m", "app.cli", "serve", "--port", str(free_port())]
    done = subprocess.run(  # noqa: S603 - our own interpreter and arguments
        [*args, "--workers", str(workers), "--log-level", "warning"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 2, done.stderr
    _assert_one_sentence(done.stderr, expected)


@pytest.mark.parametrize(
    ("variables", "args", "expected", "names"),
    [
        pytest.param(
            {"PROTOCOMM_THREADS": "0", "PROTOCOMM_API_ACCESS": "everyone"},
            [],
            "PROTOCOMM_API_ACCESS: input should be 'open' or 'keys'; PROTOCOMM_THREADS: input "
            "should be greater than or equal to 1",
            "PROTOCOMM_THREADS",
            id="bad-settings",
        ),
        pytest.param(
            {"PROTOCOMM_TRUSTED_PROXIES": '["127.0.0.1"'},
            [],
            "PROTOCOMM_TRUSTED_PROXIES: starts with “[” but is not a JSON list",
            "PROTOCOMM_TRUSTED_PROXIES",
            id="setting-not-json",
        ),
        pytest.param({}, ["--port", "99999"], "--port must be 1 to 65535", "--port", id="port"),
        pytest.param(
            {},
            ["--host", "no-such-host.invalid"],
            "cannot listen on no-such-host.invalid:",
            "no-such-host.invalid",
            id="unknown-host",
        ),
    ],
)
def test_serve_names_a_bad_setting_port_or_host(
    variables: dict[str, str],
    args: list[str],
    expected: str,
    names: str,
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """pydantic's paragraphs per variable, and uvicorn's own log line with exit status 3 for
    a port or host it cannot bind, become one sentence and exit 2."""
    from app import cli

    url = f"sqlite:///{tmp_path / 'study.db'}"
    for name, value in {**_start_env(tmp_path, url), **variables}.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("WEB_CONCURRENCY", "1")
    assert cli.main(["serve", "--port", str(free_port()), "--log-level", "warning", *args]) == 2
    _assert_one_sentence(capfd.readouterr().err, expected, names)


def test_serve_with_one_worker_refuses_a_taken_port(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app import cli

    for name, value in _start_env(tmp_path, f"sqlite:///{tmp_path / 'study.db'}").items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("WEB_CONCURRENCY", "1")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli.main(["serve", "--port", str(port), "--log-level", "warning"]) == 2
    expected = f"cannot listen on 127.0.0.1:{port}: Address already in use"
    _assert_one_sentence(capfd.readouterr().err, expected, expected)


def test_other_commands_name_a_bad_setting_or_database(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`protocomm pilot` (and evaluate-captions) open the database through the same checks."""
    from app import cli

    for name, value in _start_env(tmp_path, "mysql://u@h/db").items():
        monkeypatch.setenv(name, value)
    assert cli.main(["pilot", "1"]) == 2
    _assert_one_sentence(capfd.readouterr().err, "names a mysql database")
    monkeypatch.setenv("PROTOCOMM_THREADS", "none")
    assert cli.main(["pilot", "1"]) == 2
    _assert_one_sentence(capfd.readouterr().err, "PROTOCOMM_THREADS: input should be", "")


@pytest.fixture(scope="module")
def password_postgres(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A private PostgreSQL cluster that asks for passwords (scram-sha-256); yields the URL of
    its ``postgres`` role without the password. The shared server trusts every local login,
    so a wrong password cannot be tried there."""
    bin_dir = Path("/usr/lib/postgresql") / _newest_pg_version() / "bin"
    if not (bin_dir / "initdb").exists():
        pytest.skip("no PostgreSQL server binaries (initdb) on this machine")
    as_user: list[str] = []
    root = tmp_path_factory.mktemp("password-pg")
    if os.geteuid() == 0:  # initdb refuses root; run the cluster as the postgres account
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser to start a private cluster")
        as_user = ["runuser", "-u", "postgres", "--"]
        root = Path(tempfile.mkdtemp(prefix="protocomm-pg-"))
        shutil.chown(root, "postgres")
    (root / "pw").write_text("right-password\n")
    if as_user:
        shutil.chown(root / "pw", "postgres")
    data, port = root / "data", free_port()
    run = functools.partial(subprocess.run, check=True, capture_output=True)
    run([*as_user, bin_dir / "initdb", "-D", data, "-U", "postgres", "--auth=scram-sha-256",
         f"--pwfile={root / 'pw'}", "--no-sync"])  # fmt: skip
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off"
    run(
        [*as_user, bin_dir / "pg_ctl", "-D", data, "-w", "-o", options, "-l", root / "log", "start"]
    )
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"
    finally:
        run([*as_user, bin_dir / "pg_ctl", "-D", data, "-m", "immediate", "stop"])
        shutil.rmtree(root, ignore_errors=True)


def _newest_pg_version() -> str:
    versions = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    return versions[-1].parts[-3] if versions else "none"


@pytest.mark.postgres
@pytest.mark.parametrize(
    ("password", "expected"),
    [
        (":wrong-password", 'refused the password of user "postgres"; check the password'),
        ("", 'wants a password for user "postgres" and none was given'),
    ],
    ids=["wrong-password", "no-password"],
)
def test_serve_names_a_refused_password(
    password_postgres: str,
    password: str,
    expected: str,
    tmp_path: Path,
    capfd: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from app import cli

    url = password_postgres.replace("postgres@", f"postgres{password}@", 1)
    for name, value in _start_env(tmp_path, url).items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("PGPASSWORD", raising=False)
    monkeypatch.setenv("PGPASSFILE", str(tmp_path / "no-pgpass"))
    monkeypatch.setenv("WEB_CONCURRENCY", "1")
    assert cli.main(["serve", "--port", str(free_port()), "--log-level", "warning"]) == 2
    err = capfd.readouterr().err
    _assert_one_sentence(err, expected)
    assert "wrong-password" not in err  # the password is never repeated


@pytest.mark.postgres
def test_the_right_password_opens_the_private_cluster(password_postgres: str) -> None:
    """The cluster above refuses only what it should (else the two tests prove nothing)."""
    url = password_postgres.replace("postgres@", "postgres:right-password@", 1)
    db.open_database(url).dispose()


def test_serve_names_a_database_that_does_not_answer(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A port that takes connections and never answers (a hung server, a proxy to nowhere):
    the start ends after the connect timeout instead of hanging."""
    from app import cli

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        port = silent.getsockname()[1]
        url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/test?connect_timeout=1"
        for name, value in _start_env(tmp_path, url).items():
            monkeypatch.setenv(name, value)
        monkeypatch.setenv("WEB_CONCURRENCY", "1")
        started = time.monotonic()
        assert cli.main(["serve", "--port", str(free_port()), "--log-level", "warning"]) == 2
        assert time.monotonic() - started < 10
    _assert_one_sentence(capfd.readouterr().err, "does not answer (no reply within 1 s)")
