"""Fixtures for the depth tests: a real rig, analytically ray-cast planes, truth tracks.

``render_plane`` ray-casts a textured plane through each Kannala–Brandt camera exactly (3×3
supersampled per pixel, so the images are anti-aliased and consistent between cameras) and
returns the exact range per MID pixel centre: the ground truth the depth must reproduce.
``truth_tracks`` builds the detect stage's ``tracks.jsonl`` from a simulated episode's truth
(joints projected with MID's model), for the stage tests.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.camera.rig import RigCalibration
from megovista_core.detect.detections import FrameDetections, HandDetection, write_frames
from megovista_core.geometry.boxes import keypoint_box
from megovista_core.geometry.se3 import Rigid3
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.recording.reader import Recording
from megovista_core.sim.rig_model import make_device

FOV_HALF = np.radians(95.0)


@dataclass(frozen=True)
class Plane:
    """``{X : n·X = dist}`` in the rig (MID) frame; ``n`` unit, pointing away from MID."""

    normal: NDArray[np.float64]
    dist: float

    @staticmethod
    def facing(dist: float, tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0,
               toward: NDArray | None = None) -> "Plane":
        """A plane ``dist`` metres from MID along ``toward`` (default +z), tilted about x, y."""
        ax = np.radians(tilt_x_deg)
        ay = np.radians(tilt_y_deg)
        Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        base = np.array([0.0, 0.0, 1.0]) if toward is None else np.asarray(toward, float) / np.linalg.norm(toward)
        n = Ry @ Rx @ base
        # The plane passes through dist·toward.
        return Plane(n, float(n @ (dist * base)))


def make_texture(seed: int = 3, size: int = 1024, sigma: float = 2.5) -> NDArray[np.float32]:
    """A smooth random grey texture (values ~30–225), tileable by wrapping."""
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(size, size)).astype(np.float32)
    pad = int(4 * sigma) + 1
    t = cv2.GaussianBlur(np.pad(t, pad, mode="wrap"), (0, 0), sigma)[pad:-pad, pad:-pad]
    t = (t - t.mean()) / t.std()
    return np.clip(128 + 45 * t, 0, 255).astype(np.float32)


def render_plane(model: KannalaBrandt, rig_from_cam: Rigid3, plane: Plane, texture: NDArray[np.float32],
                 texel_m: float = 0.004, supersample: int = 5, noise: float = 0.0,
                 seed: int = 0) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """Ray-cast a textured plane through one fisheye.

    Returns:
        (image (H, W, 3) uint8 BGR, range (H, W) metres from the camera centre along each
        pixel centre's ray, inf where the ray misses the plane or leaves the 190° circle).
    """
    H, W = model.height, model.width
    n = plane.normal
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    o = rig_from_cam.t
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    acc = np.zeros((H, W), np.float64)
    cnt = np.zeros((H, W), np.float64)
    rng_img = np.full((H, W), np.inf)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    samples = [(0.0, 0.0, True)] + [(dx, dy, False) for dy in offs for dx in offs]
    for dx, dy, centre in samples:
        rays, ok = model.unproject(np.stack([uu + dx, vv + dy], -1))
        ok &= np.arccos(np.clip(rays[..., 2], -1, 1)) <= FOV_HALF
        d = rays @ rig_from_cam.R.T
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (plane.dist - n @ o) / den
        hit = ok & (den > 1e-9) & (t > 0)
        if centre:
            rng_img[hit] = t[hit]
            continue
        X = o + t[..., None] * d
        size = texture.shape[0]
        su = np.mod((X @ a) / texel_m, size).astype(np.float32)
        sv = np.mod((X @ b) / texel_m, size).astype(np.float32)
        val = cv2.remap(texture, su, sv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        acc[hit] += val[hit]
        cnt[hit] += 1
    img = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    if noise > 0:
        img = img + np.random.default_rng(seed).normal(0, noise, img.shape) * (cnt > 0)
    g = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2), rng_img


def render_rig(calib: RigCalibration, plane: Plane, noise: float = 0.0) -> tuple[dict[str, NDArray], NDArray]:
    """Every camera's image of ``plane`` and MID's exact range map."""
    tex = make_texture()
    images: dict[str, NDArray] = {}
    mid_range = None
    for k, name in enumerate(calib.names):
        cam = calib[name]
        img, rng = render_plane(cam.model, cam.rig_from_cam, plane, tex, noise=noise, seed=k)
        images[name] = img
        if name == "mid":
            mid_range = rng
    assert mid_range is not None
    return images, mid_range


@pytest.fixture(scope="session")
def rig256() -> RigCalibration:
    """The simulated headset's calibration (capture day 3) at 256×256."""
    return make_device(3, 256, 256).calibration


@pytest.fixture(scope="session")
def plane_scene(rig256: RigCalibration) -> tuple[dict[str, NDArray], NDArray, Plane]:
    """A textured plane 0.45 m in front of MID, tilted 20° about x (noise-free)."""
    plane = Plane.facing(0.45, tilt_x_deg=20.0)
    images, rng = render_rig(rig256, plane)
    return images, rng, plane


@pytest.fixture(scope="session")
def tilted_scene(rig256: RigCalibration) -> tuple[dict[str, NDArray], NDArray, Plane]:
    """A plane 0.5 m away, strongly tilted (45° about y): range changes fast along u."""
    plane = Plane.facing(0.5, tilt_y_deg=45.0)
    images, rng = render_rig(rig256, plane)
    return images, rng, plane


# ---------------------------------------------------------------- truth tracks
def truth_tracks(episode: Path, out: Path, min_joints: int = 5) -> list[FrameDetections]:
    """Write ``out`` (tracks.jsonl) from a simulated episode's truth.

    Wearer hands get tracks 0 (left) and 1 (right), bystander k's hands 2 + 2k (+1 right);
    a hand is listed where at least ``min_joints`` joints project inside MID's image.

    Returns:
        The frames written.
    """
    with Recording(episode / "recording.mcap") as rec:
        calib = rec.calibration
        frame_ts = np.asarray(rec.frame_timestamps_ns)
    model = calib.mid.model
    traj = read_tum(episode / "truth" / "world_from_rig.tum")
    tables = {("wearer", k): v for k, v in read_hands_csv(episode / "truth" / "hands_world.csv").items()}
    by = episode / "truth" / "bystanders_world.csv"
    if by.exists():
        tables.update({("other", k): v for k, v in read_hands_csv(by).items()})
    names = sorted(tables, key=lambda k: (k[0] != "wearer", k[1]))
    track_id = {key: i for i, key in enumerate(names)}
    lines = []
    for ts in frame_ts:
        j = int(np.argmin(np.abs(traj.timestamps_ns - ts)))
        R, t = traj.R[j], traj.t[j]
        hands = []
        for key in names:
            tab = tables[key]
            k = int(np.argmin(np.abs(tab.timestamps_ns - ts)))
            J = (tab.joints[k] - t) @ R  # rig_from_world
            uv, ok = model.project(J)
            ok &= model.in_image(uv) & (J[:, 2] > -0.5)
            if ok.sum() < min_joints:
                continue
            lo, hi = np.split(keypoint_box(uv, ok, model.width, model.height, 0.1, 4.0), 2)
            side = key[1].split("_")[-1]
            hands.append(HandDetection(np.concatenate([lo, hi]), 0.9, side,
                                       np.concatenate([uv, np.full((len(uv), 1), 0.9)], 1),
                                       track=track_id[key], owner=key[0]))
        lines.append(FrameDetections(int(ts), hands))
    write_frames(out, lines, with_tracking=True)
    return lines


@pytest.fixture(scope="session")
def tiny_tracks(tiny_episode: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A detect-stage folder holding ``tracks.jsonl`` built from the tiny episode's truth."""
    folder = tmp_path_factory.mktemp("detect")
    truth_tracks(tiny_episode, folder / "tracks.jsonl")
    return folder


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


# ---------------------------------------------------------------- a stereo ONNX plug-in
def build_block_matching_onnx(path: Path, max_disp: int = 12, beta: float = 30.0) -> Path:
    """A small stereo 'network' in ONNX: SAD cost volume over ``max_disp`` shifts, 5×5 box
    aggregation, soft-argmin. It only accepts sizes that are multiples of 32 (a
    SpaceToDepth/DepthToSpace pair), like FoundationStereo's export."""
    import onnx
    from onnx import TensorProto, helper

    nodes = []
    inits = []

    def const(name: str, values, dtype=np.int64) -> str:
        inits.append(helper.make_tensor(name, TensorProto.INT64 if dtype == np.int64 else TensorProto.FLOAT,
                                        [len(values)], list(values)))
        return name

    nodes.append(helper.make_node("SpaceToDepth", ["left"], ["s2d"], blocksize=32))
    nodes.append(helper.make_node("DepthToSpace", ["s2d"], ["left32"], blocksize=32, mode="DCR"))
    nodes.append(helper.make_node("ReduceMean", ["left32"], ["lg"], axes=[1], keepdims=1))
    nodes.append(helper.make_node("ReduceMean", ["right"], ["rg"], axes=[1], keepdims=1))
    costs = []
    for d in range(max_disp):
        src = "rg"
        if d > 0:
            nodes.append(helper.make_node("Pad", ["rg", const(f"pads{d}", [0, 0, 0, d, 0, 0, 0, 0])],
                                          [f"rp{d}"], mode="edge"))
            nodes.append(helper.make_node("Slice", [f"rp{d}", const(f"st{d}", [0]), const(f"en{d}", [-d]),
                                                    const(f"ax{d}", [3])], [f"rs{d}"]))
            src = f"rs{d}"
        nodes.append(helper.make_node("Sub", ["lg", src], [f"df{d}"]))
        nodes.append(helper.make_node("Abs", [f"df{d}"], [f"ad{d}"]))
        nodes.append(helper.make_node("AveragePool", [f"ad{d}"], [f"c{d}"], kernel_shape=[5, 5],
                                      pads=[2, 2, 2, 2], count_include_pad=0))
        costs.append(f"c{d}")
    nodes.append(helper.make_node("Concat", costs, ["cost"], axis=1))
    inits.append(helper.make_tensor("negbeta", TensorProto.FLOAT, [], [-beta]))
    nodes.append(helper.make_node("Mul", ["cost", "negbeta"], ["logit"]))
    nodes.append(helper.make_node("Softmax", ["logit"], ["prob"], axis=1))
    inits.append(helper.make_tensor("dvals", TensorProto.FLOAT, [1, max_disp, 1, 1],
                                    [float(d) for d in range(max_disp)]))
    nodes.append(helper.make_node("Mul", ["prob", "dvals"], ["wd"]))
    nodes.append(helper.make_node("ReduceSum", ["wd", const("sumax", [1])], ["disp"], keepdims=1))
    img = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, "H", "W"])  # noqa: E731
    out = helper.make_tensor_value_info("disp", TensorProto.FLOAT, [1, 1, "H", "W"])
    graph = helper.make_graph(nodes, "block_matching", [img("left"), img("right")], [out], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="session")
def bm_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small stereo ONNX model in the FoundationStereo export's format (left, right -> disp)."""
    return build_block_matching_onnx(tmp_path_factory.mktemp("onnx") / "stereo.onnx")
