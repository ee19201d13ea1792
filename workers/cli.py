"""The fleet's subcommands of ``megovista``: ``worker [-Q QUEUES]`` and ``beat`` (joined through
the ``megovista.commands`` entry-point group). Both read ``MEGOVISTA_*`` settings."""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from pathlib import Path

from services.cli import configure_logging
from services.context import plan_from_settings, resolve_plugins
from services.dispatch import CONTROL_QUEUE
from services.settings import ServiceSettings


def _fleet_settings() -> ServiceSettings:
    settings = ServiceSettings.from_env()
    if settings.broker_url is None:
        raise SystemExit("error: the fleet needs MEGOVISTA_BROKER_URL (embedded mode runs workers in-process)")
    return settings


def cmd_worker(a: argparse.Namespace) -> int:
    from workers.celery_app import make_celery

    configure_logging(a.log_level)
    settings = _fleet_settings()
    plan = plan_from_settings(settings)
    resolve_plugins(settings, plan)  # a missing plug-in stops the worker before it takes work
    queues = a.queues or ",".join(list(plan.stages) + [CONTROL_QUEUE])
    unknown = sorted(set(queues.split(",")) - set(plan.stages) - {CONTROL_QUEUE})
    if unknown:  # a stage not in the core yet: its worker waits for the stage to land
        logging.getLogger(__name__).warning(
            "queue(s) %s name no stage of the plan (%s); they stay empty until such a stage "
            "is registered", ", ".join(unknown), ", ".join(plan.stages))
    if settings.cpus:  # MEGOVISTA_CPUS: the pod's cores, shared by the pool's processes
        from megovista_core.scheduler import limit_threads

        limit_threads(max(1, settings.cpus // max(1, a.concurrency)))  # inherited by the forked pool
    app = make_celery(settings, plan)
    if settings.worker_reconcile:
        from workers.tasks import install_worker_reconciler

        install_worker_reconciler(app, settings, plan)
    argv = ["worker", "-Q", queues, "--concurrency", str(a.concurrency), "--loglevel", a.log_level,
            "--prefetch-multiplier", "1", "--without-gossip", "--without-mingle"]
    if a.hostname:
        argv += ["--hostname", a.hostname]
    if a.pool:
        argv += ["--pool", a.pool]
    app.worker_main(argv)
    return 0


def cmd_beat(a: argparse.Namespace) -> int:
    from workers.celery_app import make_celery

    configure_logging(a.log_level)
    settings = _fleet_settings()
    app = make_celery(settings, plan_from_settings(settings))
    schedule = a.schedule or str(Path(tempfile.gettempdir()) / f"megovista-beat-{os.getpid()}")
    app.start(["beat", "--schedule", schedule, "--loglevel", a.log_level])
    return 0


def add_worker_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``worker`` and ``beat`` to the ``megovista`` parser."""
    w = sub.add_parser("worker", help="run a Celery worker on some stage queues")
    w.add_argument("-Q", "--queues", help="comma-separated queues (default: every stage and control)")
    w.add_argument("-c", "--concurrency", type=int, default=1)
    w.add_argument("-n", "--hostname", help="worker node name")
    w.add_argument("--pool", help="Celery pool (default prefork)")
    w.add_argument("--log-level", default="INFO")
    w.set_defaults(func=cmd_worker)

    b = sub.add_parser("beat", help="run the scheduler that sends the reconciler every interval")
    b.add_argument("--schedule", help="beat's schedule file")
    b.add_argument("--log-level", default="INFO")
    b.set_defaults(func=cmd_beat)
