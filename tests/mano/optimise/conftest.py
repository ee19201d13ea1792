"""Fixtures for the sequence-optimiser tests: synthetic problems from the simulator's truth
(no rendering), float64 throughout, seeded."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from benchmarks.synthetic_hands import (
    SyntheticNoise,
    SyntheticProblem,
    make_problem,
)
from megovista_core.mano.layer import HandLayer, builtin_hand_layer
from megovista_core.mano.optimise import (
    OptimiseConfig,
    SequenceResult,
    optimise_sequence,
)
from megovista_core.sim.detections import DetectorModel
from megovista_core.sim.episode import SimConfig

# 1.5 s at 30 fps, 320×320: 45 frames, two hands.
SMALL = SimConfig(seed=4, day=0, seconds=1.5, fps=30.0, width=320, height=320)
NOISE_FREE = SyntheticNoise(detector=DetectorModel(keypoint_sigma=0.0, outlier_rate=0.0, miss_rate=0.0,
                                                   flip_rate=0.0),
                            depth_sigma_m=0.0, depth_outlier_rate=0.0, depth_missing_rate=0.0,
                            init_pose_sigma_rad=0.0, init_orient_sigma_rad=0.0, init_depth_sigma_m=0.0,
                            init_lateral_sigma_m=0.0, init_betas_sigma=0.0)


@pytest.fixture(scope="session", autouse=True)
def _one_thread() -> Iterator[None]:
    """Two shared cores: keep torch to one thread in these tests (session-wide, so the
    session fixtures below run single-threaded too); restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def layers() -> dict[str, HandLayer]:
    return {s: builtin_hand_layer(s) for s in ("left", "right")}


@pytest.fixture(scope="session")
def small_problem() -> SyntheticProblem:
    """Noisy observations (the stand-in detector's model) and a noisy per-frame init."""
    return make_problem(SMALL, SyntheticNoise(), seed=1)


@pytest.fixture(scope="session")
def small_result(small_problem: SyntheticProblem, layers: dict[str, HandLayer]) -> SequenceResult:
    p = small_problem
    return optimise_sequence(p.observations, p.init, p.world_from_rig, p.calibration, layers,
                             OptimiseConfig())


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(20260907)
