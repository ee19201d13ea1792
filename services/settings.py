"""Service settings: one typed, frozen dataclass built once per process and passed down.

Production reads them from ``MEGOVISTA_*`` environment variables (:meth:`ServiceSettings.from_env`);
embedded mode builds them from one data folder (:meth:`ServiceSettings.embedded`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from megovista_core.errors import InputError

ENV_PREFIX = "MEGOVISTA_"


@dataclass(frozen=True)
class ServiceSettings:
    """Everything a service process needs to know.

    Attributes:
        database_url: SQLAlchemy URL (``postgresql+psycopg://...`` or ``sqlite:///path``).
        store_url: ``s3://bucket[/prefix]`` or ``file:///folder`` (the local-folder store).
        s3_endpoint_url: an S3-compatible server (MinIO, SeaweedFS); ``None`` for AWS.
        s3_region: region name given to boto3.
        s3_access_key, s3_secret_key: credentials; ``None`` uses boto3's default chain.
        broker_url: Celery broker (``redis://host:6379/0``); ``None`` runs work in-process
            (embedded mode).
        redis_key_prefix: prefix of every broker key (isolates deployments sharing a Redis).
        stages: the deployment's stage plan (dependencies are added); ``None`` runs every
            registered stage.
        graph: ``module:ATTR`` naming a ``{name: StageSpec}`` mapping to use instead of the
            core registry (alternative graphs, plug-in stages).
        allow_ungated_publish: allow a plan without ``qc`` while a ``qc`` stage is registered.
        plugins: plug-in inputs of this process as ``(name, path)`` pairs — the official MANO
            folder (``mano_dir``), a FoundationStereo export (``stereo_onnx``), an ego-aware
            detector (``hand_detector_onnx``); ``MEGOVISTA_PLUGINS=mano_dir=/models/mano,...``.
            Hashed by content into the stages' keys and recorded in their manifests.
        lease_ttl_s: a stage run's lease lasts this long without a heartbeat; with
            ``reconcile_interval_s`` it bounds the recovery of a killed worker's run
            (``lease_ttl_s + reconcile_interval_s``, 40 s by default).
        heartbeat_s: period of the running task's heartbeat (lease renewal, progress, cancel).
        cancel_check_s: a stage's progress reports look at the episode's state at most this
            often, so a cancel stops a running stage within about this long (0: heartbeat only).
        reconcile_interval_s: period of the reconciler (beat, and every worker's own timer).
        worker_reconcile: fleet workers run the reconciler themselves every
            ``reconcile_interval_s`` (a fleet without beat still heals).
        resend_after_s: a queued run not started after this long is re-sent.
        visibility_timeout_s: Redis visibility timeout; must exceed the longest stage.
        max_attempts: a stage run is failed after this many starts (worker losses, retries).
        retry_backoff_s: first transient-retry delay; doubles per attempt, capped at 10 minutes.
        work_dir: worker scratch space and the recording cache.
        cache_max_bytes: the recording cache is pruned (least recently used first) above this.
        max_part_bytes: largest upload part accepted.
        max_upload_bytes: largest recording accepted.
        project_max_uploading: most open (``uploading``) episodes per project.
        project_max_upload_bytes: most bytes in flight per project (declared sizes of open
            uploads, or the bytes they received when larger or undeclared).
        upload_expiry_s: an upload idle (no part, input or init) this long is canceled by the
            reconciler and its parts deleted.
        rate_limit_per_s, rate_limit_burst: requests per second (a token bucket per API key and
            API process) and the bucket's size; 0 disables. Above it: 429 with Retry-After.
        auth_cache_s: an API process keeps a verified key's principal this long (by the key's
            SHA-256; 0 disables), so most requests skip the key lookup; a key revoked
            elsewhere stops working within this time (at once in the revoking process).
        db_pool_size: database connections an API or worker process keeps open (as many
            again may open under bursts); the API serves up to 40 requests at once.
        metrics_token: a bearer token for ``/metrics`` (fleet-wide numbers, for Prometheus);
            an admin-scoped API key sees its own project's numbers. ``None``: only admin keys.
        create_bucket: ``megovista serve`` creates the S3 bucket when missing (else it refuses
            to start, naming the bucket).
        validate_decode: how much of a recording ``commit`` decodes (``sample`` or ``all``).
        cpus: the CPU budget of embedded mode's in-process workers (``0``: the machine's cores).
        embedded_workers: concurrent stage runs of embedded mode (``0``: follow ``cpus``, one per
            CPU, so an episode's ``head`` runs beside its ``detect → depth``). With more than one,
            each stage runs in a process of its own with ``cpus // embedded_workers`` threads
            (BLAS, OpenMP, OpenCV, torch capped; :mod:`megovista_core.scheduler`); with one, in the
            worker thread as it is.
        webhook_timeout_s: timeout of one webhook call.
        api_host, api_port: where ``megovista serve`` listens.
    """

    database_url: str = "sqlite:///megovista.db"
    store_url: str = "file://./megovista-store"
    s3_endpoint_url: str | None = None
    s3_region: str = "us-east-1"
    s3_access_key: str | None = None
    s3_secret_key: str | None = None
    broker_url: str | None = None
    redis_key_prefix: str = "megovista:"
    stages: tuple[str, ...] | None = None
    graph: str | None = None
    allow_ungated_publish: bool = False
    plugins: tuple[tuple[str, str], ...] = ()
    lease_ttl_s: float = 30.0
    heartbeat_s: float = 5.0
    cancel_check_s: float = 1.0
    reconcile_interval_s: float = 10.0
    worker_reconcile: bool = True
    resend_after_s: float = 1800.0
    visibility_timeout_s: int = 6 * 3600
    max_attempts: int = 5
    retry_backoff_s: float = 10.0
    work_dir: Path = field(default_factory=lambda: Path(tempfile.gettempdir()) / "megovista-work")
    cache_max_bytes: int = 50 * 1024 ** 3
    max_part_bytes: int = 256 * 1024 * 1024
    max_upload_bytes: int = 20 * 1024 ** 3
    project_max_uploading: int = 100
    project_max_upload_bytes: int = 200 * 1024 ** 3
    upload_expiry_s: float = 24 * 3600.0
    rate_limit_per_s: float = 20.0
    rate_limit_burst: int = 200
    auth_cache_s: float = 5.0
    db_pool_size: int = 20
    metrics_token: str | None = None
    create_bucket: bool = True
    validate_decode: str = "sample"
    cpus: int = 0
    embedded_workers: int = 0
    webhook_timeout_s: float = 10.0
    api_host: str = "127.0.0.1"
    api_port: int = 8000

    def __post_init__(self) -> None:
        if self.heartbeat_s <= 0 or self.lease_ttl_s <= self.heartbeat_s:
            raise InputError("the lease must outlive several heartbeats", field="lease_ttl_s",
                             rule="lease_ttl_s > heartbeat_s > 0")
        if self.validate_decode not in ("sample", "all"):
            raise InputError("validate_decode must be sample or all", field="validate_decode")
        if self.max_attempts < 1:
            raise InputError("max_attempts must be >= 1", field="max_attempts")
        if self.cpus < 0 or self.embedded_workers < 0:
            raise InputError("cpus and embedded_workers must be >= 0 (0: the machine's cores)",
                             field="cpus" if self.cpus < 0 else "embedded_workers")

    @property
    def embedded_mode(self) -> bool:
        """True when work runs in-process (no broker)."""
        return self.broker_url is None

    def embedded_stage_runs(self) -> tuple[int, int | None]:
        """(concurrent stage runs, CPUs each) of embedded mode; ``None``: one run at a time, in
        the worker thread with no thread caps."""
        from megovista_core.scheduler import cpu_budget

        budget = cpu_budget(self.cpus or None)
        runs = self.embedded_workers or budget
        return runs, (None if runs == 1 else max(1, budget // runs))

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> "ServiceSettings":
        """Settings from ``MEGOVISTA_<FIELD>`` variables (upper case), then ``overrides``.

        ``MEGOVISTA_STAGES`` is a comma-separated list; booleans read ``1/true/yes``.
        """
        env = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for f in fields(cls):
            raw = env.get(ENV_PREFIX + f.name.upper())
            if raw is None or raw == "":
                continue
            values[f.name] = _parse(f.name, raw, cls.__dataclass_fields__[f.name].default)
        values.update(overrides)
        return cls(**values)

    @classmethod
    def embedded(cls, data_dir: Path, **overrides: Any) -> "ServiceSettings":
        """Embedded mode: SQLite, the local-folder store and in-process workers under ``data_dir``."""
        data_dir = Path(data_dir).resolve()
        base: dict[str, Any] = dict(database_url=f"sqlite:///{data_dir / 'megovista.db'}",
                                    store_url=(data_dir / "store").as_uri(), broker_url=None,
                                    work_dir=data_dir / "work")
        base.update(overrides)
        return cls(**base)

    def with_(self, **changes: Any) -> "ServiceSettings":
        """A copy with some fields changed."""
        return replace(self, **changes)

    def to_env(self) -> dict[str, str]:
        """The ``MEGOVISTA_*`` variables that rebuild these settings in another process."""
        out: dict[str, str] = {}
        for f in fields(self):
            name, v = f.name, getattr(self, f.name)
            if v is None:
                continue
            if name == "plugins":
                v = ",".join(f"{k}={path}" for k, path in v)
            elif isinstance(v, tuple):
                v = ",".join(v)
            elif isinstance(v, bool):
                v = "true" if v else "false"
            out[ENV_PREFIX + f.name.upper()] = str(v)
        return out


def parse_plugins(items: list[str] | tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """``["mano_dir=/models/mano", ...]`` as ``(name, path)`` pairs.

    Raises:
        InputError: an item without ``=``.
    """
    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise InputError(f"a plug-in is NAME=PATH, got {item!r}", field="plugins")
        out.append((name.strip(), path.strip()))
    return tuple(out)


def _parse(name: str, raw: str, default: Any) -> Any:
    if name == "stages":
        return tuple(s.strip() for s in raw.split(",") if s.strip())
    if name == "plugins":
        return parse_plugins([s for s in raw.split(",") if s.strip()])
    if name == "work_dir":
        return Path(raw)
    if isinstance(default, bool):
        return raw.strip().lower() in ("1", "true", "yes", "on")
    try:
        if isinstance(default, int):
            return int(raw)
        if isinstance(default, float):
            return float(raw)
    except ValueError:
        raise InputError(f"{ENV_PREFIX}{name.upper()} must be a number, got {raw!r}",
                         field=name) from None
    return raw
