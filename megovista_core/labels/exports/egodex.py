"""HDF5 in the layout of Apple's EgoDex dataset: per-joint 4×4 transforms per frame.

Datasets (N = frames of the labels' timeline)::

    transforms/camera            (N, 4, 4) world_from_camera: the MID camera (= the rig frame)
    transforms/{side}{Joint}     (N, 4, 4) world_from_joint, e.g. leftHand, rightIndexFingerTip
    confidences/{side}{Joint}    (N,)      the hand's confidence (0 where absent)
    camera/intrinsic             (3, 3)    the MID camera's K (pixels) — with --recording
    timestamps_ns                (N,)      int64, the recording clock (an addition to EgoDex)

The 21 joints of DESIGN 4.5 map to ARKit's names (:data:`~.kinematics.EGODEX_JOINT_NAMES`):
wrist → ``Hand``; thumb CMC, MCP, IP, tip → ``ThumbKnuckle``, ``ThumbIntermediateBase``,
``ThumbIntermediateTip``, ``ThumbTip``; finger MCP, PIP, DIP, tip → ``…Knuckle``,
``…IntermediateBase``, ``…IntermediateTip``, ``…Tip``. ARKit's ``…Metacarpal`` joints, arms,
shoulders, spine and neck have no counterpart and are not written.

Translations are the labels' world joints (``hands_world.csv``). Rotations come from the MANO
parameters (``hands_mano.npz``) by forward kinematics (:func:`~.kinematics.joint_rotations`):
the MANO joint frame carried along the kinematic chain — *not* ARKit's bone-aligned joint axes,
so compare directions between frames, not axes with EgoDex's. Without ``hands_mano.npz`` the
rotations are identity and only translations are meaningful (the file attribute
``joint_rotations`` says which). Frames where a hand is absent hold NaN transforms with
confidence 0; frames without a head pose hold a NaN camera transform.

Conventions that differ from EgoDex (ARKit) and are stated in the file's attributes: the world
is z up (gravity −z; ARKit's is y up) and the camera frame is OpenCV's (x right, y down, z
forward; ARKit's camera looks down −z with y up). The MID camera is a Kannala–Brandt fisheye:
``camera/intrinsic`` is its pinhole part and ``camera/kb4_distortion`` its k1..k4 — points
project with the KB4 model, not with K alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.labels.exports.kinematics import EGODEX_JOINT_NAMES, JOINT_NAMES, joint_rotations
from megovista_core.labels.exports.labelset import SIDES, LabelSet, RecordingInfo

ROTATIONS_MANO = "mano_forward_kinematics"
ROTATIONS_IDENTITY = "identity (no hands_mano.npz): only translations are meaningful"


def hand_transforms(labels: LabelSet, side: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(T, 21, 4, 4) world_from_joint, (T,) confidence and how rotations were made."""
    T = len(labels)
    h = labels.hands[side]
    out = np.tile(np.eye(4), (T, 21, 1, 1))
    m = labels.mano.get(side)
    if m is not None:
        out[:, :, :3, :3] = joint_rotations(m.global_orient, m.hand_pose)
        how = ROTATIONS_MANO
    else:
        how = ROTATIONS_IDENTITY
    out[:, :, :3, 3] = h.joints_world
    absent = ~h.present
    out[absent] = np.nan
    return out, np.where(h.present, h.confidence, 0.0), how


def export_egodex(labels: LabelSet, out: Path, recording: RecordingInfo | None = None
                  ) -> dict[str, Any]:
    """Write ``labels`` as one EgoDex-layout HDF5 file ``out``.

    Returns:
        A summary: frames, datasets written, how rotations were made.
    """
    import h5py

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    T = len(labels)
    written: list[str] = []
    rotations: dict[str, str] = {}
    with h5py.File(out, "w") as f:
        tr = f.create_group("transforms")
        conf = f.create_group("confidences")
        cam = labels.world_from_rig.copy()
        cam[~labels.head_valid] = np.nan
        tr.create_dataset("camera", data=cam)
        written.append("transforms/camera")
        for side in SIDES:
            if side not in labels.hands:
                continue
            X, c, how = hand_transforms(labels, side)
            rotations[side] = how
            for j, name in enumerate(EGODEX_JOINT_NAMES):
                key = f"{side}{name}"
                tr.create_dataset(key, data=X[:, j])
                conf.create_dataset(key, data=c.astype(np.float32))
                written += [f"transforms/{key}", f"confidences/{key}"]
        f.create_dataset("timestamps_ns", data=labels.timestamps_ns)
        camera = f.create_group("camera")
        if recording is not None:
            camera.create_dataset("intrinsic", data=recording.intrinsic())
            camera.create_dataset("kb4_distortion", data=np.asarray(recording.mid.k, np.float64))
            camera.attrs["model"] = "KANNALA_BRANDT4 (OpenCV fisheye): project with k1..k4"
            camera.attrs["width"], camera.attrs["height"] = recording.mid.width, recording.mid.height
            written += ["camera/intrinsic", "camera/kb4_distortion"]
        f.attrs["source"] = "megovista labels (DESIGN 4.4)"
        f.attrs["layout"] = "EgoDex: transforms/{joint} (N,4,4) world_from_joint, confidences/{joint} (N,)"
        f.attrs["world_frame"] = "metric, z up (gravity -z), origin at the first frame (EgoDex/ARKit: y up)"
        f.attrs["camera_frame"] = ("transforms/camera is world_from_mid in OpenCV axes: x right, y down, "
                                   "z forward (ARKit: x right, y up, z backward)")
        f.attrs["joint_rotations"] = json.dumps(rotations)
        f.attrs["joint_map"] = json.dumps({n: e for n, e in zip(JOINT_NAMES, EGODEX_JOINT_NAMES)})
        f.attrs["absent"] = "NaN transforms and confidence 0 where a hand is absent or no head pose"
        f.attrs["fps"] = labels.fps
        if labels.qc is not None:
            f.attrs["qc_verdict"] = str(labels.qc.get("verdict"))
    return {"format": "egodex-hdf5", "frames": T, "datasets": len(written),
            "joint_rotations": rotations, "intrinsics": recording is not None}
