"""Limits: a per-key request rate (token bucket) and per-project upload quotas.

The rate limit is a token bucket per API key in each API process (``rate_limit_per_s`` tokens a
second, at most ``rate_limit_burst``): N API replicas allow N times the rate, which bounds a
runaway client without a shared store in the request path. Quotas are counted from the
database, so every replica enforces the same numbers: open uploads per project
(``project_max_uploading``) and bytes in flight per project (``project_max_upload_bytes``: per
open upload, its declared size or what it received, whichever is larger).
"""

from __future__ import annotations

import math
import threading
import time

from sqlalchemy import func, select

from megovista_core.errors import InputError
from services.context import ServiceContext
from services.models import UPLOADING, Episode, UploadPart


class QuotaExceeded(InputError):
    """A limit of the caller's project or key (HTTP 429 with ``Retry-After``)."""

    def __init__(self, message: str, *, field: str | None = None, rule: str | None = None,
                 retry_after_s: float = 60.0) -> None:
        super().__init__(message, field=field, rule=rule)
        self.retry_after_s = retry_after_s


class RateLimiter:
    """Token buckets by key id; thread-safe.

    Args:
        rate_per_s: tokens added per second (0 or less: no limit).
        burst: the bucket's capacity.
    """

    def __init__(self, rate_per_s: float, burst: int, max_keys: int = 100_000) -> None:
        self.rate, self.burst, self.max_keys = float(rate_per_s), max(1, int(burst)), max_keys
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str, now: float | None = None) -> float | None:
        """Take one token for ``key``: ``None`` when allowed, else the seconds until one is."""
        if self.rate <= 0:
            return None
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, last = self._buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - last) * self.rate)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                return None
            self._buckets[key] = (tokens, now)
            if len(self._buckets) > self.max_keys:  # forget the idle ones (full buckets)
                self._buckets = {k: v for k, v in self._buckets.items()
                                 if v[0] + (now - v[1]) * self.rate < self.burst}
            return (1.0 - tokens) / self.rate


def retry_after_header(seconds: float) -> str:
    return str(max(1, math.ceil(seconds)))


def project_in_flight(ctx: ServiceContext, project: str, exclude: str | None = None) -> tuple[int, int]:
    """(open uploads, bytes in flight) of ``project``, leaving out episode ``exclude``."""
    with ctx.db.session() as s:
        rows = list(s.execute(select(Episode.id, Episode.expected_size)
                              .where(Episode.project == project, Episode.state == UPLOADING)))
        received = dict(s.execute(select(UploadPart.episode_id, func.sum(UploadPart.size_bytes))
                                  .join(Episode, Episode.id == UploadPart.episode_id)
                                  .where(Episode.project == project, Episode.state == UPLOADING)
                                  .group_by(UploadPart.episode_id)).all())
    rows = [(i, e) for i, e in rows if i != exclude]
    return len(rows), sum(max(int(e or 0), int(received.get(i) or 0)) for i, e in rows)


def check_new_upload(ctx: ServiceContext, project: str, size_bytes: int | None) -> None:
    """Raise :class:`QuotaExceeded` when opening one more upload would exceed a project quota."""
    n, in_flight = project_in_flight(ctx, project)
    st = ctx.settings
    if n >= st.project_max_uploading:
        raise QuotaExceeded(f"project {project} has {n} open uploads (at most {st.project_max_uploading}); "
                            "commit or cancel one first", field="project", rule="project_max_uploading")
    if in_flight + int(size_bytes or 0) > st.project_max_upload_bytes:
        raise QuotaExceeded(f"project {project} has {in_flight} bytes in open uploads; {size_bytes} more "
                            f"exceeds its quota of {st.project_max_upload_bytes}", field="size_bytes",
                            rule="project_max_upload_bytes")


def part_budget(ctx: ServiceContext, ep: Episode, number: int) -> tuple[int, str]:
    """The most bytes part ``number`` of ``ep`` may have, and the rule that sets it: the part
    limit, what is left of the declared (or largest) file size, and — for an upload of
    undeclared size — what is left of the project's bytes in flight."""
    st = ctx.settings
    with ctx.db.session() as s:
        others = int(s.scalar(select(func.coalesce(func.sum(UploadPart.size_bytes), 0))
                              .where(UploadPart.episode_id == ep.id, UploadPart.number != number)) or 0)
    budget, rule = st.max_part_bytes, "max_part_bytes"
    cap = ep.expected_size or st.max_upload_bytes
    if cap - others < budget:
        budget, rule = cap - others, ("size_bytes" if ep.expected_size else "max_upload_bytes")
    if ep.expected_size is None:
        _, in_flight = project_in_flight(ctx, ep.project, exclude=ep.id)
        left = st.project_max_upload_bytes - in_flight - others
        if left < budget:
            budget, rule = left, "project_max_upload_bytes"
    return max(0, budget), rule
