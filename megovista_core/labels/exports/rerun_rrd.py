"""A Rerun recording (``.rrd``) of the labels, the same content as the Foxglove export.

Entities (timelines ``frame`` — the index on the labels' timeline — and ``capture_time`` — the
recording clock as a duration, ns):

- ``world`` — static ``ViewCoordinates`` right-handed, z up.
- ``world/head`` — ``Transform3D`` ``world_from_rig`` per frame (translation, quaternion), with
  static axes; ``world/head_path`` — static ``LineStrips3D`` of the whole path.
- ``world/hands/{side}/joints`` — ``Points3D`` (21, DESIGN 4.5 order, labelled by joint name);
  ``world/hands/{side}/bones`` — ``LineStrips3D``; both cleared while the hand is absent.
- ``world/hands/{side}/mano`` — ``AnyValues`` ``global_orient`` (3), ``hand_pose`` (45),
  ``transl`` (3), ``present`` per frame and static ``betas`` (10): ``hands_mano.npz`` exactly.
- ``world/hands/{side}/joint_rotations`` — ``AnyValues`` ``quaternions_xyzw`` (21×4 flattened):
  the joints' ``world_from_joint`` rotations by MANO forward kinematics (with ``hands_mano.npz``).
- With a recording: ``mid/image`` (``EncodedImage``, the stored bytes) and
  ``mid/hands/{side}`` (``Points2D``: ``hands_mid.csv`` projected through the KB4 model).
- ``qc`` — static ``TextDocument`` of ``qc.json``.

Needs ``rerun-sdk`` (the ``export`` extra).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.geometry.so3 import matrix_to_quat_wxyz
from megovista_core.labels.exports.kinematics import BONES, JOINT_NAMES, joint_rotations
from megovista_core.labels.exports.labelset import LabelSet, RecordingInfo

APPLICATION_ID = "megovista"
FRAME_TIMELINE, TIME_TIMELINE = "frame", "capture_time"
COLORS = {"left": (51, 153, 255), "right": (255, 115, 26)}
MEDIA_TYPES = {"jpeg": "image/jpeg", "png": "image/png"}


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def export_rerun(labels: LabelSet, out: Path, recording: RecordingInfo | None = None,
                 image_every: int = 1, recording_id: str | None = None) -> dict[str, Any]:
    """Write ``labels`` (and the MID images of ``recording``) as a Rerun ``.rrd`` file ``out``.

    Returns:
        A summary: frames, images, the recording id.
    """
    import rerun as rr

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rid = recording_id or f"megovista-{int(labels.timestamps_ns[0])}"
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
    rec.save(str(out))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/head", rr.TransformAxes3D(0.1), static=True)
    if labels.has_head:
        rec.log("world/head_path", rr.LineStrips3D([labels.world_from_rig[labels.head_valid, :3, 3]]),
                static=True)
    if labels.qc is not None:
        rec.log("qc", rr.TextDocument(json.dumps(labels.qc, indent=2), media_type="text/plain"),
                static=True)
    rot = {side: joint_rotations(m.global_orient, m.hand_pose) for side, m in labels.mano.items()}
    for side, m in labels.mano.items():
        rec.log(f"world/hands/{side}/mano", rr.AnyValues(betas=m.betas), static=True)
    strips = [list(b) for b in BONES]
    for i, ns in enumerate(labels.timestamps_ns):
        rec.set_time(FRAME_TIMELINE, sequence=i)
        rec.set_time(TIME_TIMELINE, duration=np.timedelta64(int(ns), "ns"))
        if labels.head_valid[i]:
            T = labels.world_from_rig[i]
            rec.log("world/head", rr.Transform3D(translation=T[:3, 3],
                                                 quaternion=rr.Quaternion(xyzw=_xyzw(T[:3, :3]))))
        for side, h in labels.hands.items():
            base = f"world/hands/{side}"
            if h.present[i]:
                J = h.joints_world[i]
                rec.log(f"{base}/joints", rr.Points3D(J, radii=0.006, colors=COLORS[side],
                                                      labels=list(JOINT_NAMES)))
                rec.log(f"{base}/bones", rr.LineStrips3D([J[s] for s in strips], colors=COLORS[side]))
            else:
                rec.log(f"{base}/joints", rr.Clear(recursive=False))
                rec.log(f"{base}/bones", rr.Clear(recursive=False))
            if side in rot:
                rec.log(f"{base}/joint_rotations",
                        rr.AnyValues(quaternions_xyzw=_xyzw(rot[side][i]).reshape(-1)))
        for side, m in labels.mano.items():
            if m.valid[i]:
                rec.log(f"world/hands/{side}/mano",
                        rr.AnyValues(global_orient=m.global_orient[i], hand_pose=m.hand_pose[i],
                                     transl=m.transl[i], present=bool(m.present[i])))
    images = 0
    if recording is not None:
        index = {int(t): i for i, t in enumerate(labels.timestamps_ns)}
        for _seq, ns, fmt, data in recording.mid_images(max(1, int(image_every))):
            i = index.get(int(ns))
            rec.reset_time()
            if i is not None:
                rec.set_time(FRAME_TIMELINE, sequence=i)
            rec.set_time(TIME_TIMELINE, duration=np.timedelta64(int(ns), "ns"))
            rec.log("mid/image", rr.EncodedImage(contents=data, media_type=MEDIA_TYPES[fmt]))
            images += 1
            for side, h in labels.hands.items():
                uv = None
                if i is not None and h.joints_mid is not None and h.present[i]:
                    uv, ok = recording.mid.project(h.joints_mid[i])
                    uv = uv if ok.all() else None
                rec.log(f"mid/hands/{side}", rr.Clear(recursive=False) if uv is None else
                        rr.Points2D(uv, radii=2.0, colors=COLORS[side]))
    rec.flush()
    rec.disconnect()
    return {"format": "rerun", "frames": len(labels), "images": images, "recording_id": rid}
