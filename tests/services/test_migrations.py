"""The Alembic migrations run on SQLite and on the real PostgreSQL and produce the ORM's schema."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from services.db import downgrade, make_engine, upgrade
from services.models import Base

TABLES = {"api_keys", "episodes", "upload_parts", "stage_runs", "qc_results", "webhook_deliveries", "events"}


def _check_round_trip(url: str) -> None:
    upgrade(url)
    engine = make_engine(url, single_connection=True)
    try:
        with engine.connect() as c:
            assert set(inspect(c).get_table_names()) >= TABLES
            diffs = compare_metadata(MigrationContext.configure(c), Base.metadata)
            assert diffs == [], f"migrations and models differ: {diffs}"
        downgrade(url)
        with engine.connect() as c:
            assert not (set(inspect(c).get_table_names()) & TABLES)
        upgrade(url)  # and up again
        with engine.connect() as c:
            assert set(inspect(c).get_table_names()) >= TABLES
    finally:
        engine.dispose()


def test_migrations_on_sqlite(tmp_path: Path) -> None:
    _check_round_trip(f"sqlite:///{tmp_path / 'm.db'}")


def test_migrations_on_postgresql(pg_databases) -> None:
    _check_round_trip(pg_databases())
