"""Stereo matchers behind one interface: OpenCV SGBM (default, no weights) and ONNX Runtime.

A matcher takes a rectified pair — the reference (MID) image and the partner (side) image,
same size, rows aligned, the partner displaced to ``+x`` so that a point at reference column
``x`` appears at partner column ``x − d`` with ``d >= 0`` — and returns a disparity map on the
reference image with a per-pixel confidence in [0, 1] (:mod:`~megovista_core.depth.confidence`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.depth.confidence import ConfidenceParams, MatchResult, post_process, to_gray
from megovista_core.errors import InputError
from megovista_core.params import Params

F32 = np.float32

__all__ = ["ConfidenceParams", "MatchResult", "OnnxMatcher", "OnnxParams", "SgbmMatcher", "SgbmParams",
           "StereoMatcher", "make_matcher", "normalise_for_network"]


class StereoMatcher(abc.ABC):
    """A dense matcher on a rectified pair (see the module docstring)."""

    name: str = "matcher"
    #: whether the matcher uses colour; one that does not is fed grey images (decoded so).
    color: bool = True

    def margins(self, num_disparities: int) -> tuple[int, int]:
        """Columns ``(left, right)`` the matcher needs beyond a region for its results there.

        The reference pixel ``x`` is searched at partner columns ``x − d``: ``left`` covers
        that; a partner-referenced (left–right) pass searches reference columns ``x' + d'``
        and needs ``right`` as well.
        """
        return num_disparities, num_disparities

    @abc.abstractmethod
    def match(self, ref: NDArray, partner: NDArray, min_disparity: int,
              num_disparities: int, columns: tuple[int, int] | None = None) -> MatchResult:
        """Match a rectified pair.

        Args:
            ref: (H, W[, 3]) uint8 reference (MID) rectified image.
            partner: (H, W[, 3]) uint8 partner rectified image, same size.
            min_disparity: smallest disparity searched, pixels.
            num_disparities: size of the search range, pixels (a multiple of 16 for SGBM).
            columns: ``(c0, c1)``: only reference columns ``c0 … c1 − 1`` are wanted (the
                rest is context for the search); None: all.

        Returns:
            The disparity and confidence on ``ref``'s grid (its ``columns``). Columns whose
            search would leave the partner image (``x < min_disparity + num_disparities``)
            may be NaN.
        """


@dataclass(frozen=True, kw_only=True)
class SgbmParams(Params):
    """OpenCV semi-global block matching.

    Attributes:
        block_size: matching block side, pixels (odd).
        p1, p2: smoothness penalties per ``channels·block²`` (OpenCV's 8 and 32 convention).
        uniqueness_ratio: percent margin by which the best cost must beat the second best.
        speckle_window: speckle filter's largest blob removed, pixels (0: off).
        speckle_range: disparity step that splits blobs, pixels.
        mode: ``sgbm`` (5 paths), ``hh`` (8 paths), ``3way`` or ``hh4``.
        left_right: also compute the partner-referenced map with a second SGBM pass for a
            graded left–right term (twice the cost); otherwise SGBM's internal check on its
            own cost volume (``disp12MaxDiff`` = 1 px) makes the left–right term binary.
        color: match the BGR images (else grey).
        subpixel: refine the disparities by windowed Lucas–Kanade (:func:`refine_subpixel`).
        subpixel_window: its window side, pixels.
        confidence: confidence terms.
    """

    block_size: int = 5
    p1: float = 8.0
    p2: float = 32.0
    uniqueness_ratio: int = 5
    speckle_window: int = 60
    speckle_range: int = 2
    mode: str = "3way"
    left_right: bool = False
    color: bool = False
    subpixel: bool = True
    subpixel_window: int = 7
    confidence: ConfidenceParams = ConfidenceParams()


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
          "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


class SgbmMatcher(StereoMatcher):
    """OpenCV ``StereoSGBM`` with the confidence of the module docstring."""

    name = "sgbm"

    def __init__(self, params: SgbmParams | None = None) -> None:
        self.params = params or SgbmParams()
        p = self.params
        self.color = p.color
        if p.mode not in _MODES:
            raise InputError(f"unknown SGBM mode {p.mode!r}", field="sgbm.mode",
                             rule=f"one of {', '.join(_MODES)}")
        if p.block_size < 1 or p.block_size % 2 == 0:
            raise InputError("SGBM block size must be odd and positive", field="sgbm.block_size")
        self._cache: dict[tuple[int, int], Any] = {}

    def margins(self, num_disparities: int) -> tuple[int, int]:
        n = max(16, int(np.ceil(num_disparities / 16.0)) * 16)
        return n, (n if self.params.left_right else 0)

    def _matchers(self, min_d: int, num_d: int) -> tuple[Any, Any]:
        key = (min_d, num_d)
        if key not in self._cache:
            p = self.params
            cn = 3 if p.color else 1
            bs = p.block_size
            left = cv2.StereoSGBM_create(
                minDisparity=min_d, numDisparities=num_d, blockSize=bs,
                P1=int(p.p1 * cn * bs * bs), P2=int(p.p2 * cn * bs * bs),
                disp12MaxDiff=-1 if p.left_right else 1, preFilterCap=63,
                uniquenessRatio=p.uniqueness_ratio, speckleWindowSize=p.speckle_window,
                speckleRange=p.speckle_range, mode=_MODES[p.mode])
            right = cv2.ximgproc.createRightMatcher(left) if p.left_right else None
            self._cache[key] = (left, right)
        return self._cache[key]

    def match(self, ref: NDArray, partner: NDArray, min_disparity: int,
              num_disparities: int, columns: tuple[int, int] | None = None) -> MatchResult:
        if ref.shape != partner.shape:
            raise ValueError(f"rectified images differ in size: {ref.shape} vs {partner.shape}")
        num_disparities = max(16, int(np.ceil(num_disparities / 16.0)) * 16)
        p = self.params
        gl, gr = to_gray(ref), to_gray(partner)
        a, b = (ref, partner) if p.color and ref.ndim == 3 else (gl, gr)
        left, right = self._matchers(int(min_disparity), num_disparities)
        raw = left.compute(a, b)
        invalid_raw = (min_disparity - 1) * 16
        disp = raw.astype(F32) * F32(1.0 / 16.0)
        disp[raw <= invalid_raw] = np.nan
        rdisp = None
        if right is not None:
            rraw = right.compute(b, a)
            # The right matcher reports negative disparities; its invalid value is its
            # minDisparity - 1.
            rdisp = -rraw.astype(F32) * F32(1.0 / 16.0)
            rdisp[rraw <= (right.getMinDisparity() - 1) * 16] = np.nan
        return post_process(gl, gr, disp, rdisp, int(min_disparity), num_disparities, columns,
                             p.confidence, p.subpixel, p.subpixel_window)


# ---------------------------------------------------------------------------- ONNX
@dataclass(frozen=True, kw_only=True)
class OnnxParams(Params):
    """A FoundationStereo-style ONNX export: two (1, 3, H, W) float inputs, disparity out.

    Normalisation is done here, outside the graph: ``x = (pixel·scale − mean) / std`` per
    channel, channels in ``channel_order``.

    Attributes:
        path: the ``.onnx`` file.
        scale: multiplies the 0–255 pixel values first.
        mean, std: per-channel, after ``scale``.
        channel_order: ``rgb`` or ``bgr``.
        multiple: input height and width are padded to a multiple of this.
        left_right: run the network a second time on the mirrored, swapped pair for the
            left–right check (twice the cost).
        threads: ONNX Runtime intra-op threads (0: its default).
        confidence: confidence terms.
    """

    path: str
    scale: float = 1.0 / 255.0
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    channel_order: str = "rgb"
    multiple: int = 32
    left_right: bool = True
    threads: int = 0
    confidence: ConfidenceParams = ConfidenceParams()


def normalise_for_network(image: NDArray, params: OnnxParams) -> NDArray[np.float32]:
    """A BGR or grey uint8 image as a (1, 3, H, W) float32 network input.

    Args:
        image: (H, W[, 3]) uint8, BGR.
        params: the normalisation.

    Returns:
        (1, 3, H, W) float32.
    """
    img = image if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2)
    if params.channel_order == "rgb":
        img = img[..., ::-1]
    x = img.astype(F32) * F32(params.scale)
    x = (x - np.asarray(params.mean, F32)) / np.asarray(params.std, F32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


class OnnxMatcher(StereoMatcher):
    """A stereo network exported to ONNX (FoundationStereo), run with ONNX Runtime on CPU.

    The graph's first two inputs are the left (reference) and right (partner) images; its
    first output is the disparity ((1, 1, H, W), (1, H, W) or (H, W)); a second output of the
    same shape, if present, is read as the network's own confidence in [0, 1].
    """

    name = "onnx"

    def __init__(self, params: OnnxParams) -> None:
        import onnxruntime as ort

        path = Path(params.path)
        if not path.is_file():
            raise InputError(f"stereo ONNX model {path} does not exist", topic=str(path),
                             field="stereo_onnx", rule="a FoundationStereo ONNX export file")
        if params.channel_order not in ("rgb", "bgr"):
            raise InputError("channel_order must be rgb or bgr", field="onnx.channel_order")
        self.params = params
        opts = ort.SessionOptions()
        if params.threads:
            opts.intra_op_num_threads = params.threads
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own untyped errors on a bad file
            raise InputError(f"stereo ONNX model {path} cannot be loaded: {e}", topic=str(path),
                             field="stereo_onnx", rule="a valid ONNX model") from None
        ins = self.session.get_inputs()
        if len(ins) < 2:
            raise InputError("stereo ONNX model needs two image inputs (left, right)",
                             topic=str(path), field="stereo_onnx", rule="inputs: left, right")
        self.input_names = [ins[0].name, ins[1].name]
        self.output_names = [o.name for o in self.session.get_outputs()][:2]

    def _run(self, left: NDArray, right: NDArray) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        H, W = left.shape[:2]
        m = self.params.multiple
        Hp, Wp = -(-H // m) * m, -(-W // m) * m
        pad = ((0, Hp - H), (0, Wp - W)) + (((0, 0),) if left.ndim == 3 else ())
        lp = np.pad(left, pad, mode="edge")
        rp = np.pad(right, pad, mode="edge")
        feeds = {self.input_names[0]: normalise_for_network(lp, self.params),
                 self.input_names[1]: normalise_for_network(rp, self.params)}
        outs = self.session.run(self.output_names, feeds)
        disp = np.asarray(outs[0], F32).reshape(Hp, Wp)[:H, :W]
        conf = None
        if len(outs) > 1:
            conf = np.clip(np.asarray(outs[1], F32).reshape(Hp, Wp)[:H, :W], 0.0, 1.0)
        return np.ascontiguousarray(disp), conf

    def match(self, ref: NDArray, partner: NDArray, min_disparity: int,
              num_disparities: int, columns: tuple[int, int] | None = None) -> MatchResult:
        if ref.shape != partner.shape:
            raise ValueError(f"rectified images differ in size: {ref.shape} vs {partner.shape}")
        p = self.params
        disp, net_conf = self._run(ref, partner)
        # The network searches any disparity; outside the asked range is not trusted.
        out = ~((disp >= min_disparity - 0.5) & (disp <= min_disparity + num_disparities))
        disp[out] = np.nan
        rdisp = None
        if p.left_right:
            # Partner-referenced map: mirror both images and swap them.
            rdisp, _ = self._run(np.ascontiguousarray(partner[:, ::-1]), np.ascontiguousarray(ref[:, ::-1]))
            rdisp = np.ascontiguousarray(rdisp[:, ::-1])
        res = post_process(to_gray(ref), to_gray(partner), disp, rdisp, int(min_disparity),
                            int(num_disparities), columns, p.confidence, False, 0)
        if net_conf is not None:
            c0, c1 = columns if columns is not None else (0, disp.shape[1])
            res.confidence *= net_conf[:, c0:c1]
        return res


def make_matcher(kind: str = "sgbm", sgbm: SgbmParams | None = None,
                 onnx_path: str | Path | None = None, onnx: OnnxParams | None = None) -> StereoMatcher:
    """The matcher by name.

    Args:
        kind: ``sgbm`` or ``onnx``.
        sgbm: SGBM parameters.
        onnx_path: the ONNX export (required for ``onnx``; overrides ``onnx.path``).
        onnx: ONNX parameters.

    Raises:
        InputError: unknown kind, or ``onnx`` without a model file.
    """
    if kind == "sgbm":
        return SgbmMatcher(sgbm)
    if kind == "onnx":
        if onnx_path is None and onnx is None:
            raise InputError("the onnx matcher needs a model path", field="stereo_onnx",
                             rule="give --stereo-onnx FILE")
        base = onnx or OnnxParams(path=str(onnx_path))
        if onnx_path is not None:
            base = OnnxParams(**{**base.__dict__, "path": str(onnx_path)})
        return OnnxMatcher(base)
    raise InputError(f"unknown stereo matcher {kind!r}", field="matcher", rule="sgbm or onnx")
