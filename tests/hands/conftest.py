"""Fixtures of the hand front-end tests: a test-made MANO folder, the simulator's MID camera."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from mano_fixture import write_mano_dir  # noqa: E402

from megovista_core.camera.kannala_brandt import KannalaBrandt  # noqa: E402
from megovista_core.sim.rig_model import make_device  # noqa: E402


@pytest.fixture(scope="session")
def mano_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with test-made MANO_RIGHT.pkl / MANO_LEFT.pkl in the official layout."""
    return write_mano_dir(tmp_path_factory.mktemp("mano"), seed=3)


@pytest.fixture(scope="session")
def mid_camera() -> KannalaBrandt:
    """The simulator's 190° MID fisheye at 800×800."""
    return make_device(0, 800, 800, ("mid", "left", "right"), True).calibration.mid.model
