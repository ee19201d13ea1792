"""Where work is sent: the dispatcher interface, and embedded mode's in-memory queue.

The orchestrator records intent in the database and then asks a dispatcher to deliver a
message carrying ids only. Two implementations: :class:`LocalQueue` (embedded mode; the
in-process workers of :mod:`services.embedded` consume it) and
:class:`services.broker.CeleryDispatcher` (a Redis broker, one queue per stage, consumed by the
``workers`` fleet). A dispatcher only sends: nothing here runs a stage, so the context that holds
a dispatcher never depends on the code that executes work.
"""

from __future__ import annotations

import queue
import threading
from typing import Protocol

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

    # optional: ``broker_lost() -> str | None`` — why messages sent earlier may be gone (the
    # reconciler then re-sends every queued run at once); a dispatcher without it never loses any


class LocalQueue:
    """Embedded mode's broker: two in-memory queues (stage runs, webhook deliveries) with
    delayed sends. A stage message is ``(episode_id, stage)``, a webhook message a delivery id;
    :meth:`get_stage` / :meth:`get_webhook` return ``None`` once the queue is shut down."""

    def __init__(self) -> None:
        self._stages: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self._webhooks: queue.Queue[int | None] = queue.Queue()
        self._lock = threading.Lock()
        self._timers: set[threading.Timer] = set()
        self._closed = False

    def _later(self, countdown: float, q: queue.Queue, item: object) -> None:
        if self._closed:
            return
        if countdown <= 0:
            q.put(item)
            return
        t = threading.Timer(countdown, self._fire, args=(q, item))
        t.daemon = True
        with self._lock:
            self._timers.add(t)
        t.start()

    def _fire(self, q: queue.Queue, item: object) -> None:
        with self._lock:
            self._timers = {t for t in self._timers if t.is_alive() and t is not threading.current_thread()}
        if not self._closed:
            q.put(item)

    def send_stage(self, episode_id: str, stage: str, message_id: str, countdown: float = 0.0) -> None:
        self._later(countdown, self._stages, (episode_id, stage))

    def send_webhook(self, delivery_id: int, countdown: float = 0.0) -> None:
        self._later(countdown, self._webhooks, delivery_id)

    def revoke(self, message_ids: list[str]) -> None:
        """Nothing to drop: a queued run of a canceled episode finds it canceled and stops."""

    def queue_depths(self) -> dict[str, int]:
        return {"inprocess": self._stages.qsize()}

    def ping(self) -> None:
        if self._closed:
            raise RuntimeError("the in-process queue is shut down")

    def get_stage(self) -> tuple[str, str] | None:
        return None if self._closed else self._stages.get()

    def get_webhook(self) -> int | None:
        return None if self._closed else self._webhooks.get()

    def shutdown(self, consumers: int = 1) -> None:
        """Stop delivering; wakes up to ``consumers`` waiting readers of each queue."""
        self._closed = True
        with self._lock:
            for t in self._timers:
                t.cancel()
        for _ in range(max(1, consumers)):
            self._stages.put(None)
            self._webhooks.put(None)
