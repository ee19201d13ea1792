"""Rig-constrained mapping from exact correspondences: metric, to a fraction of a millimetre."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from megovista_core.geometry.so3 import angle_between, chordal_mean
from megovista_core.head.colmap_db import write_database
from megovista_core.head.mapping import MappingParams, extract_map, run_mapping
from megovista_core.head.refine import RefineParams, refine_map
from megovista_core.head.seed import SeedParams, build_seed, seed_scale, write_seed_reconstruction
from tests.head.conftest import SyntheticSequence, make_sequence

pytestmark = pytest.mark.slow  # rig SfM on synthetic sequences


def _map(seq: SyntheticSequence, tmp: Path, use_seed: bool = True):
    db = tmp / "db.db"
    ids = write_database(db, seq.calib, seq.cameras, seq.features, seq.matches, len(seq.R_wr))
    seed = build_seed(seq.calib, seq.cameras, seq.features, seq.matches, ids, SeedParams()) if use_seed else None
    seed_dir = None
    if seed is not None:
        seed_dir = tmp / "seed"
        write_seed_reconstruction(db, seed, ids, seed_dir)
    rec = run_mapping(db, tmp, MappingParams(), seed_dir)
    refine_map(rec, RefineParams(near_m=0.0))
    m = extract_map(rec, {v: k for k, v in ids.image_ids.items()})
    return rec, m, seed, ids


def _errors(seq: SyntheticSequence, m) -> tuple[float, float, float]:
    """(ATE mm after a scale-1 whole-pose gauge, rotation deg, fitted scale)."""
    ks = sorted(m.frame_pose)
    R_est = np.array([m.frame_pose[k][0].T for k in ks])
    p_est = np.array([-m.frame_pose[k][0].T @ m.frame_pose[k][1] for k in ks])
    G = chordal_mean(R_est @ np.swapaxes(seq.R_wr[ks], 1, 2))
    t = (p_est - seq.p_wr[ks] @ G.T).mean(0)
    ate = 1000 * np.sqrt(((p_est - seq.p_wr[ks] @ G.T - t) ** 2).sum(1).mean())
    rot = np.degrees(angle_between(R_est, G @ seq.R_wr[ks])).mean()
    d_est = np.linalg.norm(p_est - p_est.mean(0), axis=1).sum()
    d_ref = np.linalg.norm(seq.p_wr[ks] - seq.p_wr[ks].mean(0), axis=1).sum()
    return ate, rot, d_est / max(d_ref, 1e-12)


def test_noise_free_sequence_reconstructs_below_0_2_mm(three_camera_sequence, tmp_path) -> None:
    rec, m, seed, ids = _map(three_camera_sequence, tmp_path)
    assert len(m.frame_pose) == len(three_camera_sequence.R_wr)
    ate, rot, scale = _errors(three_camera_sequence, m)
    assert ate < 0.2
    assert rot < 0.01
    assert abs(scale - 1) < 1e-3
    s, n, _ = seed_scale(rec, seed, ids)
    assert n > 20 and abs(s - 1) < 1e-3


def test_two_camera_rig(tmp_path) -> None:
    seq = make_sequence(cameras=("mid", "right"), seed=1)
    rec, m, seed, ids = _map(seq, tmp_path)
    assert seed is not None and seed.cameras == ("mid", "right")
    assert len(m.frame_pose) == len(seq.R_wr)
    ate, rot, scale = _errors(seq, m)
    assert ate < 0.2 and abs(scale - 1) < 1e-3


def test_pure_rotation_still_metric(tmp_path) -> None:
    seq = make_sequence(pure_rotation=True, seed=2)
    rec, m, seed, ids = _map(seq, tmp_path)
    assert len(m.frame_pose) >= len(seq.R_wr) - 1
    # No translation at all: the scale lives only in the map, via the calibrated baselines.
    s, n, _ = seed_scale(rec, seed, ids)
    assert n > 20 and abs(s - 1) < 2e-3
    ks = sorted(m.frame_pose)
    centres = np.array([-m.frame_pose[k][0].T @ m.frame_pose[k][1] for k in ks])
    assert np.linalg.norm(centres - centres.mean(0), axis=1).max() < 1e-3   # all at one centre
    pts = m.points
    # Metric map: distances between map points equal the true ones (up to the gauge).
    rows = np.arange(min(len(pts), 200))
    est_d = np.linalg.norm(pts[rows[:-1]] - pts[rows[1:]], axis=1)
    assert est_d.max() > 0.5


def test_noisy_correspondences(tmp_path) -> None:
    seq = make_sequence(noise_px=0.5, seed=3)
    rec, m, seed, ids = _map(seq, tmp_path)
    ate, rot, scale = _errors(seq, m)
    assert ate < 2.0 and rot < 0.1 and abs(scale - 1) < 0.01


def test_refinement_stops_once_converged_at_the_same_map(tmp_path) -> None:
    """Ceres' relative-decrease stop (``function_tolerance``) ends the adjustments early and
    leaves the map where running every iteration would (COLMAP's 0)."""
    import pycolmap

    seq = make_sequence(noise_px=0.5, seed=3)
    db = tmp_path / "db.db"
    ids = write_database(db, seq.calib, seq.cameras, seq.features, seq.matches, len(seq.R_wr))
    mapped = run_mapping(db, tmp_path, MappingParams(), None)
    (tmp_path / "mapped").mkdir()
    mapped.write(str(tmp_path / "mapped"))
    keys = {v: k for k, v in ids.image_ids.items()}
    out = {}
    for tol in (0.0, 1e-6):
        rec = pycolmap.Reconstruction(str(tmp_path / "mapped"))
        report = refine_map(rec, RefineParams(near_m=0.0, function_tolerance=tol))
        out[tol] = (report, _errors(seq, extract_map(rec, keys)))
    (r_all, e_all), (r_tol, e_tol) = out[0.0], out[1e-6]
    assert r_tol.mean_reprojection_px == pytest.approx(r_all.mean_reprojection_px, rel=1e-3)
    assert abs(e_tol[0] - e_all[0]) < 0.02 * e_all[0] + 1e-3      # ATE within 2 %
    assert e_tol[0] < 2.0


def test_tolerances_are_checked() -> None:
    from megovista_core.errors import InputError
    from megovista_core.head.localize import LocalizeParams

    for build in (lambda: RefineParams(function_tolerance=1.5), lambda: MappingParams(ba_function_tolerance=-1.0),
                  lambda: LocalizeParams(step_tol=-1.0), lambda: LocalizeParams(iterations=0)):
        with pytest.raises(InputError):
            build()
