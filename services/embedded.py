"""Embedded mode: the API, SQLite, the local-folder store and in-process workers in one process.

The same code paths as the fleet — the API, the orchestrator, the executor, the reconciler —
with :class:`~services.dispatch.LocalQueue` in place of the Redis broker, :class:`LocalWorkers`
threads in place of Celery worker processes and a timer thread in place of beat. Nothing to
install: ``megovista serve --embedded``. This module is embedded mode's composition root: it
builds the queue, the context over it, then the workers over both.
"""

from __future__ import annotations

import functools
import logging
import threading
from pathlib import Path

from sqlalchemy.exc import InterfaceError, OperationalError

from services import db as dbmod
from services.context import ServiceContext, build_context
from services.dispatch import LocalQueue
from megovista_core.scheduler import run_stage_isolated
from megovista_core.stage import run_stage
from services.executor import Outcome, execute_stage
from services.reconciler import reconcile
from services.settings import ServiceSettings
from services.webhooks import deliver

log = logging.getLogger(__name__)


class LocalWorkers:
    """Threads that take messages from a :class:`LocalQueue` and run them with the executor a
    Celery task uses: ``stage_threads`` for stage runs, one for webhook deliveries.

    Args:
        ctx: the context whose dispatcher is ``queue``.
        queue: the queue to consume.
        stage_threads: concurrent stage runs.
        stage_cpus: each stage run in a process of its own with this many threads
            (:func:`megovista_core.scheduler.run_stage_isolated`); ``None`` runs it in the thread.
    """

    def __init__(self, ctx: ServiceContext, queue: LocalQueue, stage_threads: int = 1,
                 stage_cpus: int | None = None) -> None:
        self.ctx, self.queue = ctx, queue
        self._runner = run_stage if stage_cpus is None else functools.partial(run_stage_isolated, cpus=stage_cpus)
        self._threads = [threading.Thread(target=self._stage_loop, daemon=True, name=f"megovista-stage-{i}")
                         for i in range(max(1, stage_threads))]
        self._threads.append(threading.Thread(target=self._webhook_loop, daemon=True, name="megovista-webhook"))

    def start(self) -> "LocalWorkers":
        for t in self._threads:
            t.start()
        return self

    def _stage_loop(self) -> None:
        while (msg := self.queue.get_stage()) is not None:
            episode_id, stage = msg
            try:
                res = execute_stage(self.ctx, episode_id, stage, owner=f"embedded:{threading.get_ident()}",
                                    runner=self._runner)
            except Exception:  # the reconciler heals what is left behind
                log.exception("stage %s of %s crashed outside its run", stage, episode_id)
                continue
            if res.outcome == Outcome.RETRY:
                self.queue.send_stage(episode_id, stage, "", countdown=res.retry_in_s or 0.0)

    def _webhook_loop(self) -> None:
        while (delivery := self.queue.get_webhook()) is not None:
            try:
                delay = deliver(self.ctx, delivery)
            except Exception:
                log.exception("webhook delivery %s crashed", delivery)
                continue
            if delay is not None:
                self.queue.send_webhook(delivery, countdown=delay)

    def stop(self, timeout_s: float = 30.0) -> None:
        self.queue.shutdown(consumers=len(self._threads))
        for t in self._threads:
            t.join(timeout=timeout_s)


class Reconciler:
    """Runs :func:`services.reconciler.reconcile` every ``interval_s`` on a daemon thread."""

    def __init__(self, ctx: ServiceContext, interval_s: float) -> None:
        self.ctx, self.interval_s = ctx, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="megovista-reconciler")

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                reconcile(self.ctx)
            except (OperationalError, InterfaceError) as e:  # the database restarting: one line
                log.warning("reconciler pass failed: the database did not answer (%s)", type(e.orig).__name__)
            except Exception:
                log.exception("reconciler pass failed")

    def start(self) -> "Reconciler":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class EmbeddedRuntime:
    """The background parts of an embedded service: its workers and its reconciler."""

    def __init__(self, workers: LocalWorkers, reconciler: Reconciler) -> None:
        self.workers, self.reconciler = workers, reconciler

    def stop(self) -> None:
        self.reconciler.stop()
        self.workers.stop()


def start_embedded(settings: ServiceSettings) -> tuple[ServiceContext, EmbeddedRuntime]:
    """Migrate the database, build the context, recover interrupted work, start the workers and
    the reconciler. Stop with ``runtime.stop()`` then ``ctx.close()``."""
    Path(settings.work_dir).mkdir(parents=True, exist_ok=True)
    dbmod.upgrade(settings.database_url)
    queue = LocalQueue()
    ctx = build_context(settings, queue)
    workers = LocalWorkers(ctx, queue, *settings.embedded_stage_runs()).start()
    report = reconcile(ctx, startup=True)  # messages of a previous process died with it
    if report.stale or report.lost:
        log.info("embedded start-up resumed %s", report.to_dict())
    return ctx, EmbeddedRuntime(workers, Reconciler(ctx, settings.reconcile_interval_s).start())
