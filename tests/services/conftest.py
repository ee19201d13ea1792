"""Server fixtures of the service tests: the real PostgreSQL, Redis and SeaweedFS (S3).

PostgreSQL (127.0.0.1:5432, trust auth) and Redis (127.0.0.1:6379) run on the development and
CI machines (``.ci/run`` starts them when they are not answering); each test run gets its own
PostgreSQL database ``megovista_test_<random>`` (dropped after) and its own Redis database
number and key prefix (its keys deleted after). SeaweedFS is started here from ``.venv/bin/weed``
on free ports with a temporary folder, unless ``MEGOVISTA_TEST_S3_ENDPOINT`` names a running
one (``.ci/run`` starts one and sets it). When a server is missing the tests that need it
skip with the reason — and fail under CI (``CI`` set), where a skip would hide a broken setup.
"""

from __future__ import annotations

import os
import random
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Callable, Iterator

import pytest

from benchmarks import devservers as dv
from services.settings import ServiceSettings
from tests.services.graph_for_tests import GRAPH_PATH

PG_ADMIN = os.environ.get("MEGOVISTA_TEST_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_HOST, REDIS_PORT = "127.0.0.1", int(os.environ.get("MEGOVISTA_TEST_REDIS_PORT", "6379"))


def _missing(what: str) -> None:
    msg = f"{what} is not answering (start it, or run .ci/run, which does)"
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def pg_databases() -> Iterator[Callable[[], str]]:
    """A factory of fresh, empty PostgreSQL databases (SQLAlchemy URLs), all dropped at the end."""
    if not dv.answers("127.0.0.1", 5432):
        _missing("PostgreSQL at 127.0.0.1:5432")
    made: list[str] = []

    def make() -> str:
        name = f"megovista_test_{uuid.uuid4().hex[:10]}"
        url = dv.create_postgres_database(PG_ADMIN, name)
        made.append(name)
        return url

    yield make
    for name in made:
        dv.drop_postgres_database(PG_ADMIN, name)


@pytest.fixture(scope="session")
def pg_url(pg_databases: Callable[[], str]) -> str:
    """A migrated PostgreSQL database for this test run."""
    from services.db import upgrade

    url = pg_databases()
    upgrade(url)
    return url


@pytest.fixture(scope="session")
def redis_broker() -> Iterator[tuple[str, str]]:
    """(broker URL on a random database number, key prefix of this run); keys removed after."""
    if not dv.answers(REDIS_HOST, REDIS_PORT):
        _missing(f"Redis at {REDIS_HOST}:{REDIS_PORT}")
    import redis

    db = random.Random(uuid.uuid4().int).randrange(1, 16)
    prefix = f"megovista-test-{uuid.uuid4().hex[:8]}:"
    url = f"redis://{REDIS_HOST}:{REDIS_PORT}/{db}"
    yield url, prefix
    r = redis.Redis.from_url(url)
    for k in r.scan_iter(match=f"{prefix}*", count=500):
        r.delete(k)


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """An S3 endpoint: ``MEGOVISTA_TEST_S3_ENDPOINT`` or a SeaweedFS started for this run."""
    given = os.environ.get("MEGOVISTA_TEST_S3_ENDPOINT")
    if given:
        yield given
        return
    try:
        server = dv.start_seaweedfs()
    except (FileNotFoundError, RuntimeError) as e:
        _missing(f"SeaweedFS ({e})")
    yield server.endpoint
    server.stop()


@pytest.fixture
def s3_bucket(s3_endpoint: str) -> Iterator[str]:
    """A fresh bucket (emptied and removed after)."""
    name = f"megovista-{uuid.uuid4().hex[:12]}"
    dv.s3_ready(s3_endpoint, name)
    yield name
    dv.delete_bucket(s3_endpoint, name)


@pytest.fixture
def work_dir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="megovista-svc-test-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="session")
def recording(tiny_episode: Path) -> Path:
    """The session's tiny simulated recording (1 s, 30 fps, 160×160, three cameras, IMU)."""
    return tiny_episode / "recording.mcap"


def embedded_settings(data_dir: Path, **over) -> ServiceSettings:
    """Embedded settings on the test graph with fast heartbeats and leases."""
    base = dict(graph=GRAPH_PATH, heartbeat_s=0.2, lease_ttl_s=2.0, reconcile_interval_s=0.5,
                resend_after_s=5.0, retry_backoff_s=0.2, embedded_workers=2)
    base.update(over)
    return ServiceSettings.embedded(data_dir, **base)
