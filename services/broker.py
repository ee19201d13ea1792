"""The Celery side every fleet process shares: queue layout, task names and the dispatcher.

The API process only *sends* (``megovista serve`` builds a :class:`CeleryDispatcher` over a
Celery app with the routes and no tasks); the ``workers`` package builds on the same
:func:`celery_app` and registers the tasks that consume the queues. Reliability settings
(DESIGN 7): ``acks_late`` (a message is acknowledged after its task returns),
``reject_on_worker_lost`` (a task whose worker process died goes back to the queue), prefetch 1
(a worker holds one message at a time, so long stages do not hide work from idle workers), a
Redis visibility timeout above the longest stage. The database stays the source of truth:
messages carry ids only, and a lease in ``stage_runs`` stops double runs when a message is
delivered twice. One queue per stage of the plan plus ``control`` for the reconciler and
webhooks, so each fleet scales on its own queue's depth.
"""

from __future__ import annotations

import time
import uuid

from celery import Celery
from kombu import Queue

from megovista_core.plan import Plan
from services.dispatch import CONTROL_QUEUE
from services.settings import ServiceSettings

RECONCILE_TASK = "megovista.reconcile"
WEBHOOK_TASK = "megovista.webhook"
BROKER_MARKER = "megovista-broker-marker"


def stage_task_name(stage: str) -> str:
    return f"megovista.stage.{stage}"


def celery_app(settings: ServiceSettings, plan: Plan) -> Celery:
    """A Celery app for ``settings`` with a queue and a route per stage of ``plan`` (no tasks)."""
    if not settings.broker_url:
        raise ValueError("a Celery app needs a broker_url (embedded mode runs in-process)")
    app = Celery("megovista", broker=settings.broker_url, set_as_current=False)
    queues = [Queue(n, routing_key=n) for n in plan.stages] + [Queue(CONTROL_QUEUE, routing_key=CONTROL_QUEUE)]
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        task_serializer="json", accept_content=["json"], result_serializer="json",
        task_queues=queues,
        task_default_queue=CONTROL_QUEUE,
        task_routes={**{stage_task_name(n): {"queue": n, "routing_key": n} for n in plan.stages},
                     RECONCILE_TASK: {"queue": CONTROL_QUEUE}, WEBHOOK_TASK: {"queue": CONTROL_QUEUE}},
        broker_transport_options={"visibility_timeout": settings.visibility_timeout_s,
                                  "global_keyprefix": settings.redis_key_prefix},
        broker_connection_retry_on_startup=True,
        worker_cancel_long_running_tasks_on_connection_loss=True,
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
        beat_schedule={"reconcile": {"task": RECONCILE_TASK, "schedule": settings.reconcile_interval_s,
                                     "options": {"queue": CONTROL_QUEUE,
                                                 "expires": max(1.0, settings.reconcile_interval_s)}}},
        timezone="UTC", enable_utc=True,
    )
    return app


class CeleryDispatcher:
    """Sends stage, webhook and control messages to the broker."""

    def __init__(self, app: Celery, settings: ServiceSettings, plan: Plan) -> None:
        self.app, self.settings, self.plan = app, settings, plan
        self._redis = None
        self._unreachable_since: float | None = None
        self._marker: bytes | None = None

    @classmethod
    def for_settings(cls, settings: ServiceSettings, plan: Plan) -> "CeleryDispatcher":
        return cls(celery_app(settings, plan), settings, plan)

    def send_stage(self, episode_id: str, stage: str, message_id: str, countdown: float = 0.0) -> None:
        self.app.send_task(stage_task_name(stage), args=[episode_id], queue=stage, routing_key=stage,
                           task_id=message_id or None, countdown=countdown or None)

    def send_webhook(self, delivery_id: int, countdown: float = 0.0) -> None:
        self.app.send_task(WEBHOOK_TASK, args=[delivery_id], queue=CONTROL_QUEUE, countdown=countdown or None)

    def revoke(self, message_ids: list[str]) -> None:
        self.app.control.revoke(message_ids)

    def _client(self):
        if self._redis is None:
            import redis

            self._redis = redis.Redis.from_url(self.settings.broker_url, socket_timeout=5)
        return self._redis

    def queue_depths(self) -> dict[str, int]:
        r = self._client()
        p = self.settings.redis_key_prefix
        return {q: int(r.llen(p + q)) for q in list(self.plan.stages) + [CONTROL_QUEUE]}

    def ping(self) -> None:
        self._client().ping()

    def broker_lost(self) -> tuple[str, bool] | None:
        """Why messages sent before now may be gone, and whether that is certain (then the
        reconciler records it on each episode); None when nothing was lost. Raises when the
        broker does not answer now. Asked once per reconciler pass.

        A marker key (under the deployment's key prefix) lives beside the queues. Missing
        where this process saw it before: the broker lost its keys — restarted without
        persistence, flushed or replaced — and every queued or unacknowledged message with them.
        Missing at this process's first look: a new deployment, or a loss while no reconciler
        ran (not certain). A broker this process could not reach on an earlier call may have
        refused sends meanwhile (certain).
        """
        key = self.settings.redis_key_prefix + BROKER_MARKER
        try:
            r = self._client()
            seen, self._marker = self._marker, r.get(key)
            if self._marker is None:
                value = uuid.uuid4().hex.encode()
                self._marker = value if r.set(key, value, nx=True) else r.get(key)
                created = self._marker == value
            else:
                created = False
        except Exception:
            if self._unreachable_since is None:
                self._unreachable_since = time.monotonic()
            raise
        since, self._unreachable_since = self._unreachable_since, None
        if created:
            if seen is None:
                return "the broker holds no marker yet (a new deployment, or emptied while no reconciler ran)", False
            return "the broker lost its messages (its marker key was gone: restarted empty, flushed or replaced)", True
        if since is not None:
            return f"the broker was unreachable for about {time.monotonic() - since:.0f} s", True
        return None
