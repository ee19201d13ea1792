"""Prometheus ``/metrics``: queue depth, stage durations, failures — read at scrape time.

The numbers come from the database and the broker, not from per-process counters, so every
API replica reports the fleet's truth and a restart loses nothing. The collector is registered
on a private registry per request (no global state). ``/metrics`` needs a credential: the
``metrics_token`` setting (Prometheus; the fleet's numbers) or an admin-scoped API key (its own
project's episodes and stage runs only, no queue depths).
"""

from __future__ import annotations

import logging
from typing import Iterator

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, SummaryMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select

from services.context import ServiceContext
from services.models import FAILED, SUCCEEDED, Episode, StageRun

log = logging.getLogger(__name__)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class ServiceCollector(Collector):
    """Fleet-wide gauges and counters from the database and the broker."""

    def __init__(self, ctx: ServiceContext, project: str | None = None) -> None:
        self.ctx, self.project = ctx, project

    def collect(self) -> Iterator:
        if self.project is None:  # the fleet's queues: operators only
            depth = GaugeMetricFamily("megovista_queue_depth", "Messages waiting per queue", labels=["queue"])
            try:
                for q, n in self.ctx.dispatcher.queue_depths().items():
                    depth.add_metric([q], n)
            except Exception:
                log.warning("queue depth unavailable", exc_info=True)
            yield depth
        episodes = GaugeMetricFamily("megovista_episodes", "Episodes by state", labels=["state"])
        runs = GaugeMetricFamily("megovista_stage_runs", "Stage runs by stage and status",
                                 labels=["stage", "status"])
        failures = CounterMetricFamily("megovista_stage_failures", "Failed stage runs", labels=["stage"])
        durations = SummaryMetricFamily("megovista_stage_duration_seconds",
                                        "Wall time of computed (not reused) stage runs", labels=["stage"])
        mine = [] if self.project is None else [Episode.project == self.project]
        runs_mine = [] if self.project is None else [StageRun.episode_id.in_(
            select(Episode.id).where(Episode.project == self.project))]
        with self.ctx.db.session() as s:
            for state, n in s.execute(select(Episode.state, func.count()).where(Episode.duplicate_of.is_(None), *mine)
                                      .group_by(Episode.state)):
                episodes.add_metric([state], n)
            for stage, status, n in s.execute(select(StageRun.stage, StageRun.status, func.count())
                                              .where(*runs_mine).group_by(StageRun.stage, StageRun.status)):
                runs.add_metric([stage, status], n)
                if status == FAILED:
                    failures.add_metric([stage], n)
            for stage, n, total in s.execute(
                    select(StageRun.stage, func.count(), func.coalesce(func.sum(StageRun.wall_time_s), 0.0))
                    .where(StageRun.status == SUCCEEDED, StageRun.reused.is_(False),
                           StageRun.wall_time_s.is_not(None), *runs_mine).group_by(StageRun.stage)):
                durations.add_metric([stage], count_value=n, sum_value=float(total))
        yield episodes
        yield runs
        yield failures
        yield durations


def make_registry(ctx: ServiceContext, project: str | None = None) -> CollectorRegistry:
    """A registry of the fleet's numbers, or of one ``project``'s (no queue depths)."""
    reg = CollectorRegistry(auto_describe=False)
    reg.register(ServiceCollector(ctx, project))
    return reg


def render(registry: CollectorRegistry) -> bytes:
    return generate_latest(registry)
