"""Database engine and sessions (PostgreSQL in production, SQLite in embedded mode), and migrations.

No engine is created at import: a process builds one :class:`Database` from its settings and
passes it down. :func:`upgrade` runs the Alembic migrations of ``migrations/`` programmatically
(``megovista db upgrade``, embedded start-up, tests).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

REPO_ROOT = Path(__file__).resolve().parent.parent


def migrations_dir() -> Path:
    """``MEGOVISTA_MIGRATIONS_DIR``, else ``migrations/`` beside the package (a checkout), else in
    the working directory (an installed package run from the image's /app)."""
    env = os.environ.get("MEGOVISTA_MIGRATIONS_DIR")
    for cand in ([Path(env)] if env else []) + [REPO_ROOT / "migrations", Path.cwd() / "migrations"]:
        if (cand / "env.py").exists():
            return cand
    raise FileNotFoundError("no migrations folder: set MEGOVISTA_MIGRATIONS_DIR")


def make_engine(url: str, single_connection: bool = False, pool_size: int = 20) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys.

    Args:
        url: SQLAlchemy URL.
        single_connection: no pool (a connection per use, closed after): migrations, tools.
        pool_size: connections kept open (a server's pool, PostgreSQL). Under the API's
            concurrency a small pool (it was 5) closes and reopens an overflow connection
            on nearly every request — a connect costs more than the queries it serves.
    """
    extra: dict = {"poolclass": NullPool} if single_connection else {}
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **extra)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:  # pragma: no cover - trivial
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    if single_connection:
        return create_engine(url, **extra)
    return create_engine(url, pool_pre_ping=True, pool_size=pool_size, max_overflow=pool_size)


class Database:
    """An engine and its session factory.

    Args:
        url: SQLAlchemy URL.
        pool_size: see :func:`make_engine`.
    """

    def __init__(self, url: str, pool_size: int = 20) -> None:
        self.url = url
        self.engine = make_engine(url, pool_size=pool_size)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @property
    def is_sqlite(self) -> bool:
        return self.engine.dialect.name == "sqlite"

    @contextlib.contextmanager
    def session(self) -> Iterator[Session]:
        """A session committed on success, rolled back on error."""
        s = self._sessions()
        try:
            yield s
            s.commit()
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def ping(self) -> None:
        """Raise if the database does not answer."""
        with self.engine.connect() as c:
            c.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()


def alembic_config(url: str):
    """The Alembic configuration of this repository, pointed at ``url``."""
    from alembic.config import Config

    folder = migrations_dir()
    ini = folder.parent / "alembic.ini"
    cfg = Config(str(ini)) if ini.exists() else Config()
    cfg.set_main_option("script_location", str(folder))
    cfg.set_main_option("path_separator", "os")
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["configure_logger"] = False
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    """Run the migrations up to ``revision``."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    """Run the migrations down to ``revision``."""
    from alembic import command

    command.downgrade(alembic_config(url), revision)
