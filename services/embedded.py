"""Embedded mode: the API, SQLite, the local-folder store and in-process workers in one process.

The same code paths as the fleet — the API, the orchestrator, the executor, the reconciler —
with :class:`~services.dispatch.InProcessDispatcher` in place of Celery and a timer thread in
place of beat. Nothing to install: ``megovista serve --embedded``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from services import db as dbmod
from services.context import ServiceContext, build_context
from services.settings import ServiceSettings

log = logging.getLogger(__name__)


class Reconciler:
    """Runs :func:`services.reconciler.reconcile` every ``interval_s`` on a daemon thread."""

    def __init__(self, ctx: ServiceContext, interval_s: float) -> None:
        self.ctx, self.interval_s = ctx, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="megovista-reconciler")

    def _loop(self) -> None:
        from services.reconciler import reconcile

        while not self._stop.wait(self.interval_s):
            try:
                reconcile(self.ctx)
            except Exception:
                log.exception("reconciler pass failed")

    def start(self) -> "Reconciler":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def start_embedded(settings: ServiceSettings) -> tuple[ServiceContext, Reconciler]:
    """Migrate the database, build the context, recover interrupted work, start the reconciler."""
    from services.reconciler import reconcile

    Path(settings.work_dir).mkdir(parents=True, exist_ok=True)
    dbmod.upgrade(settings.database_url)
    ctx = build_context(settings)
    report = reconcile(ctx, startup=True)  # messages of a previous process died with it
    if report.stale or report.lost:
        log.info("embedded start-up resumed %s", report.to_dict())
    return ctx, Reconciler(ctx, settings.reconcile_interval_s).start()
