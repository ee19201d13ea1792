"""Completion webhooks: one delivery row per terminal state change, POSTed with retries.

The body is JSON ``{"event", "episode_id", "project", "state", "at"}``; with a secret given at
upload, ``X-Megovista-Signature: sha256=<hex HMAC of the body>`` signs it. A delivery is retried
with back-off (1 s, 2 s, 4 s, ... capped at 10 min) up to :data:`MAX_ATTEMPTS` times; the
reconciler re-sends deliveries whose message was lost.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import logging
from typing import TYPE_CHECKING

import httpx
from sqlalchemy import update
from sqlalchemy.orm import Session

from services.models import PENDING, Episode, WebhookDelivery, utcnow

if TYPE_CHECKING:
    from services.context import ServiceContext

log = logging.getLogger(__name__)
MAX_ATTEMPTS = 8


def enqueue(s: Session, ep: Episode, event: str) -> int | None:
    """Add a delivery for ``event`` when the episode has a webhook; returns its id."""
    if not ep.webhook_url:
        return None
    payload = {"event": event, "episode_id": ep.id, "project": ep.project, "state": event,
               "at": utcnow().isoformat() + "Z"}
    d = WebhookDelivery(episode_id=ep.id, event=event, payload=payload, next_attempt_at=utcnow())
    s.add(d)
    s.flush()
    return d.id


def _for_log(url: str) -> str:
    """A webhook URL without its query and user info (hooks often carry a token there)."""
    from urllib.parse import urlsplit

    u = urlsplit(url)
    return f"{u.scheme}://{u.hostname or ''}{':' + str(u.port) if u.port else ''}{u.path}"


def deliver(ctx: "ServiceContext", delivery_id: int | None) -> float | None:
    """One delivery attempt.

    Returns:
        Seconds until the next attempt, or ``None`` when done (delivered or given up).
    """
    if delivery_id is None:
        return None
    with ctx.db.session() as s:
        d = s.get(WebhookDelivery, delivery_id)
        if d is None or d.status != PENDING:
            return None
        ep = s.get(Episode, d.episode_id)
        url, secret, payload, attempt = ep.webhook_url, ep.webhook_secret, d.payload, d.attempts + 1
        # Claim this attempt so a concurrent sender backs off.
        claimed = s.execute(update(WebhookDelivery)
                            .where(WebhookDelivery.id == delivery_id, WebhookDelivery.attempts == d.attempts)
                            .values(attempts=attempt,
                                    next_attempt_at=utcnow() + dt.timedelta(seconds=ctx.settings.webhook_timeout_s * 3))
                            .execution_options(synchronize_session=False)).rowcount
    if not claimed:
        return None
    body = json.dumps(payload, sort_keys=True).encode()
    headers = {"Content-Type": "application/json", "X-Megovista-Event": payload["event"],
               "X-Megovista-Delivery": str(delivery_id)}
    if secret:
        headers["X-Megovista-Signature"] = "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()
    code, error = None, None
    try:
        r = httpx.post(url, content=body, headers=headers, timeout=ctx.settings.webhook_timeout_s)
        code = r.status_code
        ok = 200 <= code < 300
        if not ok:
            error = f"HTTP {code}"
    except httpx.HTTPError as e:
        ok, error = False, f"{type(e).__name__}: {str(e).replace(url, _for_log(url))}"
    delay = min(600.0, 2.0 ** (attempt - 1))
    with ctx.db.session() as s:
        d = s.get(WebhookDelivery, delivery_id)
        d.last_status_code, d.last_error = code, error
        if ok:
            d.status, d.delivered_at, d.next_attempt_at = "delivered", utcnow(), None
            return None
        if attempt >= MAX_ATTEMPTS:
            d.status, d.next_attempt_at = "failed", None
            log.warning("webhook %s to %s given up after %d attempts: %s", delivery_id, _for_log(url), attempt,
                        error)
            return None
        d.next_attempt_at = utcnow() + dt.timedelta(seconds=delay)
    return delay
