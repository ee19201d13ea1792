"""Fixtures of the importer tests: small simulated ASL and KITTI folders and their imports."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.asl import import_asl
from megovista_core.importers.kitti import import_kitti
from megovista_core.importers.output import ImportReport
from megovista_core.sim.episode import SimConfig

from .synth import (AslDataset, KittiDataset, equidistant_pair, make_asl, make_kitti,
                    radtan_pair)

ASL_CFG = SimConfig(seed=3, day=1, seconds=1.5, width=64, height=64, workers=1)
REALDATA = Path(__file__).resolve().parents[3] / "shared" / "realdata"
ARIA_GEN2 = REALDATA / "aria" / "data" / "gen2" / "aria_gen2_unit_test_sequence_with_bluetooth.vrs"
ARIA_GEN1 = REALDATA / "aria" / "data" / "gen1" / "aria_everyday_activities_test_data" / "recording.vrs"


@dataclass
class Imported:
    """An import's outputs."""

    report: ImportReport
    recording: Path
    reference: Path | None


@pytest.fixture(scope="session")
def asl_radtan(tmp_path_factory: pytest.TempPathFactory) -> AslDataset:
    """EuRoC-like: two 240×160 pinhole-radtan cameras, 1.5 s at 20 fps, IMU at 200 Hz."""
    return make_asl(tmp_path_factory.mktemp("asl_radtan"), radtan_pair(), cfg=ASL_CFG)


@pytest.fixture(scope="session")
def asl_radtan_import(asl_radtan: AslDataset, tmp_path_factory: pytest.TempPathFactory) -> Imported:
    out = tmp_path_factory.mktemp("asl_radtan_import")
    rep = import_asl(asl_radtan.root, out / "rec.mcap", out / "reference")
    return Imported(rep, out / "rec.mcap", out / "reference")


@pytest.fixture(scope="session")
def asl_equidistant(tmp_path_factory: pytest.TempPathFactory) -> AslDataset:
    """TUM-VI-like: two 160×160 equidistant fisheyes, 16-bit PNGs, cam1 11 cm to the left."""
    cfg = SimConfig(seed=4, day=2, seconds=0.5, width=64, height=64, workers=1)
    return make_asl(tmp_path_factory.mktemp("asl_equi"), equidistant_pair(), cfg=cfg,
                    cam1_offset=(-0.11, 0.0, 0.0), bit16=True)


@pytest.fixture(scope="session")
def kitti_small(tmp_path_factory: pytest.TempPathFactory) -> KittiDataset:
    """A 12-frame KITTI sequence (a 10 m circle in 12 steps) of the simulated room."""
    return make_kitti(tmp_path_factory.mktemp("kitti_small"), n=12, width=256, height=80, fx=120.0)


@pytest.fixture(scope="session")
def kitti_small_import(kitti_small: KittiDataset,
                       tmp_path_factory: pytest.TempPathFactory) -> Imported:
    out = tmp_path_factory.mktemp("kitti_import")
    rep = import_kitti(kitti_small.root, out / "rec.mcap", out / "reference")
    return Imported(rep, out / "rec.mcap", out / "reference")


def aria_available() -> bool:
    try:
        import projectaria_tools.core.data_provider  # noqa: F401
    except ImportError:
        return False
    return ARIA_GEN2.is_file()


# ----------------------------------------------------------------------------- image checks
def ecc_displacement(imported: np.ndarray, direct: np.ndarray, valid: np.ndarray,
                     motion: int = cv2.MOTION_AFFINE) -> float:
    """Largest displacement (px) of the affine warp that best aligns two images, at the
    corners of the box of pixels both cover.

    OpenCV's ECC fit (affine, Gaussian-smoothed) over those pixels; 0 for a perfectly
    registered pair. On 240×160 renders a 0.3 px shift or a 0.5 % scale error reads ≥ 0.4 px.
    ``motion=cv2.MOTION_TRANSLATION`` fits a shift only (for images too flat for an affine fit).
    """
    a = imported.astype(np.float32)
    b = direct.astype(np.float32)
    mask = cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8))
    warp = np.eye(2, 3, dtype=np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-8)
    _, warp = cv2.findTransformECC(b, a, warp, motion, crit, mask, 5)
    v, u = np.nonzero(mask)
    corners = np.array([[u.min(), v.min(), 1], [u.max(), v.min(), 1], [u.min(), v.max(), 1],
                        [u.max(), v.max(), 1.0]])
    return float(np.abs(corners @ warp.T.astype(np.float64) - corners[:, :2]).max())


def rigid_close(a: Rigid3, b: Rigid3, tol: float = 1e-9) -> bool:
    return bool(np.abs(a.R - b.R).max() < tol and np.abs(a.t - b.t).max() < tol)
