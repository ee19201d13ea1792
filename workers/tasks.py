"""The thin tasks: each stage task calls :func:`services.executor.execute_stage` and nothing else.

A worker child process builds its own :class:`~services.context.ServiceContext` on first use
(after the fork, so no database connection crosses processes), with a
:class:`~services.broker.CeleryDispatcher` over the same app. Transient trouble is retried with
Celery's ``retry`` after the executor's back-off; input and quality errors were already recorded
as failures and are not retried.

Every task is registered on its app only (``shared=False``): Celery's default adds each task to
a process-wide list that every app finalized later in the process also takes, so a second app
(a test, a tool that builds one per settings) warned ``DuplicateTaskNameWarning`` and got the
first app's tasks, bound to the first app's settings.

:func:`install_worker_reconciler` makes each worker heal the fleet itself: its main process runs
the reconciler every ``reconcile_interval_s`` (the passes are conditional updates, so several
workers and a beat may all run them), so a fleet without a beat process still re-sends the runs
of a killed worker once their lease expires.
"""

from __future__ import annotations

import logging
import os
import socket
import threading

from celery import Celery
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from megovista_core.plan import Plan
from services.broker import RECONCILE_TASK, WEBHOOK_TASK, CeleryDispatcher, stage_task_name
from services.context import ServiceContext, build_context
from services.executor import Outcome, execute_stage
from services.reconciler import reconcile
from services.settings import ServiceSettings
from services.webhooks import deliver

log = logging.getLogger(__name__)

DB_UNAVAILABLE = (OperationalError, InterfaceError, PoolTimeout)


def register_tasks(app: Celery, settings: ServiceSettings, plan: Plan) -> None:
    """A task per stage of ``plan`` (``megovista.stage.<name>``), the reconciler, webhooks."""
    lock = threading.Lock()
    contexts: dict[int, ServiceContext] = {}

    def context() -> ServiceContext:
        """This process's context (built once per process, after the fork)."""
        pid = os.getpid()
        with lock:
            if pid not in contexts:
                contexts[pid] = build_context(settings, CeleryDispatcher(app, settings, plan))
            return contexts[pid]

    def make(stage: str) -> None:
        @app.task(name=stage_task_name(stage), bind=True, acks_late=True, reject_on_worker_lost=True,
                  max_retries=None, ignore_result=True, shared=False)
        def run_stage_task(self, episode_id: str) -> str:
            owner = f"{socket.gethostname()}:{os.getpid()}:{self.request.id}"
            try:
                res = execute_stage(context(), episode_id, stage, owner=owner)
            except DB_UNAVAILABLE as e:
                # the database restarting: the message comes back later (acknowledging it
                # would leave a queued run to the reconciler's resend_after_s); a run this
                # task leased keeps its lease until it expires and the reconciler re-sends it
                delay = min(60.0, settings.retry_backoff_s * 2.0 ** min(self.request.retries, 6))
                log.warning("stage %s of %s: the database did not answer (%s); again in %.0f s", stage,
                            episode_id, type(e).__name__, delay)
                raise self.retry(countdown=delay, max_retries=None)
            log.info("stage %s of %s: %s %s", stage, episode_id, res.outcome.value, res.detail)
            if res.outcome == Outcome.RETRY:
                raise self.retry(countdown=res.retry_in_s, max_retries=None)
            return res.outcome.value

    for name in plan.stages:
        make(name)

    @app.task(name=RECONCILE_TASK, ignore_result=True, shared=False)
    def reconcile_task() -> dict:
        return reconcile(context()).to_dict()

    @app.task(name=WEBHOOK_TASK, bind=True, ignore_result=True, max_retries=None, shared=False)
    def webhook_task(self, delivery_id: int) -> None:
        delay = deliver(context(), delivery_id)
        if delay is not None:
            raise self.retry(countdown=delay, max_retries=None)


def install_worker_reconciler(app: Celery, settings: ServiceSettings, plan: Plan) -> None:
    """Run the reconciler in this worker's main process every ``reconcile_interval_s``, from
    Celery's ``worker_ready`` until ``worker_shutdown`` (``settings.worker_reconcile``)."""
    from celery import signals

    from services.embedded import Reconciler

    state: dict = {}

    def start(**_kw) -> None:
        ctx = build_context(settings, CeleryDispatcher(app, settings, plan))
        # pool children forked later must not share this process's database connections
        os.register_at_fork(after_in_child=lambda: ctx.db.engine.dispose(close=False))
        state["ctx"], state["rec"] = ctx, Reconciler(ctx, settings.reconcile_interval_s).start()
        log.info("worker reconciler: every %.0f s", settings.reconcile_interval_s)

    def stop(**_kw) -> None:
        rec, ctx = state.pop("rec", None), state.pop("ctx", None)
        if rec is not None:
            rec.stop()
        if ctx is not None:
            ctx.close()

    signals.worker_ready.connect(start, weak=False)
    signals.worker_shutdown.connect(stop, weak=False)
