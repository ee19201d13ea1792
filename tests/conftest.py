"""Shared fixtures: tiny simulated episodes (seconds long, a few hundred pixels)."""

from __future__ import annotations

from pathlib import Path

import pytest

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.sim.episode import SimConfig, simulate_episode
from megovista_core.sim.rig_model import make_device

TINY = SimConfig(seed=5, day=1, seconds=1.0, fps=30.0, width=160, height=160, bystanders=1,
                 workers=1)


@pytest.fixture(scope="session")
def tiny_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1 s, 30 fps, 160×160 three-camera episode with one bystander."""
    out = tmp_path_factory.mktemp("tiny_episode")
    simulate_episode(TINY, out)
    return out


@pytest.fixture(scope="session")
def mid_camera() -> KannalaBrandt:
    """The simulator's 190° MID fisheye at 800×800."""
    return make_device(0, 800, 800, ("mid", "left", "right"), True).calibration.mid.model


# Fixtures that start or need the real servers (tests/services/conftest.py).
SERVER_FIXTURES = {"pg_url", "pg_databases", "redis_broker", "s3_endpoint", "s3_bucket"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test on the real servers is ``servers`` and ``slow``: ``pytest -m "not slow"`` (the
    quick tier of the README) needs no server and no long run."""
    for item in items:
        if SERVER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.servers)
            item.add_marker(pytest.mark.slow)
