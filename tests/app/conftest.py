"""The service tests' fixtures live in service_fixtures (the browser tests share them)."""

from service_fixtures import (  # noqa: F401 - fixtures are found by name
    admin,
    client,
    database_url,
    embedder,
    installed,
    settings,
    teams,
)
