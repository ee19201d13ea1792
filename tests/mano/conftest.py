"""Fixtures of the hand-model tests: a test-made MANO folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.mano.mano_fixture import write_mano_dir


@pytest.fixture(scope="session")
def mano_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with test-made MANO_RIGHT.pkl / MANO_LEFT.pkl in the official layout."""
    return write_mano_dir(tmp_path_factory.mktemp("mano"), seed=3)
