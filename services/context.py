"""The per-process service context: settings, database, object store, stage plan, dispatcher.

Built once per process (API, worker child, embedded server) and passed to every function that
needs it; nothing here is created at import time.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from typing import Callable

from services.db import Database
from services.dispatch import Dispatcher
from services.graph import Plan, load_graph, make_plan
from services.settings import ServiceSettings
from services.storage import ObjectStore, open_store


@dataclass
class ServiceContext:
    """What a service process holds.

    Attributes:
        settings: the process's settings.
        db: the database.
        store: the object store.
        plan: the stages run for every episode.
        dispatcher: where work messages go.
        owner: this process's name in leases (``host:pid``).
    """

    settings: ServiceSettings
    db: Database
    store: ObjectStore
    plan: Plan
    dispatcher: Dispatcher
    owner: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")

    def close(self) -> None:
        shutdown = getattr(self.dispatcher, "shutdown", None)
        if shutdown is not None:
            shutdown()
        self.db.dispose()


def build_context(settings: ServiceSettings,
                  dispatcher: Dispatcher | Callable[[ServiceSettings, Plan], Dispatcher] | None = None,
                  create_bucket: bool = False) -> ServiceContext:
    """Assemble a context from settings.

    Args:
        settings: the settings.
        dispatcher: a dispatcher, or a factory ``(settings, plan) -> dispatcher``; by default
            an in-process one in embedded mode and a Celery one otherwise.
        create_bucket: create the S3 bucket when missing (development, tests).
    """
    plan = make_plan(load_graph(settings.graph), settings.stages, settings.allow_ungated_publish)
    store = open_store(settings.store_url, endpoint_url=settings.s3_endpoint_url,
                       region=settings.s3_region, access_key=settings.s3_access_key,
                       secret_key=settings.s3_secret_key, create_bucket=create_bucket)
    db = Database(settings.database_url)
    if dispatcher is None:
        if settings.embedded_mode:
            from services.dispatch import InProcessDispatcher

            dispatcher = InProcessDispatcher(settings.embedded_workers)
        else:
            from workers.celery_app import CeleryDispatcher, make_celery

            dispatcher = CeleryDispatcher(make_celery(settings, plan), settings, plan)
    elif callable(dispatcher) and not hasattr(dispatcher, "send_stage"):
        dispatcher = dispatcher(settings, plan)
    ctx = ServiceContext(settings, db, store, plan, dispatcher)  # type: ignore[arg-type]
    bind = getattr(ctx.dispatcher, "bind", None)
    if bind is not None:
        bind(ctx)
    return ctx
