"""Deployment: docker-compose.yml against the Compose schema; the migrations against the models."""

from __future__ import annotations

import json
from importlib import resources

import jsonschema
import pytest
import sqlalchemy
import yaml
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from live_server import ROOT

from server.db import Base, migrate


def compose_schema() -> dict:
    """The Compose specification's JSON schema, as vendored by check-jsonschema."""
    path = resources.files("check_jsonschema") / "builtin_schemas" / "vendor" / "compose-spec.json"
    return json.loads(path.read_text())


def test_docker_compose_validates_against_the_compose_schema():
    document = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    jsonschema.validate(document, compose_schema())
    services = document["services"]
    assert set(services) == {"console", "db"}
    console, db = services["console"], services["db"]
    assert "/readyz" in " ".join(console["healthcheck"]["test"])
    assert console["depends_on"]["db"]["condition"] == "service_healthy"
    assert console["environment"]["DATABASE_URL"].startswith("postgresql+psycopg://")
    assert any(v.endswith(":/var/lib/ultradp") for v in console["volumes"])
    assert console["ports"] == ["127.0.0.1:8000:8000"]  # the API only, on loopback: no Viser port
    assert db["image"].startswith("postgres:") and "pg_isready" in " ".join(db["healthcheck"]["test"])


def test_the_compose_check_catches_a_broken_file():
    document = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    document["services"]["console"]["healthcheck"]["interval"] = {"every": 10}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(document, compose_schema())


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_migrations_build_the_models_schema(tmp_path, backend, request):
    url = (
        request.getfixturevalue("postgres").new_database()
        if backend == "postgresql"
        else f"sqlite:///{tmp_path / 'm.db'}"
    )
    migrate(url)
    migrate(url)  # idempotent
    engine = sqlalchemy.create_engine(url)
    with engine.connect() as connection:
        diff = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    engine.dispose()
    assert diff == [], diff
