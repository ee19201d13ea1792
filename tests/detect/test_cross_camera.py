"""A hand seen in one camera seeds a box in another (megovista_core.detect.cross_camera)."""

from __future__ import annotations

import numpy as np

from megovista_core.detect.cross_camera import carry_box
from megovista_core.sim.rig_model import make_device


def _hand_points(centre: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(3)
    return centre + rng.uniform(-0.04, 0.04, (21, 3))


def test_a_hand_in_mid_lands_inside_the_box_carried_into_a_side_camera() -> None:
    calib = make_device(0, 400, 400).calibration
    mid, left = calib.mid.model, calib["left"].model
    left_from_mid = calib.cam_from_cam("left", "mid").matrix()
    X_mid = _hand_points(np.array([-0.12, 0.25, 0.35]))          # lower left of MID, 0.45 m away
    uv_mid, ok = mid.project(X_mid)
    assert ok.all() and mid.in_image(uv_mid).all()
    X_left = X_mid @ left_from_mid[:3, :3].T + left_from_mid[:3, 3]
    truth, ok_l = left.project(X_left)
    assert ok_l.all() and left.in_image(truth).all()
    boxes = carry_box(uv_mid, np.ones(21, bool), mid, left, left_from_mid, ranges_m=(0.45,))
    assert len(boxes) == 1
    u0, v0, u1, v1 = boxes[0]
    # the box is the hand's at one range for all 21 points: within a few pixels of the truth
    pad = 0.15 * max(u1 - u0, v1 - v0)
    assert (truth[:, 0] >= u0 - pad).all() and (truth[:, 0] <= u1 + pad).all()
    assert (truth[:, 1] >= v0 - pad).all() and (truth[:, 1] <= v1 + pad).all()
    # a range far from the hand's puts the box elsewhere; ranges bracketing it cover it
    far = carry_box(uv_mid, np.ones(21, bool), mid, left, left_from_mid, ranges_m=(3.0,))
    assert far and np.linalg.norm(0.5 * (far[0][:2] + far[0][2:]) - truth.mean(0)) > 5


def test_no_box_when_the_hand_leaves_the_other_camera() -> None:
    calib = make_device(0, 400, 400).calibration
    mid, right = calib.mid.model, calib["right"].model
    right_from_mid = calib.cam_from_cam("right", "mid").matrix()
    X_mid = _hand_points(np.array([-0.45, 0.05, -0.01]))         # at MID's far left rim: behind RIGHT's view
    uv_mid, ok = mid.project(X_mid)
    assert ok.mean() > 0.5
    X_right = X_mid @ right_from_mid[:3, :3].T + right_from_mid[:3, 3]
    uv_r, ok_r = right.project(X_right)
    assert (ok_r & right.in_image(uv_r)).mean() < 0.6
    assert carry_box(uv_mid, ok, mid, right, right_from_mid) == []
