"""Fixtures for the eval tests (the episode builder is in ``eval_synth.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from eval_synth import Episode, make_episode


@pytest.fixture(scope="session")
def episode() -> Episode:
    return make_episode(0)


@pytest.fixture()
def episode_dirs(tmp_path: Path, episode: Episode) -> tuple[Path, Path]:
    """(labels, reference) folders of the perfect episode."""
    return episode.write_labels(tmp_path), episode.write_reference(tmp_path)
