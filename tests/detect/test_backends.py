"""The ONNX plug-in backend (a test-made graph), MediaPipe smoke."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.errors import InputError


def _detector_graph(path: Path, H: int, W: int, with_keypoints: bool) -> Path:
    """A tiny ego-aware detector: two fixed boxes whose scores follow the image brightness."""
    import onnx
    from onnx import TensorProto, helper

    boxes = np.array([[10, 60, 40, 90], [70, 20, 90, 50]], np.float32)
    kp = np.zeros((2, 21, 3), np.float32)
    for i, b in enumerate(boxes):
        kp[i, :, 0] = np.linspace(b[0], b[2], 21)
        kp[i, :, 1] = np.linspace(b[1], b[3], 21)
        kp[i, :, 2] = 0.9
    consts = {"boxes_c": boxes, "wearer_c": np.array([0.9, 0.2], np.float32),
              "right_c": np.array([0.8, 0.1], np.float32), "base_c": np.array([0.2, 0.1], np.float32),
              "kp_c": kp}
    nodes = [helper.make_node("Constant", [], [k], value=helper.make_tensor(k, TensorProto.FLOAT, v.shape, v.ravel()))
             for k, v in consts.items()]
    nodes += [helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=0),
              helper.make_node("Add", ["base_c", "mean"], ["scores"]),
              helper.make_node("Identity", ["boxes_c"], ["boxes"]),
              helper.make_node("Identity", ["wearer_c"], ["wearer"]),
              helper.make_node("Identity", ["right_c"], ["right"])]
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, shape)
            for n, shape in (("boxes", [2, 4]), ("scores", [2]), ("wearer", [2]), ("right", [2]))]
    if with_keypoints:
        nodes.append(helper.make_node("Identity", ["kp_c"], ["keypoints"]))
        outs.append(helper.make_tensor_value_info("keypoints", TensorProto.FLOAT, [2, 21, 3]))
    g = helper.make_graph(nodes, "ego_detector",
                          [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, H, W])], outs)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    onnx.checker.check_model(m)
    onnx.save(m, path)
    return path


def test_onnx_backend_maps_outputs_to_fisheye_pixels(tmp_path: Path) -> None:
    from megovista_core.detect.onnx_backend import OnnxDetector

    model = KannalaBrandt(200, 200, 60.0, 60.0, 99.5, 99.5, np.zeros(4))
    path = _detector_graph(tmp_path / "det.onnx", 100, 100, True)
    det = OnnxDetector(path, model)
    bright = np.full((200, 200, 3), 255, np.uint8)
    out = det.detect(bright)
    assert len(out) == 2
    a = out[0]
    # Input pixel c maps to (c + 0.5) * 2 - 0.5 in the 200-px image.
    np.testing.assert_allclose(a.bbox, [20.5, 120.5, 80.5, 180.5])
    np.testing.assert_allclose(a.keypoints[0, :2], [20.5, 120.5])
    assert a.handedness == "right" and out[1].handedness == "left"
    assert a.wearer_prob == pytest.approx(0.9) and a.score == pytest.approx(1.0)
    # A dark image lowers the scores below the threshold: the graph really runs on the input.
    assert det.detect(np.zeros((200, 200, 3), np.uint8)) == []


def test_onnx_backend_without_keypoints_and_bad_models(tmp_path: Path) -> None:
    from megovista_core.detect.onnx_backend import OnnxDetector

    model = KannalaBrandt(200, 200, 60.0, 60.0, 99.5, 99.5, np.zeros(4))
    det = OnnxDetector(_detector_graph(tmp_path / "nokp.onnx", 100, 100, False), model)
    out = det.detect(np.full((200, 200, 3), 200, np.uint8))
    det.close()
    # No hand in a flat image: MediaPipe finds none, keypoints get confidence 0 at the box centre.
    assert len(out) == 2 and np.all(out[0].keypoints[:, 2] == 0.0)
    np.testing.assert_allclose(out[0].keypoints[0, :2], 0.5 * (out[0].bbox[:2] + out[0].bbox[2:]))
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        OnnxDetector(tmp_path / "junk.onnx", model)
    with pytest.raises(InputError, match="does not exist"):
        OnnxDetector(tmp_path / "missing.onnx", model)


def test_ownership_classifier_onnx(tmp_path: Path) -> None:
    """A learned ownership classifier replaces the hand-set score (logistic regression graph)."""
    import onnx
    from onnx import TensorProto, helper

    from megovista_core.detect.ownership import CUE_NAMES, OnnxOwnershipClassifier, OwnershipCues

    w = np.array([[-10.0], [0], [0], [0], [0], [0]], np.float32)   # nearer than 0.7 m: wearer
    b = np.array([7.0], np.float32)
    nodes = [helper.make_node("Constant", [], ["w"], value=helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.ravel())),
             helper.make_node("Constant", [], ["b"], value=helper.make_tensor("b", TensorProto.FLOAT, b.shape, b)),
             helper.make_node("MatMul", ["x", "w"], ["z"]), helper.make_node("Add", ["z", "b"], ["zb"]),
             helper.make_node("Sigmoid", ["zb"], ["p"])]
    g = helper.make_graph(nodes, "own", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, len(CUE_NAMES)])],
                          [helper.make_tensor_value_info("p", TensorProto.FLOAT, [None, 1])])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), tmp_path / "own.onnx")
    clf = OnnxOwnershipClassifier(tmp_path / "own.onnx")
    z = np.zeros(2)
    cues = OwnershipCues(np.array([0.4, 1.0]), np.zeros(2, bool), z, z, z, z, z)
    lo = clf.log_odds(cues)
    np.testing.assert_allclose(lo, [7 - 4.0, 7 - 10.0], atol=1e-4)


def test_mediapipe_backend_runs_on_a_fisheye_frame(mid_camera: KannalaBrandt) -> None:
    from megovista_core.detect.mediapipe_backend import MediaPipeDetector, MediaPipeParams

    with MediaPipeDetector(mid_camera, MediaPipeParams(static_image_mode=True)) as det:
        assert len(det.views) == 4   # centre, lower left, lower right, below
        out = det.detect(np.full((800, 800, 3), 90, np.uint8))
    assert out == []
