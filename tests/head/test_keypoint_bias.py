"""Issue 18's cause: OpenCV SIFT's default first-octave upscaling puts every keypoint 0.25 px
right and down of its blob. A constant image offset is a principal-point error in every
camera, and on the toed-out fisheye rig it shortened two-view stereo depths by about 1 % and
the head's map by 0.1–0.3 % (fitted scales below 1, and above 1 through a hand-eye from a
calibration capture shrunk more). The head's extractor must localise without that offset."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from megovista_core.geometry.triangulation import triangulate
from megovista_core.head import matching as mt
from megovista_core.head.features import FeatureParams, SiftExtractor, field_mask
from megovista_core.sim.episode import Episode, SimConfig


def _blob(cx: float, cy: float, sigma: float = 3.0, size: int = 200) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size]
    return (60 + 150 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))).astype(np.uint8)


def test_sift_keypoints_sit_on_the_blob_not_a_quarter_pixel_off() -> None:
    ex = SiftExtractor(FeatureParams(max_angle_deg=179.0))
    err = []
    for cx, cy in ((70.3, 90.7), (100.0, 100.0), (120.6, 60.2)):
        f = ex._sift.detect(_blob(cx, cy), None)
        k = min(f, key=lambda k: (k.pt[0] - cx) ** 2 + (k.pt[1] - cy) ** 2)
        err.append((k.pt[0] - cx, k.pt[1] - cy))
    assert np.abs(np.mean(err, axis=0)).max() < 0.03, err
    # the default OpenCV extractor is a quarter pixel off (what the head used to do)
    default = cv2.SIFT_create()
    k = min(default.detect(_blob(100.0, 100.0), None), key=lambda k: (k.pt[0] - 100) ** 2 + (k.pt[1] - 100) ** 2)
    assert k.pt[0] - 100.0 == pytest.approx(0.25, abs=0.03)


def stereo_depth_ratio(ep: Episode, frames: list[int], extractor: SiftExtractor) -> tuple[float, int]:
    """Median of triangulated / rendered range over same-timestamp matches of every camera
    pair, triangulated with the exact calibration (static scene, smooth range only)."""
    cal = ep.device.calibration
    ren = ep.renderer()
    mp = mt.MatchingParams()
    ratios = []
    for idx in frames:
        out, _ = ep.render(ren, idx)
        feats = {}
        for c in cal.names:
            jpg = cv2.imencode(".jpg", out[c].image, [cv2.IMWRITE_JPEG_QUALITY, 92])[1]
            gray = cv2.cvtColor(cv2.imdecode(jpg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)
            feats[c] = extractor.extract(gray, field_mask(cal[c].model, 85.0), cal[c].model)
        for a, b in (("mid", "left"), ("mid", "right"), ("left", "right")):
            fa, fb = feats[a], feats[b]
            R, t = mt.relative_pose(cal, a, b)
            m = mt.verify_calibrated(fa, fb, mt.match_descriptors(fa.desc, fb.desc, mp.ratio), R, t, mp)
            Ta, Tb = cal[a].cam_from_rig, cal[b].cam_from_rig
            X, _, ok = triangulate(np.stack([fa.rays[m[:, 0]], fb.rays[m[:, 1]]], 1),
                                   np.stack([Ta.R, Tb.R]), np.stack([Ta.t, Tb.t]))
            H, W = out[a].range.shape
            u, v = np.round(fa.uv[m[:, 0]]).astype(int).T
            rng = out[a].range
            patch = np.stack([rng[np.clip(v + dv, 0, H - 1), np.clip(u + du, 0, W - 1)]
                              for dv in (-2, 0, 2) for du in (-2, 0, 2)])
            r = rng[v, u]
            keep = ok & (out[a].ids[v, u] == 0) & np.isfinite(r) & (r < 4.0) & \
                ((patch.max(0) - patch.min(0)) < 0.01 * r)
            ratios += (np.linalg.norm(X[keep] @ Ta.R.T + Ta.t, axis=1) / r[keep]).tolist()
    return float(np.exp(np.median(np.log(ratios)))), len(ratios)


def test_two_view_stereo_depth_of_the_head_features_is_unbiased() -> None:
    ep = Episode(SimConfig(seed=900, day=0, seconds=1.0, fps=10.0, width=400, height=400,
                           calibration_capture=True, workers=1))
    ratio, n = stereo_depth_ratio(ep, [0, 3, 6, 9], SiftExtractor(FeatureParams()))
    assert n > 200
    # measured: 1.0000 (n 277); with OpenCV's default upscaling 0.977 (n 291)
    assert ratio == pytest.approx(1.0, abs=0.005), ratio
