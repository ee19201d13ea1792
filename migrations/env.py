"""Alembic environment: runs the migrations on PostgreSQL and SQLite alike.

The URL is, in order: the configuration's ``sqlalchemy.url`` (set by
:func:`services.db.upgrade`), ``-x url=...``, or ``MEGOVISTA_DATABASE_URL``.
"""

from __future__ import annotations

import logging.config
import os

from alembic import context
from services.db import make_engine
from services.models import Base

config = context.config
if config.config_file_name and config.attributes.get("configure_logger", True):
    logging.config.fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url") or context.get_x_argument(as_dictionary=True).get("url")
    url = url or os.environ.get("MEGOVISTA_DATABASE_URL")
    if not url:
        raise RuntimeError("no database URL: set MEGOVISTA_DATABASE_URL or pass -x url=...")
    return url


def run_offline() -> None:
    context.configure(url=_url(), target_metadata=target_metadata, literal_binds=True,
                      render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    engine = make_engine(_url(), single_connection=True)
    with engine.connect() as connection:
        context.configure(connection=connection, target_metadata=target_metadata,
                          render_as_batch=connection.dialect.name == "sqlite")
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
