"""The thin tasks: each stage task calls :func:`services.executor.execute_stage` and nothing else.

A worker child process builds its own :class:`~services.context.ServiceContext` on first use
(after the fork, so no database connection crosses processes). Transient trouble is retried
with Celery's ``retry`` after the executor's back-off; input and quality errors were already
recorded as failures and are not retried.
"""

from __future__ import annotations

import logging
import os
import socket
import threading

from celery import Celery

from services.context import ServiceContext, build_context
from services.graph import Plan
from services.settings import ServiceSettings

log = logging.getLogger(__name__)
_lock = threading.Lock()
_contexts: dict[int, ServiceContext] = {}


def worker_context(app: Celery) -> ServiceContext:
    """This process's context (built once per process)."""
    pid = os.getpid()
    with _lock:
        ctx = _contexts.get(pid)
        if ctx is None:
            from workers.celery_app import CeleryDispatcher

            settings: ServiceSettings = app.megovista_settings  # type: ignore[attr-defined]
            plan: Plan = app.megovista_plan  # type: ignore[attr-defined]
            ctx = build_context(settings, dispatcher=CeleryDispatcher(app, settings, plan))
            _contexts[pid] = ctx
        return ctx


def register_tasks(app: Celery, settings: ServiceSettings, plan: Plan) -> None:
    """A task per stage of ``plan`` (``megovista.stage.<name>``), the reconciler, webhooks."""
    from services.executor import Outcome, execute_stage
    from workers.celery_app import RECONCILE_TASK, WEBHOOK_TASK, stage_task_name

    def make(stage: str):
        @app.task(name=stage_task_name(stage), bind=True, acks_late=True, reject_on_worker_lost=True,
                  max_retries=None, ignore_result=True)
        def run_stage_task(self, episode_id: str) -> str:
            ctx = worker_context(app)
            owner = f"{socket.gethostname()}:{os.getpid()}:{self.request.id}"
            res = execute_stage(ctx, episode_id, stage, owner=owner)
            log.info("stage %s of %s: %s %s", stage, episode_id, res.outcome.value, res.detail)
            if res.outcome == Outcome.RETRY:
                raise self.retry(countdown=res.retry_in_s, max_retries=None)
            return res.outcome.value

        return run_stage_task

    for name in plan.stages:
        make(name)

    @app.task(name=RECONCILE_TASK, ignore_result=True)
    def reconcile_task() -> dict:
        from services.reconciler import reconcile

        return reconcile(worker_context(app)).to_dict()

    @app.task(name=WEBHOOK_TASK, bind=True, ignore_result=True, max_retries=None)
    def webhook_task(self, delivery_id: int) -> None:
        from services.webhooks import deliver

        delay = deliver(worker_context(app), delivery_id)
        if delay is not None:
            raise self.retry(countdown=delay, max_retries=None)
