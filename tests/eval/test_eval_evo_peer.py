"""Peer check: our evo-compatible APE/RPE against evo 1.38.1 on real public trajectories.

Two checks per case: the numbers evo 1.38.1's CLI printed (``realdata/traj/
EVO_REFERENCE_NUMBERS.txt``, hard-coded below as results — 6 printed decimals, so 1e-5), and
evo's own Python API run here on the same files (1e-9).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from megovista_core.eval import evo_compat as ec
from megovista_core.eval import readers as rd

# ../shared/realdata/traj beside the repository (absent in a user's fresh clone).
TRAJ = Path(__file__).resolve().parents[3] / "shared" / "realdata" / "traj"

pytestmark = [pytest.mark.realdata,
              pytest.mark.skipif(not TRAJ.is_dir(),
                                 reason="shared/realdata/traj is absent (a fresh clone has no "
                                        "shared/): the evo peer check needs its trajectories")]

FR2 = ("tum", "test/data/fr2_desk_groundtruth.txt", "test/data/fr2_desk_ORB.txt")
FR1 = ("tum", "test/data/freiburg1_xyz-groundtruth.txt", "test/data/freiburg1_xyz-rgbdslam.txt")
V102 = ("euroc", "test/data/V102_groundtruth.csv", "test/data/V102.txt")
KITTI = ("kitti", "test/data/KITTI_00_gt.txt", "test/data/KITTI_00_ORB.txt")
RPG_DIR = "results/euroc_vislam_mono/laptop/vislam_ba/laptop_vislam_ba_V1_02/"
RPG = ("tum", RPG_DIR + "stamped_groundtruth.txt", RPG_DIR + "stamped_ba_estimate0.txt")
ARIA = ("tum", "derived_tum/aria_mps_sample_closed_loop.tum",
        "derived_tum/aria_mps_sample_open_loop.tum")
HOT3D = ("tum", "derived_tum/hot3d_P0003_headset_mocap_gt.tum",
         "derived_tum/hot3d_P0003_mps_closed_loop.tum")


def S(**kw: float) -> dict[str, float]:
    return kw


# (id, files, metric, options, matched (None: not printed), scale (None: not printed), stats)
# Numbers exactly as printed by evo 1.38.1 (EVO_REFERENCE_NUMBERS.txt).
CASES: list[tuple[str, tuple[str, str, str], str, dict[str, Any], int | None, float | None,
                  dict[str, float]]] = [
    ("fr2_ape_a", FR2, "ape", {}, 2174, 1.0,
     S(max=0.024300, mean=0.007492, median=0.007415, min=0.000350, rmse=0.008119, std=0.003129)),
    ("fr2_ape_as", FR2, "ape", {"correct_scale": True}, 2174, 0.9969698308032566,
     S(max=0.021477, mean=0.005586, median=0.005305, min=0.000190, rmse=0.006123, std=0.002507)),
    ("fr2_rpe_1m", FR2, "rpe", {"delta": 1, "delta_unit": "m"}, 2174, None,
     S(max=0.021934, mean=0.010632, median=0.009944, min=0.003107, rmse=0.011672, std=0.004815)),
    ("fr2_rpe_1m_deg", FR2, "rpe", {"delta": 1, "delta_unit": "m", "relation": "angle_deg"},
     2174, None,
     S(max=1.470902, mean=0.602167, median=0.512361, min=0.242843, rmse=0.687341, std=0.331411)),
    ("fr1_ape_a", FR1, "ape", {}, 785, 1.0,
     S(max=0.034760, mean=0.012024, median=0.011183, min=0.000955, rmse=0.013470, std=0.006071)),
    ("fr1_ape_as", FR1, "ape", {"correct_scale": True}, 785, 1.0080013899313378,
     S(max=0.034846, mean=0.011987, median=0.011134, min=0.000733, rmse=0.013389, std=0.005966)),
    ("v102_ape_a", V102, "ape", {}, 798, 1.0,
     S(max=0.255817, mean=0.081522, median=0.077912, min=0.002620, rmse=0.091727, std=0.042049)),
    ("v102_ape_as", V102, "ape", {"correct_scale": True}, 798, 0.9796982521745786,
     S(max=0.226652, mean=0.074841, median=0.071945, min=0.007000, rmse=0.083841, std=0.037791)),
    ("v102_rpe_10f", V102, "rpe", {"delta": 10, "delta_unit": "f"}, 798, None,
     S(max=0.218051, mean=0.044990, median=0.037123, min=0.003613, rmse=0.057522, std=0.035842)),
    ("kitti_ape_a", KITTI, "ape", {}, None, 1.0,
     S(max=3.587949, mean=1.156997, median=1.065625, min=0.069313, rmse=1.303450, std=0.600282)),
    ("kitti_ape_as", KITTI, "ape", {"correct_scale": True}, None, 1.0046980764526638,
     S(max=2.693500, mean=0.872693, median=0.844691, min=0.179515, rmse=0.937709, std=0.343083)),
    ("kitti_rpe_10m", KITTI, "rpe", {"delta": 10, "delta_unit": "m"}, None, None,
     S(max=1.331392, mean=0.172301, median=0.138488, min=0.025323, rmse=0.236763, std=0.162386)),
    ("rpg_ape_as", RPG, "ape", {"correct_scale": True}, 264, 1.0097775247228369,
     S(max=0.031478, mean=0.012060, median=0.011043, min=0.003017, rmse=0.013186, std=0.005331)),
    ("aria_ape_a", ARIA, "ape", {}, 11517, 1.0, S(max=0.011820, mean=0.005271, rmse=0.005653)),
    ("aria_ape_as", ARIA, "ape", {"correct_scale": True}, 11517, 1.0000249386895808,
     S(max=0.011881, mean=0.005268, rmse=0.005653)),
    ("aria_rpe_1000f", ARIA, "rpe", {"delta": 1000, "delta_unit": "f"}, 11517, None,
     S(max=0.011907, mean=0.006285, rmse=0.006866)),
    ("hot3d_ape_a", HOT3D, "ape", {"offset_est": -56833.060962140, "max_diff": 0.001}, 68, 1.0,
     S(max=0.0, mean=0.0, rmse=0.0)),
]


def _need(files: tuple[str, str, str]) -> None:
    for f in files[1:]:
        if not (TRAJ / f).is_file():
            pytest.skip(f"{f} is not in shared/realdata/traj (listed in its MANIFEST but not "
                        "retrieved)")


def _ours(files: tuple[str, str, str], metric: str, opts: dict[str, Any]) -> ec.EvoResult:
    fmt, ref, est = files
    if fmt == "tum":
        R, E = rd.read_tum_seconds(TRAJ / ref), rd.read_tum_seconds(TRAJ / est)
    elif fmt == "euroc":
        R, E = rd.read_euroc_csv(TRAJ / ref), rd.read_tum_seconds(TRAJ / est)
    else:
        R, E = rd.read_kitti_poses(TRAJ / ref), rd.read_kitti_poses(TRAJ / est)
    return ec.ape(R, E, **opts) if metric == "ape" else ec.rpe(R, E, **opts)


def _evo(files: tuple[str, str, str], metric: str, opts: dict[str, Any]
         ) -> tuple[dict[str, float], int, float]:
    """What ``evo_ape``/``evo_rpe`` do with these options, through evo's Python API."""
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape
    from evo.main_rpe import rpe
    from evo.tools import file_interface as fi

    fmt, ref, est = files
    if fmt == "tum":
        R, E = fi.read_tum_trajectory_file(str(TRAJ / ref)), fi.read_tum_trajectory_file(str(TRAJ / est))
    elif fmt == "euroc":
        R, E = fi.read_euroc_csv_trajectory(str(TRAJ / ref)), fi.read_tum_trajectory_file(str(TRAJ / est))
    else:
        R, E = fi.read_kitti_poses_file(str(TRAJ / ref)), fi.read_kitti_poses_file(str(TRAJ / est))
    if isinstance(R, PoseTrajectory3D):
        R, E = sync.associate_trajectories(R, E, max_diff=opts.get("max_diff", 0.01),
                                           offset_2=opts.get("offset_est", 0.0))
    n_matched = R.num_poses  # evo's rpe() reduces the trajectories to the pair ids afterwards
    rel = {"trans_part": metrics.PoseRelation.translation_part,
           "angle_deg": metrics.PoseRelation.rotation_angle_deg}[opts.get("relation", "trans_part")]
    if metric == "ape":
        res = ape(R, E, rel, align=True, correct_scale=opts.get("correct_scale", False))
        sim = res.np_arrays["alignment_transformation_sim3"]
        scale = float(np.cbrt(np.linalg.det(sim[:3, :3])))
    else:
        unit = {"f": metrics.Unit.frames, "m": metrics.Unit.meters}[opts["delta_unit"]]
        res = rpe(R, E, rel, delta=opts["delta"], delta_unit=unit, all_pairs=False,
                  pairs_from_reference=False)
        scale = 1.0
    return res.stats, n_matched, scale


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_evo_printed_numbers(case: tuple) -> None:
    _, files, metric, opts, matched, scale, stats = case
    _need(files)
    r = _ours(files, metric, opts)
    for key, value in stats.items():
        assert r.stats[key] == pytest.approx(value, abs=1e-5), key
    if matched is not None:
        assert r.num_matched == matched
    if scale is not None:
        assert r.scale == pytest.approx(scale, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_matches_evo_api(case: tuple) -> None:
    _, files, metric, opts, _, _, _ = case
    _need(files)
    r = _ours(files, metric, opts)
    stats, n, scale = _evo(files, metric, opts)
    assert r.num_matched == n
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert r.stats[key] == pytest.approx(stats[key], rel=1e-9, abs=1e-9), key
    if metric == "ape":
        assert r.scale == pytest.approx(scale, rel=1e-9)


def test_rpe_pairs_from_reference_is_an_option() -> None:
    """evo's CLI takes RPE pairs on the estimate; ``--pairs_from_reference`` on the reference."""
    _need(KITTI)
    from evo.core import metrics
    from evo.main_rpe import rpe
    from evo.tools import file_interface as fi

    R = fi.read_kitti_poses_file(str(TRAJ / KITTI[1]))
    E = fi.read_kitti_poses_file(str(TRAJ / KITTI[2]))
    theirs = rpe(R, E, metrics.PoseRelation.translation_part, delta=10,
                 delta_unit=metrics.Unit.meters, pairs_from_reference=True)
    ours = ec.rpe(rd.read_kitti_poses(TRAJ / KITTI[1]), rd.read_kitti_poses(TRAJ / KITTI[2]),
                  delta=10, delta_unit="m", pairs_from_reference=True)
    assert ours.stats["rmse"] == pytest.approx(theirs.stats["rmse"], rel=1e-9)
    assert ours.stats["rmse"] != pytest.approx(0.236763, abs=1e-4)
