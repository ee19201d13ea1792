"""Service subcommands of ``megovista``: ``serve [--embedded]``, ``db upgrade``, ``apikey create``
(the fleet's ``worker`` and ``beat`` are in :mod:`workers.cli`). They join the ``megovista``
command line through the ``megovista.commands`` entry-point group.

``megovista serve`` is the API's composition root: it builds the context with the dispatcher of
its mode (a :class:`~services.broker.CeleryDispatcher`, or embedded mode's in-process queue).

Fleet processes read their settings from ``MEGOVISTA_*`` variables
(:meth:`services.settings.ServiceSettings.from_env`); ``--embedded`` builds them from one data
folder (``--data``, default ``./megovista-data``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import os
from dataclasses import fields
from pathlib import Path

from services.settings import ServiceSettings, parse_plugins

DEFAULT_DATA = "megovista-data"
# What --embedded decides itself (SQLite, the folder store, no broker, scratch under --data).
EMBEDDED_OWN = {"database_url", "store_url", "broker_url", "work_dir", "s3_endpoint_url", "s3_region",
                "s3_access_key", "s3_secret_key", "redis_key_prefix"}


def _settings(a: argparse.Namespace) -> ServiceSettings:
    over: dict = {}
    if getattr(a, "workers", None):
        over["embedded_workers"] = a.workers
    if getattr(a, "cpus", None):
        over["cpus"] = a.cpus
    if getattr(a, "plugin", None):
        over["plugins"] = parse_plugins(a.plugin)
    if getattr(a, "embedded", False):
        env = ServiceSettings.from_env()  # everything but where the data lives
        keep = {f.name: getattr(env, f.name) for f in fields(env) if f.name not in EMBEDDED_OWN}
        Path(a.data).mkdir(parents=True, exist_ok=True)
        return ServiceSettings.embedded(Path(a.data), **{**keep, **over})
    return ServiceSettings.from_env(**over)


def configure_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # clients that log whole URLs (a webhook's token) or signing material at INFO/DEBUG
    for noisy in ("httpx", "httpcore", "botocore", "boto3", "s3transfer", "urllib3"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, logging.getLogger().level))


def check_bucket(settings: ServiceSettings) -> None:
    """Before ``serve`` listens: the S3 bucket exists — created when missing if
    ``create_bucket`` (the default), else (or when creating it fails) exit 2 naming the bucket
    and the command that creates it."""
    if not settings.store_url.startswith("s3://"):
        return
    from services.storage import ObjectNotFound, open_store

    store = open_store(settings.store_url, endpoint_url=settings.s3_endpoint_url, region=settings.s3_region,
                       access_key=settings.s3_access_key, secret_key=settings.s3_secret_key)
    bucket = store.bucket  # type: ignore[attr-defined]
    endpoint = f" --endpoint-url {settings.s3_endpoint_url}" if settings.s3_endpoint_url else ""
    how = (f"create it (aws{endpoint} s3 mb s3://{bucket}) or start serve with "
           "MEGOVISTA_CREATE_BUCKET=true")
    try:
        store.ping()
        return
    except ObjectNotFound:
        pass
    except Exception as e:
        raise SystemExit(f"error: the object store {settings.store_url} does not answer "
                         f"({type(e).__name__}: {e})") from None
    if not settings.create_bucket:
        raise SystemExit(f"error: the S3 bucket {bucket!r} does not exist; {how}")
    try:
        store.ensure_bucket()  # type: ignore[attr-defined]
    except Exception as e:
        raise SystemExit(f"error: the S3 bucket {bucket!r} does not exist and creating it failed "
                         f"({type(e).__name__}: {e}); {how}") from None
    logging.getLogger(__name__).warning("created the missing S3 bucket %s", bucket)


def api_from_env():
    """The API app of one ``megovista serve --processes N`` process (its settings from the
    ``MEGOVISTA_*`` environment the supervisor passed down)."""
    from services.api import create_app
    from services.broker import CeleryDispatcher
    from services.context import build_context

    return create_app(build_context(ServiceSettings.from_env(), CeleryDispatcher.for_settings))


def cmd_serve(a: argparse.Namespace) -> int:
    import uvicorn

    from services.api import create_app

    configure_logging(a.log_level)
    settings = _settings(a)
    if a.embedded:
        from services.embedded import start_embedded

        ctx, rec = start_embedded(settings)
    else:
        from services.broker import CeleryDispatcher
        from services.context import build_context

        check_bucket(settings)
        ctx, rec = build_context(settings, CeleryDispatcher.for_settings), None
    print(json.dumps({"listening": f"http://{a.host}:{a.port}", "embedded": bool(a.embedded),
                      "plan": list(ctx.plan.stages), "publication_rule": ctx.plan.publication_rule,
                      "database": ctx.db.engine.url.render_as_string(hide_password=True),
                      "store": ctx.store.url}), flush=True)
    processes = max(1, getattr(a, "processes", 1) or 1)
    if processes > 1 and not a.embedded:
        # several API processes behind one socket (uvicorn's supervisor): no GIL shared between
        # the requests of different processes; each builds its context from the environment
        ctx.close()
        os.environ.update(settings.to_env())
        uvicorn.run("services.cli:api_from_env", factory=True, workers=processes, host=a.host, port=a.port,
                    log_level=a.log_level.lower(), timeout_graceful_shutdown=5)
        return 0
    try:
        uvicorn.run(create_app(ctx), host=a.host, port=a.port, log_level=a.log_level.lower(),
                    timeout_graceful_shutdown=5)
    finally:
        if rec is not None:
            rec.stop()
        ctx.close()
    return 0


def cmd_db_upgrade(a: argparse.Namespace) -> int:
    from services import db

    settings = _settings(a)
    db.upgrade(settings.database_url, a.revision)
    print(f"database at revision {a.revision}: "
          f"{db.make_engine(settings.database_url).url.render_as_string(hide_password=True)}")
    return 0


def cmd_apikey_create(a: argparse.Namespace) -> int:
    from services import db as dbmod
    from services.auth import create_api_key

    settings = _settings(a)
    if a.embedded:
        dbmod.upgrade(settings.database_url)
    database = dbmod.Database(settings.database_url)
    try:
        key, row = create_api_key(database, a.project, a.scopes, a.name)
    finally:
        database.dispose()
    if a.json:
        print(json.dumps({"key": key, "id": row.id, "prefix": row.prefix, "project": row.project,
                          "scopes": row.scopes.split(",")}))
    else:
        print(key)
    return 0


def add_service_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``serve``, ``db`` and ``apikey`` to the ``megovista`` parser.

    Raises:
        ImportError: the ``service`` extra is not installed (the command line then leaves
            these commands out).
    """
    for module in ("fastapi", "uvicorn", "sqlalchemy", "alembic"):
        if importlib.util.find_spec(module) is None:
            raise ImportError(f"the service commands need megovista[service] ({module} is missing)")

    def embedded_flags(p: argparse.ArgumentParser) -> None:
        p.add_argument("--embedded", action="store_true",
                       help="SQLite, the local-folder store and in-process workers under --data")
        p.add_argument("--data", default=DEFAULT_DATA, help="embedded mode's data folder")

    s = sub.add_parser("serve", help="run the REST API (--embedded: with in-process workers, no servers)")
    embedded_flags(s)
    s.add_argument("--host", default=os.environ.get("MEGOVISTA_API_HOST", "127.0.0.1"))
    s.add_argument("--port", type=int, default=int(os.environ.get("MEGOVISTA_API_PORT", "8000")))
    s.add_argument("--workers", type=int, default=0,
                   help="concurrent stage runs (embedded; default: one per CPU of --cpus, each in a process "
                        "of its own with its share of the threads)")
    s.add_argument("--cpus", type=int, default=0,
                   help="CPU budget of the in-process workers (embedded; default MEGOVISTA_CPUS or the machine's cores)")
    s.add_argument("--plugin", action="append", metavar="NAME=PATH",
                   help="a plug-in input of the in-process workers: mano_dir=DIR, stereo_onnx=FILE, "
                        "hand_detector_onnx=FILE (repeatable; or MEGOVISTA_PLUGINS)")
    s.add_argument("--processes", type=int, default=int(os.environ.get("MEGOVISTA_API_PROCESSES", "1")),
                   help="API processes sharing the port (not with --embedded; default 1)")
    s.add_argument("--log-level", default="info")
    s.set_defaults(func=cmd_serve)

    d = sub.add_parser("db", help="database migrations")
    dsub = d.add_subparsers(dest="db_command", required=True)
    u = dsub.add_parser("upgrade", help="run the Alembic migrations")
    embedded_flags(u)
    u.add_argument("revision", nargs="?", default="head")
    u.set_defaults(func=cmd_db_upgrade)

    k = sub.add_parser("apikey", help="API keys")
    ksub = k.add_subparsers(dest="apikey_command", required=True)
    c = ksub.add_parser("create", help="create a key (printed once; only its hash is stored)")
    embedded_flags(c)
    c.add_argument("--project", required=True)
    c.add_argument("--scopes", default="upload,read", help="comma-separated: upload, read, review, admin")
    c.add_argument("--name", default="")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_apikey_create)
