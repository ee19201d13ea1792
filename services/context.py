"""The per-process service context: settings, database, object store, stage plan, plug-ins and
the dispatcher.

Built once per process by its entry point — the API (:mod:`services.cli`), embedded mode
(:mod:`services.embedded`), a fleet worker (:mod:`workers.tasks`) — each injecting its own
dispatcher, and passed to every function that needs it; nothing here is created at import time
and nothing here knows how work is executed.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from megovista_core.errors import InputError
from megovista_core.plan import Plan, load_graph, make_plan
from megovista_core.stage import content_sha256
from services.db import Database
from services.dispatch import Dispatcher
from services.settings import ServiceSettings
from services.storage import ObjectStore, open_store


@dataclass(frozen=True)
class Plugin:
    """A plug-in input of this process (a worker setting): its path and content hash."""

    path: Path
    sha256: str


@dataclass
class ServiceContext:
    """What a service process holds.

    Attributes:
        settings: the process's settings.
        db: the database.
        store: the object store.
        plan: the stages run for every episode.
        dispatcher: where work messages go.
        plugins: plug-in inputs (MANO files, ONNX exports) by input name.
        owner: this process's name in leases (``host:pid``).
    """

    settings: ServiceSettings
    db: Database
    store: ObjectStore
    plan: Plan
    dispatcher: Dispatcher
    plugins: Mapping[str, Plugin] = field(default_factory=dict)
    owner: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")

    def close(self) -> None:
        shutdown = getattr(self.dispatcher, "shutdown", None)
        if shutdown is not None:
            shutdown()
        self.db.dispose()


def plan_from_settings(settings: ServiceSettings) -> Plan:
    """The deployment's stage plan (``settings.graph``, ``settings.stages``)."""
    return make_plan(load_graph(settings.graph), settings.stages,
                     allow_ungated_publish=settings.allow_ungated_publish)


def resolve_plugins(settings: ServiceSettings, plan: Plan) -> dict[str, Plugin]:
    """The plug-in inputs named in ``settings.plugins``, checked and hashed once per process.

    Raises:
        InputError: a name no stage of the plan reads as a plug-in, or a missing path.
    """
    known = plan.user_inputs(source="plugin")
    out = {}
    for name, path in settings.plugins:
        if name not in known:
            raise InputError(f"plug-in {name!r} is read by no stage of the plan; plug-ins: "
                             f"{', '.join(known) or 'none'}", field="plugins")
        p = Path(path)
        ok = p.is_file() if known[name].kind == "file" else p.is_dir()
        if not ok:
            raise InputError(f"plug-in {name}: {p} is not an existing {known[name].kind}", field="plugins")
        out[name] = Plugin(p, content_sha256(p))
    return out


def build_context(settings: ServiceSettings,
                  dispatcher: Dispatcher | Callable[[ServiceSettings, Plan], Dispatcher],
                  create_bucket: bool = False) -> ServiceContext:
    """Assemble a context from settings.

    Args:
        settings: the settings.
        dispatcher: the process's dispatcher, or a factory ``(settings, plan) -> dispatcher``.
        create_bucket: create the S3 bucket when missing (development, tests).
    """
    plan = plan_from_settings(settings)
    plugins = resolve_plugins(settings, plan)
    store = open_store(settings.store_url, endpoint_url=settings.s3_endpoint_url,
                       region=settings.s3_region, access_key=settings.s3_access_key,
                       secret_key=settings.s3_secret_key, create_bucket=create_bucket)
    db = Database(settings.database_url, pool_size=settings.db_pool_size)
    if not hasattr(dispatcher, "send_stage"):
        dispatcher = dispatcher(settings, plan)  # type: ignore[operator]
    return ServiceContext(settings, db, store, plan, dispatcher, plugins)  # type: ignore[arg-type]
