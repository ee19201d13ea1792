"""Stereo matchers behind one interface: OpenCV SGBM (default, no weights) and ONNX Runtime.

A matcher takes a rectified pair — the reference (MID) image and the partner (side) image,
same size, rows aligned, the partner displaced to ``+x`` so that a point at reference column
``x`` appears at partner column ``x − d`` with ``d >= 0`` — and returns a disparity map on the
reference image with a per-pixel confidence in [0, 1].

Confidence (both backends) is the product of
    * left–right consistency: the partner-referenced disparity map, read at ``x − d``, must
      give back ``d`` (Gaussian in the residual, zero beyond ``lr_max_px``);
    * uniqueness: SGBM's ratio test between the best and second-best aggregated cost (a
      failing pixel has no disparity); an ONNX export's own confidence output when it has one;
    * texture: the local energy of the horizontal gradient against the sensor noise level
      (flat, black or saturated regions get ~0);
    * match quality: the zero-mean normalised cross-correlation of the two patches at ``d``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.errors import InputError

F32 = np.float32


@dataclass
class MatchResult:
    """A disparity map on the reference image.

    Attributes:
        disparity: (H, W) float32 pixels, NaN where the matcher gave none.
        confidence: (H, W) float32 in [0, 1] (0 where ``disparity`` is NaN).
    """

    disparity: NDArray[np.float32]
    confidence: NDArray[np.float32]


@dataclass(frozen=True)
class ConfidenceParams:
    """Per-pixel confidence terms.

    Attributes:
        lr_sigma_px: left–right residual at which consistency falls to e^-1, pixels.
        lr_max_px: residual beyond which a pixel is rejected, pixels.
        texture_noise: gradient energy (grey levels) at which texture confidence is 1/2.
        texture_window: side of the window of the texture measure, pixels.
        ncc_window: side of the window of the correlation measure, pixels.
        ncc_floor: correlation at and below which match quality is 0.
        edge_window: side of the window over which the disparity's spread is measured.
        edge_rel: spread (relative to the disparity, plus half a pixel) at which the edge
            term falls to e^-1: pixels at a depth discontinuity, where matchers fatten the
            foreground over the background, are distrusted.
        band_edge_px: disparities this close to the top of the search range are dropped
            (the true match is probably beyond it: something nearer than the range allows).
    """

    lr_sigma_px: float = 0.75
    lr_max_px: float = 1.5
    texture_noise: float = 4.0
    texture_window: int = 7
    ncc_window: int = 7
    ncc_floor: float = 0.3
    edge_window: int = 5
    edge_rel: float = 0.05
    band_edge_px: float = 1.0


def to_gray(image: NDArray) -> NDArray[np.uint8]:
    """A uint8 single-channel view of a BGR or grey image."""
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(image.reshape(image.shape[:2]))


def texture_confidence(gray: NDArray, params: ConfidenceParams) -> NDArray[np.float32]:
    """Texture term: ``t² / (t² + n²)`` of the windowed RMS horizontal gradient ``t``.

    Args:
        gray: (H, W) uint8 image.
        params: confidence parameters.

    Returns:
        (H, W) float32 in [0, 1).
    """
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) * F32(0.25)
    k = params.texture_window
    e = cv2.boxFilter(gx * gx, cv2.CV_32F, (k, k))
    n2 = F32(params.texture_noise ** 2)
    return e / (e + n2)


def warp_partner(partner: NDArray, disparity: NDArray[np.float32]) -> NDArray:
    """The partner image sampled at ``(x − d, y)`` for every reference pixel (bilinear)."""
    H, W = disparity.shape
    xs = np.arange(W, dtype=F32)[None, :] - np.nan_to_num(disparity, nan=-1e4)
    ys = np.broadcast_to(np.arange(H, dtype=F32)[:, None], (H, W))
    return cv2.remap(partner, xs.astype(F32), np.ascontiguousarray(ys), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT)


def ncc_quality(ref: NDArray, partner: NDArray, disparity: NDArray[np.float32],
                params: ConfidenceParams) -> NDArray[np.float32]:
    """Match-quality term from the windowed ZNCC of the patches at the found disparity.

    Args:
        ref, partner: (H, W) uint8 rectified grey images.
        disparity: (H, W) float32 (NaN: none).
        params: confidence parameters.

    Returns:
        (H, W) float32 in [0, 1]: ``(zncc − floor) / (1 − floor)`` clipped.
    """
    a = ref.astype(F32)
    b = warp_partner(partner, disparity).astype(F32)
    k = (params.ncc_window, params.ncc_window)
    ma = cv2.boxFilter(a, cv2.CV_32F, k)
    mb = cv2.boxFilter(b, cv2.CV_32F, k)
    va = cv2.boxFilter(a * a, cv2.CV_32F, k) - ma * ma
    vb = cv2.boxFilter(b * b, cv2.CV_32F, k) - mb * mb
    cab = cv2.boxFilter(a * b, cv2.CV_32F, k) - ma * mb
    zncc = cab / np.sqrt(np.maximum(va * vb, F32(1e-3)))
    q = (zncc - F32(params.ncc_floor)) / F32(1.0 - params.ncc_floor)
    return np.clip(q, 0.0, 1.0).astype(F32)


def edge_confidence(disparity: NDArray[np.float32], params: ConfidenceParams) -> NDArray[np.float32]:
    """Edge term: ``exp(-(spread / (edge_rel·d + 0.5))²)`` of the windowed disparity spread.

    Args:
        disparity: (H, W) float32 (NaN: none; ignored in the spread).
        params: confidence parameters.

    Returns:
        (H, W) float32 in (0, 1].
    """
    valid = ~np.isnan(disparity)
    k = np.ones((params.edge_window, params.edge_window), np.uint8)
    hi = cv2.dilate(np.where(valid, disparity, F32(-1e6)).astype(F32), k)
    lo = cv2.erode(np.where(valid, disparity, F32(1e6)).astype(F32), k)
    spread = np.maximum(hi - lo, F32(0.0))
    tol = F32(params.edge_rel) * np.nan_to_num(disparity, nan=0.0) + F32(0.5)
    return np.exp(-(spread / tol) ** 2).astype(F32)


def finish_confidence(disparity: NDArray[np.float32], confidence: NDArray[np.float32],
                      min_disparity: int, num_disparities: int, params: ConfidenceParams) -> None:
    """Apply the edge term and the search-range rule in place (shared by every backend)."""
    top = F32(min_disparity + num_disparities - 1 - params.band_edge_px)
    with np.errstate(invalid="ignore"):
        disparity[disparity >= top] = np.nan
    confidence *= edge_confidence(disparity, params)
    confidence[np.isnan(disparity)] = 0.0


def lr_consistency(disp_ref: NDArray[np.float32], disp_partner: NDArray[np.float32],
                   params: ConfidenceParams) -> NDArray[np.float32]:
    """Left–right term from a partner-referenced disparity map.

    Args:
        disp_ref: (H, W) reference disparities (NaN: none).
        disp_partner: (H, W) partner-referenced disparities, positive, so that partner pixel
            ``x'`` matches reference pixel ``x' + d'`` (NaN: none).
        params: confidence parameters.

    Returns:
        (H, W) float32 in [0, 1]; 0 where the residual exceeds ``lr_max_px`` or either is NaN.
    """
    back = warp_partner(np.nan_to_num(disp_partner, nan=-1e3).astype(F32), disp_ref)
    # Bilinear reads across a disparity edge mix both sides; the residual catches that too.
    res = np.abs(back - disp_ref)
    c = np.exp(-(res / F32(params.lr_sigma_px)) ** 2)
    c[~(res <= params.lr_max_px)] = 0.0
    return c.astype(F32)


class StereoMatcher(abc.ABC):
    """A dense matcher on a rectified pair (see the module docstring)."""

    name: str = "matcher"

    def margins(self, num_disparities: int) -> tuple[int, int]:
        """Columns ``(left, right)`` the matcher needs beyond a region for its results there.

        The reference pixel ``x`` is searched at partner columns ``x − d``: ``left`` covers
        that; a partner-referenced (left–right) pass searches reference columns ``x' + d'``
        and needs ``right`` as well.
        """
        return num_disparities, num_disparities

    @abc.abstractmethod
    def match(self, ref: NDArray, partner: NDArray, min_disparity: int,
              num_disparities: int) -> MatchResult:
        """Match a rectified pair.

        Args:
            ref: (H, W[, 3]) uint8 reference (MID) rectified image.
            partner: (H, W[, 3]) uint8 partner rectified image, same size.
            min_disparity: smallest disparity searched, pixels.
            num_disparities: size of the search range, pixels (a multiple of 16 for SGBM).

        Returns:
            The disparity and confidence on ``ref``'s grid. Columns whose search would
            leave the partner image (``x < min_disparity + num_disparities``) may be NaN.
        """


@dataclass(frozen=True)
class SgbmParams:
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
    confidence: ConfidenceParams = ConfidenceParams()


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
          "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


class SgbmMatcher(StereoMatcher):
    """OpenCV ``StereoSGBM`` with the confidence of the module docstring."""

    name = "sgbm"

    def __init__(self, params: SgbmParams | None = None) -> None:
        self.params = params or SgbmParams()
        p = self.params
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
              num_disparities: int) -> MatchResult:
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
        conf = texture_confidence(gl, p.confidence) * ncc_quality(gl, gr, disp, p.confidence)
        if right is not None:
            rraw = right.compute(b, a)
            # The right matcher reports negative disparities; its invalid value is its
            # minDisparity - 1.
            rdisp = -rraw.astype(F32) * F32(1.0 / 16.0)
            rdisp[rraw <= (right.getMinDisparity() - 1) * 16] = np.nan
            conf *= lr_consistency(disp, rdisp, p.confidence)
        conf = conf.astype(F32)
        finish_confidence(disp, conf, int(min_disparity), num_disparities, p.confidence)
        return MatchResult(disp, conf)


# ---------------------------------------------------------------------------- ONNX
@dataclass(frozen=True)
class OnnxParams:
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
              num_disparities: int) -> MatchResult:
        if ref.shape != partner.shape:
            raise ValueError(f"rectified images differ in size: {ref.shape} vs {partner.shape}")
        p = self.params
        disp, net_conf = self._run(ref, partner)
        # The network searches any disparity; outside the asked range is not trusted.
        disp = disp + F32(0.0)
        out = ~((disp >= min_disparity - 0.5) & (disp <= min_disparity + num_disparities))
        disp[out] = np.nan
        gl, gr = to_gray(ref), to_gray(partner)
        conf = texture_confidence(gl, p.confidence) * ncc_quality(gl, gr, disp, p.confidence)
        if net_conf is not None:
            conf *= net_conf
        if p.left_right:
            # Partner-referenced map: mirror both images and swap them.
            rdisp, _ = self._run(np.ascontiguousarray(partner[:, ::-1]), np.ascontiguousarray(ref[:, ::-1]))
            rdisp = np.ascontiguousarray(rdisp[:, ::-1])
            conf *= lr_consistency(disp, rdisp, p.confidence)
        conf = conf.astype(F32)
        finish_confidence(disp, conf, int(min_disparity), int(num_disparities), p.confidence)
        return MatchResult(disp, conf)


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
