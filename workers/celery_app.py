"""The fleet's Celery application: :func:`services.broker.celery_app` plus the tasks that
consume its queues (one per stage of the plan, and ``control`` for the reconciler and webhooks).

This package is the fleet's composition root: it imports the service, never the reverse.
"""

from __future__ import annotations

from celery import Celery

from megovista_core.plan import Plan
from services.broker import celery_app
from services.settings import ServiceSettings
from workers.tasks import register_tasks


def make_celery(settings: ServiceSettings, plan: Plan) -> Celery:
    """The worker's (and beat's) Celery app for ``settings`` with a task per stage of ``plan``."""
    app = celery_app(settings, plan)
    register_tasks(app, settings, plan)
    return app
