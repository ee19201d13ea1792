"""Matchers: SGBM and ONNX Runtime behind one interface, and their confidence terms."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from megovista_core.depth.confidence import ConfidenceParams, lr_consistency, texture_confidence
from megovista_core.depth.matchers import (
    OnnxMatcher,
    OnnxParams,
    SgbmMatcher,
    SgbmParams,
    StereoMatcher,
    make_matcher,
    normalise_for_network,
)
from megovista_core.errors import InputError


def shifted_pair(h: int, w: int, disparity: float, seed: int = 0, sigma: float = 1.2):
    """A textured reference and a partner in which reference column x appears at x − d."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.normal(size=(h, w + 64)).astype(np.float32), (0, 0), sigma)
    base = np.clip(128 + 60 * base / base.std(), 0, 255).astype(np.float32)
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0) + 32
    ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
    ref = cv2.remap(base, xs, ys, cv2.INTER_CUBIC)
    part = cv2.remap(base, xs + np.float32(disparity), ys, cv2.INTER_CUBIC)
    to8 = lambda a: np.repeat(np.clip(np.rint(a), 0, 255).astype(np.uint8)[..., None], 3, 2)  # noqa: E731
    return to8(ref), to8(part)


@pytest.mark.parametrize("d", [5.0, 7.4])
def test_sgbm_recovers_known_disparity(d: float) -> None:
    ref, part = shifted_pair(64, 160, d)
    m = SgbmMatcher()
    res = m.match(ref, part, 0, 32)
    core = (slice(8, -8), slice(40, -8))
    disp = res.disparity[core]
    ok = np.isfinite(disp) & (res.confidence[core] > 0.2)
    assert ok.mean() > 0.9
    assert np.median(np.abs(disp[ok] - d)) < 0.1
    assert res.confidence.min() >= 0 and res.confidence.max() <= 1
    assert np.all(res.confidence[~np.isfinite(res.disparity)] == 0)


def test_sgbm_full_left_right_pass_agrees() -> None:
    ref, part = shifted_pair(48, 128, 6.0, seed=2)
    res = SgbmMatcher(SgbmParams(left_right=True)).match(ref, part, 0, 16)
    m = SgbmMatcher(SgbmParams(left_right=True))
    assert m.margins(16) == (16, 16)
    core = (slice(8, -8), slice(24, -24))
    ok = res.confidence[core] > 0.2
    assert ok.mean() > 0.85
    assert np.median(np.abs(res.disparity[core][ok] - 6.0)) < 0.1


def test_flat_black_and_saturated_regions_have_no_confidence() -> None:
    ref, part = shifted_pair(64, 160, 5.0, seed=1)
    ref[:, 80:120] = 128
    part[:, 75:115] = 128
    res = SgbmMatcher().match(ref, part, 0, 32)
    assert np.all(res.confidence[8:-8, 90:110] < 0.05)
    for level in (0, 255):
        img = np.full((48, 96, 3), level, np.uint8)
        r = SgbmMatcher().match(img, img, 0, 16)
        assert np.all(r.confidence == 0)


def test_texture_term_tracks_gradient_energy() -> None:
    rng = np.random.default_rng(0)
    flat = np.full((32, 32), 100, np.uint8)
    noisy = np.clip(100 + rng.normal(0, 30, (32, 32)), 0, 255).astype(np.uint8)
    p = ConfidenceParams()
    assert texture_confidence(flat, p).max() == 0
    assert np.median(texture_confidence(noisy, p)) > 0.9


def test_lr_consistency_rejects_inconsistent_pixels() -> None:
    d_ref = np.full((4, 40), 5.0, np.float32)
    d_par = np.full((4, 40), 5.0, np.float32)
    d_par[:, 10:15] = 9.0  # partner columns 10..14 disagree: reference columns 15..19
    c = lr_consistency(d_ref, d_par, ConfidenceParams())
    assert np.all(c[:, 22:] > 0.99)
    assert np.all(c[:, 15:20] == 0)


# ---------------------------------------------------------------------------- ONNX
def test_onnx_matcher_recovers_disparity_on_odd_sizes(bm_onnx: Path) -> None:
    ref, part = shifted_pair(70, 150, 5.0, seed=4)  # neither side a multiple of 32
    m = make_matcher("onnx", onnx_path=bm_onnx)
    assert isinstance(m, OnnxMatcher) and isinstance(m, StereoMatcher)
    res = m.match(ref, part, 0, 12)
    assert res.disparity.shape == (70, 150)
    core = (slice(6, -6), slice(20, -6))
    ok = res.confidence[core] > 0.2
    assert ok.mean() > 0.8
    assert np.median(np.abs(res.disparity[core][ok] - 5.0)) < 0.1


def test_onnx_graph_really_needs_multiples_of_32(bm_onnx: Path) -> None:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(bm_onnx), providers=["CPUExecutionProvider"])
    x = np.zeros((1, 3, 70, 150), np.float32)
    with pytest.raises(Exception):
        sess.run(None, {"left": x, "right": x})
    y = np.zeros((1, 3, 96, 160), np.float32)
    assert sess.run(None, {"left": y, "right": y})[0].shape == (1, 1, 96, 160)


def test_normalisation_is_done_outside_the_graph() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    img[..., 0] = 10   # B
    img[..., 1] = 20   # G
    img[..., 2] = 255  # R
    p = OnnxParams(path="unused.onnx")
    x = normalise_for_network(img, p)
    assert x.shape == (1, 3, 2, 3) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0], (1.0 - 0.485) / 0.229, rtol=1e-6)        # R first
    np.testing.assert_allclose(x[0, 2], (10 / 255 - 0.406) / 0.225, rtol=1e-6)
    raw = OnnxParams(path="unused.onnx", scale=1.0, mean=(0, 0, 0), std=(1, 1, 1), channel_order="bgr")
    np.testing.assert_allclose(normalise_for_network(img, raw)[0, :, 0, 0], [10, 20, 255])


def test_onnx_bad_inputs_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError):
        make_matcher("onnx", onnx_path=tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(InputError):
        make_matcher("onnx", onnx_path=junk)
    with pytest.raises(InputError):
        make_matcher("onnx")
    with pytest.raises(InputError):
        make_matcher("bm")
