"""Region-of-interest depth: accuracy on planes and rendered hands, degenerate input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.depth import DepthParams, DepthRig, RoiParams, RoiRequest, dense_depth, roi_depth
from megovista_core.depth.config import DenseParams
from megovista_core.errors import InputError
from megovista_core.sim.bodies import hand_group_id
from megovista_core.sim.episode import Episode, SimConfig


def _box(cu: float, cv: float, half: float) -> tuple[float, float, float, float]:
    return (cu - half, cv - half, cu + half, cv + half)


def test_roi_on_a_plane_matches_truth_and_dense(rig256: RigCalibration, plane_scene) -> None:
    images, truth, _ = plane_scene
    rig = DepthRig(rig256, replace(DepthParams(), dense=DenseParams(focal_scale=1.0)))
    m = rig256.mid.model
    pts = [(m.cx, m.cy + 10), (m.cx - 30, m.cy), (m.cx + 30, m.cy + 25)]
    reqs = [RoiRequest(_box(u, v, 18), (u + 1.3, v - 0.7), key=k) for k, (u, v) in enumerate(pts)]
    out = roi_depth(images, reqs, rig)
    dense = dense_depth(images, rig)
    assert [o.request.key for o in out] == [0, 1, 2]
    for o in out:
        assert o.status == "ok" and o.valid_fraction > 0.8
        u0, v0 = o.origin
        h, w = o.range.shape
        t = truth[v0:v0 + h, u0:u0 + w]
        ok = np.isfinite(o.range)
        assert np.median(np.abs(o.range[ok] - t[ok]) / t[ok]) < 0.006
        # The same MID pixels through dense mode agree.
        dd = dense.range[v0:v0 + h, u0:u0 + w]
        both = ok & np.isfinite(dd)
        assert np.median(np.abs(o.range[both] - dd[both]) / dd[both]) < 0.006
        # The point: the exact range along the ray of the (subpixel) point. Its disc is
        # ~3 px here (a 36 px box), over a map with ~0.4 % per-pixel noise at 256 px.
        ray, _ = m.unproject(np.array(o.request.point))
        plane = plane_scene[2]
        exact = plane.dist / float(ray @ plane.normal)
        assert o.point.range_m == pytest.approx(exact, rel=0.01)
        assert o.point.confidence > 0.3


def test_degenerate_requests_are_flagged_not_raised(rig256: RigCalibration, plane_scene) -> None:
    images, _, _ = plane_scene
    rig = DepthRig(rig256)
    m = rig256.mid.model
    reqs = [RoiRequest((-80, -80, -40, -40), (-60, -60), "outside image"),
            RoiRequest((1, 1, 12, 12), (6, 6), "corner"),  # beyond the lens circle and the views
            RoiRequest((np.nan, 10, 20, 30), None, "nan box"),
            RoiRequest(_box(m.cx, m.cy, 15), None, "no point")]
    out = roi_depth(images, reqs, rig)
    assert [o.status for o in out] == ["outside_image", "outside_common_view", "outside_image", "ok"]
    for o in out[:3]:
        assert np.isnan(o.point.range_m) and o.point.confidence == 0 and o.valid_fraction == 0
    assert np.isnan(out[3].point.range_m)  # no point asked for
    for level, status in ((0, "black"), (255, "saturated")):
        bad = {k: np.full_like(v, level) for k, v in images.items()}
        o = roi_depth(bad, [RoiRequest(_box(m.cx, m.cy, 15), (m.cx, m.cy))], rig)[0]
        assert o.status == status and np.isnan(o.point.range_m) and o.point.confidence == 0
    # Both side cameras black: the box is flagged by the partners' defect.
    dark_sides = dict(images, left=np.zeros_like(images["left"]), right=np.zeros_like(images["right"]))
    o = roi_depth(dark_sides, [RoiRequest(_box(m.cx, m.cy, 15), (m.cx, m.cy))], rig)[0]
    assert o.status == "black" and np.isnan(o.point.range_m)


def test_one_pair_rigs_and_a_mid_only_rig(rig256: RigCalibration, plane_scene) -> None:
    images, truth, _ = plane_scene
    m = rig256.mid.model
    for side in ("left", "right"):
        two = RigCalibration({"mid": rig256.mid, side: rig256[side]}, None, 0)
        o = roi_depth({"mid": images["mid"], side: images[side]},
                      [RoiRequest(_box(m.cx, m.cy + 5, 15), (m.cx, m.cy + 5))], DepthRig(two))[0]
        assert o.status == "ok" and o.pairs == (side,)
        iu, iv = int(round(m.cx)), int(round(m.cy + 5))
        assert o.point.range_m == pytest.approx(truth[iv, iu], rel=0.01)
    with pytest.raises(InputError) as e:
        DepthRig(RigCalibration({"mid": rig256.mid}, None, 0))
    assert e.value.field == "cameras"


def test_best_pair_mode_uses_one_pair(rig256: RigCalibration, plane_scene) -> None:
    images, _, _ = plane_scene
    m = rig256.mid.model
    rig = DepthRig(rig256, replace(DepthParams(), roi=RoiParams(pairs="best")))
    o = roi_depth(images, [RoiRequest(_box(m.cx - 25, m.cy, 15), (m.cx - 25, m.cy))], rig)[0]
    assert o.status == "ok" and len(o.pairs) == 1


def test_point_window_matches_only_around_the_point_and_agrees_with_the_box(rig256: RigCalibration,
                                                                          plane_scene) -> None:
    images, _, plane = plane_scene
    m = rig256.mid.model
    u, v = m.cx - 10, m.cy + 12
    req = RoiRequest(_box(u, v, 40), (u + 25, v + 20))
    box = roi_depth(images, [req], DepthRig(rig256, replace(DepthParams(), roi=RoiParams(window="box"))))[0]
    point = roi_depth(images, [req], DepthRig(rig256))[0]
    assert box.status == point.status == "ok"
    # The point's square: 24 px each side (its disc is ~7 px here, 3 radii < 24), against
    # the box's 80 px and margins.
    assert all(abs(n - 49) <= 1 for n in point.range.shape)
    assert all(n >= 88 for n in box.range.shape)
    pu, pv = point.origin
    assert abs(pu - (req.point[0] - 24)) <= 1 and abs(pv - (req.point[1] - 24)) <= 1
    ray, _ = m.unproject(np.array(req.point))
    exact = plane.dist / float(ray @ plane.normal)
    assert point.point.range_m == pytest.approx(exact, rel=0.01)
    assert point.point.range_m == pytest.approx(box.point.range_m, rel=0.005)
    # Without a point the box is matched whatever the window setting.
    nopoint = roi_depth(images, [RoiRequest(req.bbox)], DepthRig(rig256))[0]
    assert nopoint.range.shape == box.range.shape
    with pytest.raises(InputError, match="window"):
        RoiParams(window="hand")


# ------------------------------------------------------------ rendered hands (simulator)
@pytest.fixture(scope="module")
def rendered_frames() -> tuple[Episode, list[tuple[int, dict, dict]]]:
    """Two frames of a 320×320 simulated episode: images, renders and hand states."""
    ep = Episode(SimConfig(seed=11, day=4, seconds=1.0, fps=10.0, width=320, height=320))
    renderer = ep.renderer()
    frames = []
    for idx in (2, 7):
        outs, states = ep.render(renderer, idx)
        frames.append((idx, outs, states))
    return ep, frames


def test_roi_on_rendered_hands_meets_accuracy(rendered_frames) -> None:
    ep, frames = rendered_frames
    calib = ep.device.calibration
    m = calib.mid.model
    rig = DepthRig(calib)
    errs, wrist, n_hand, n_valid = [], [], 0, 0
    for idx, outs, states in frames:
        cam_from_world = ep.world_from_cam(float(ep.frame_times[idx]), "mid").inverse()
        reqs = []
        for side, h in states["wearer"].items():
            uv, ok = m.project(cam_from_world.apply(h.joints[0]))
            ok &= m.in_image(uv)
            if ok.sum() < 10:
                continue
            lo, hi = uv[ok].min(0), uv[ok].max(0)
            pad = np.maximum(0.1 * (hi - lo), 4)
            reqs.append(RoiRequest((*(lo - pad), *(hi + pad)), tuple(uv[0]), hand_group_id("wearer", side)))
        images = {k: o.image for k, o in outs.items()}
        mid = outs["mid"]
        for res in roi_depth(images, reqs, rig):
            gid = res.request.key
            b = [int(round(x)) for x in res.request.bbox]
            hand = np.zeros(mid.ids.shape, bool)
            hand[max(b[1], 0):b[3] + 1, max(b[0], 0):b[2] + 1] = True
            hand &= mid.ids == gid
            u0, v0 = res.origin
            h, w = res.range.shape
            sub = hand[v0:v0 + h, u0:u0 + w]
            est = res.range[sub]
            tru = mid.range[v0:v0 + h, u0:u0 + w][sub]
            ok = np.isfinite(est)
            n_hand += int(hand.sum())
            n_valid += int(ok.sum())
            errs.append(np.abs(est[ok] - tru[ok]) / tru[ok])
            iu, iv = (int(round(c)) for c in res.request.point)
            if mid.ids[iv, iu] == gid:
                wrist.append(res.point.range_m - float(mid.range[iv, iu]))
    e = np.concatenate(errs)
    assert len(wrist) >= 3
    # 320 px images (f ≈ 94 px/rad): a hand is ~40 px wide with ~17 px of disparity at
    # 0.35 m, its fingers 3–4 px. The benchmark's targets are for 800 px; these bounds only
    # say that the geometry is right (a wrong rotation or baseline gives errors of 10 % and
    # more) and that a good part of the hand is measured.
    assert np.median(e) < 0.03
    assert n_valid / n_hand > 0.2
    w = np.asarray(wrist)
    assert np.isfinite(w).sum() >= 3 and np.nanmax(np.abs(w)) < 0.015


def test_onnx_plugin_runs_through_roi_and_dense(rig256: RigCalibration, plane_scene, bm_onnx) -> None:
    """The ONNX backend behind the same calls (a small block-matching export, 12 disparities)."""
    images, truth, _ = plane_scene
    rig = DepthRig(rig256, replace(DepthParams(), dense=DenseParams(focal_scale=1.0)), onnx_path=bm_onnx)
    assert rig.matcher.name == "onnx"
    m = rig256.mid.model
    o = roi_depth(images, [RoiRequest(_box(m.cx, m.cy + 10, 18), (m.cx, m.cy + 10))], rig)[0]
    assert o.status == "ok"
    u0, v0 = o.origin
    h, w = o.range.shape
    t = truth[v0:v0 + h, u0:u0 + w]
    ok = np.isfinite(o.range)
    assert ok.mean() > 0.5
    # Integer-step cost volume with a soft argmin: coarser than SGBM, but metric.
    assert np.median(np.abs(o.range[ok] - t[ok]) / t[ok]) < 0.03
    dd = dense_depth(images, rig)
    both = np.isfinite(dd.range) & np.isfinite(truth)
    assert both.sum() > 2000
    assert np.median(np.abs(dd.range[both] - truth[both]) / truth[both]) < 0.03
