"""Where work is sent: the dispatcher interface and the in-process one of embedded mode.

The orchestrator records intent in the database and then asks a dispatcher to deliver a
message carrying ids only. Two implementations share every other line of the service:
:class:`InProcessDispatcher` (embedded mode: a thread pool in the API process) and
:class:`workers.celery_app.CeleryDispatcher` (a Redis broker, one queue per stage).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from services.context import ServiceContext

log = logging.getLogger(__name__)

CONTROL_QUEUE = "control"


class Dispatcher(Protocol):
    """Delivers work messages (ids only)."""

    def send_stage(self, episode_id: str, stage: str, message_id: str, countdown: float = 0.0) -> None:
        """Ask a worker of ``stage``'s queue to run that stage of that episode."""

    def send_webhook(self, delivery_id: int, countdown: float = 0.0) -> None:
        """Ask for one webhook delivery attempt."""

    def revoke(self, message_ids: list[str]) -> None:
        """Best effort: drop messages not started yet (cancellation stays cooperative)."""

    def queue_depths(self) -> dict[str, int]:
        """Messages waiting per queue."""

    def ping(self) -> None:
        """Raise when the broker does not answer."""


class InProcessDispatcher:
    """Embedded mode: stage runs execute on a thread pool of this process.

    The same executor as a Celery worker runs each message; a transient failure is re-sent
    after its back-off delay with a timer.

    Args:
        workers: stage threads.
    """

    def __init__(self, workers: int = 1) -> None:
        self._pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="megovista-stage")
        self._hooks = ThreadPoolExecutor(1, thread_name_prefix="megovista-webhook")
        self._ctx: ServiceContext | None = None
        self._lock = threading.Lock()
        self._waiting = 0
        self._timers: set[threading.Timer] = set()
        self._closed = False

    def bind(self, ctx: "ServiceContext") -> None:
        self._ctx = ctx

    def _later(self, countdown: float, fn, *args) -> None:
        if countdown <= 0:
            fn(*args)
            return
        t = threading.Timer(countdown, self._fire, args=(fn, args))
        t.daemon = True
        with self._lock:
            self._timers.add(t)
        t.start()

    def _fire(self, fn, args) -> None:
        with self._lock:
            self._timers = {t for t in self._timers if t.is_alive() and t is not threading.current_thread()}
        if not self._closed:
            fn(*args)

    def send_stage(self, episode_id: str, stage: str, message_id: str, countdown: float = 0.0) -> None:
        self._later(countdown, self._submit_stage, episode_id, stage)

    def _submit_stage(self, episode_id: str, stage: str) -> None:
        if self._closed:
            return
        with self._lock:
            self._waiting += 1
        self._pool.submit(self._run_stage, episode_id, stage)

    def _run_stage(self, episode_id: str, stage: str) -> None:
        from services.executor import Outcome, execute_stage

        with self._lock:
            self._waiting -= 1
        assert self._ctx is not None, "dispatcher not bound to a context"
        try:
            res = execute_stage(self._ctx, episode_id, stage, owner=f"embedded:{threading.get_ident()}")
        except Exception:  # the reconciler heals what is left behind
            log.exception("stage %s of %s crashed outside its run", stage, episode_id)
            return
        if res.outcome == Outcome.RETRY:
            self.send_stage(episode_id, stage, "", countdown=res.retry_in_s or 0.0)

    def send_webhook(self, delivery_id: int, countdown: float = 0.0) -> None:
        self._later(countdown, self._submit_webhook, delivery_id)

    def _submit_webhook(self, delivery_id: int) -> None:
        if not self._closed:
            self._hooks.submit(self._run_webhook, delivery_id)

    def _run_webhook(self, delivery_id: int) -> None:
        from services.webhooks import deliver

        assert self._ctx is not None
        try:
            delay = deliver(self._ctx, delivery_id)
        except Exception:
            log.exception("webhook delivery %s crashed", delivery_id)
            return
        if delay is not None:
            self.send_webhook(delivery_id, countdown=delay)

    def revoke(self, message_ids: list[str]) -> None:
        """Nothing to drop: a queued run of a canceled episode finds it canceled and stops."""

    def queue_depths(self) -> dict[str, int]:
        with self._lock:
            return {"inprocess": self._waiting}

    def ping(self) -> None:
        if self._closed:
            raise RuntimeError("the in-process dispatcher is shut down")

    def shutdown(self, wait: bool = True) -> None:
        self._closed = True
        with self._lock:
            for t in self._timers:
                t.cancel()
        self._pool.shutdown(wait=wait, cancel_futures=True)
        self._hooks.shutdown(wait=wait, cancel_futures=True)
