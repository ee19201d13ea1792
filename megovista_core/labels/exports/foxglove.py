"""An MCAP with Foxglove schemas (protobuf) for reviewing labels in Foxglove.

Topics (log time = the recording clock, ns, like the recording's own messages):

- ``/tf`` — ``foxglove.FrameTransforms`` per frame: ``world → mid`` (the head: ``world_from_rig``;
  the rig frame is the MID camera's, OpenCV axes) and ``world → {side}_{joint}`` for each
  present joint (translation from ``hands_world.csv``, rotation from MANO forward kinematics,
  identity without ``hands_mano.npz``; joint names of :data:`~.kinematics.JOINT_NAMES`).
- ``/hands`` — ``foxglove.SceneUpdate`` per frame: entity ``{side}_hand`` in ``world`` with a
  sphere per joint and a line list of the bones; a hand that is absent is deleted.
- ``/head/path`` — one ``foxglove.SceneUpdate`` at the first frame: the whole head path.
- With a recording: ``/cam/mid`` (``foxglove.CompressedImage``, the stored JPEG/PNG bytes,
  frame ``mid``), ``/cam/mid/calibration`` (``foxglove.CameraCalibration``, distortion model
  ``kannala_brandt`` with D = k1..k4) and ``/cam/mid/hands`` (``foxglove.ImageAnnotations``: the
  ``hands_mid.csv`` joints projected through the KB4 model, points and bones).

``qc.json`` and ``manifest.json`` are attachments; metadata ``megovista.labels`` holds the QC
verdict and the source files.
"""

from __future__ import annotations

import heapq
import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from megovista_core.geometry.so3 import matrix_to_quat_wxyz
from megovista_core.labels.exports.kinematics import BONES, JOINT_NAMES, joint_rotations
from megovista_core.labels.exports.labelset import SIDES, LabelSet, RecordingInfo

WORLD, HEAD_FRAME = "world", "mid"
TOPIC_TF, TOPIC_HANDS, TOPIC_PATH = "/tf", "/hands", "/head/path"
TOPIC_IMAGE, TOPIC_CALIBRATION, TOPIC_ANNOTATIONS = "/cam/mid", "/cam/mid/calibration", "/cam/mid/hands"
COLORS = {"left": (0.2, 0.6, 1.0), "right": (1.0, 0.45, 0.1)}
JOINT_RADIUS_M = 0.008


def joint_frame(side: str, joint: int) -> str:
    """The ``/tf`` child frame of a joint, e.g. ``left_index_tip``."""
    return f"{side}_{JOINT_NAMES[joint]}"


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns) // 1_000_000_000, nanos=int(ns) % 1_000_000_000)


def _color(side: str, a: float = 1.0) -> Color:
    r, g, b = COLORS[side]
    return Color(r=r, g=g, b=b, a=a)


def _transform(ns: int, child: str, R: np.ndarray, t: np.ndarray) -> FrameTransform:
    q = matrix_to_quat_wxyz(R)
    return FrameTransform(timestamp=_stamp(ns), parent_frame_id=WORLD, child_frame_id=child,
                          translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                          rotation=Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]),
                                              w=float(q[0])))


def _rotations(labels: LabelSet) -> dict[str, np.ndarray]:
    T = len(labels)
    out = {}
    for side in labels.hands:
        m = labels.mano.get(side)
        out[side] = (joint_rotations(m.global_orient, m.hand_pose) if m is not None
                     else np.broadcast_to(np.eye(3), (T, 21, 3, 3)))
    return out


def _hand_entity(ns: int, side: str, joints: np.ndarray) -> SceneEntity:
    d = 2 * JOINT_RADIUS_M
    spheres = [SpherePrimitive(pose=Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                         orientation=Quaternion(w=1.0)),
                               size=Vector3(x=d, y=d, z=d), color=_color(side)) for p in joints]
    pts = [Point3(x=float(joints[j][0]), y=float(joints[j][1]), z=float(joints[j][2]))
           for bone in BONES for j in bone]
    bones = LinePrimitive(type=LinePrimitive.LINE_LIST, pose=Pose(orientation=Quaternion(w=1.0)),
                          thickness=0.004, points=pts, color=_color(side, 0.8))
    return SceneEntity(timestamp=_stamp(ns), frame_id=WORLD, id=f"{side}_hand", spheres=spheres,
                       lines=[bones])


def _label_messages(labels: LabelSet) -> Iterator[tuple[int, int, str, Any]]:
    """``(log_time, order, topic, message)`` of the label topics, in time order."""
    rot = _rotations(labels)
    ts = labels.timestamps_ns
    if labels.has_head:
        p = labels.world_from_rig[labels.head_valid, :3, 3]
        path = LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=Pose(orientation=Quaternion(w=1.0)),
                             thickness=0.005, color=Color(r=0.9, g=0.9, b=0.9, a=1.0),
                             points=[Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in p])
        yield int(ts[0]), 0, TOPIC_PATH, SceneUpdate(entities=[SceneEntity(
            timestamp=_stamp(ts[0]), frame_id=WORLD, id="head_path", lines=[path])])
    for i, ns in enumerate(ts):
        ns = int(ns)
        tfs = []
        if labels.head_valid[i]:
            tfs.append(_transform(ns, HEAD_FRAME, labels.world_from_rig[i, :3, :3],
                                  labels.world_from_rig[i, :3, 3]))
        entities, deletions = [], []
        for side, h in labels.hands.items():
            if h.present[i]:
                tfs += [_transform(ns, joint_frame(side, j), rot[side][i, j], h.joints_world[i, j])
                        for j in range(21)]
                entities.append(_hand_entity(ns, side, h.joints_world[i]))
            else:
                deletions.append(SceneEntityDeletion(timestamp=_stamp(ns), id=f"{side}_hand",
                                                     type=SceneEntityDeletion.MATCHING_ID))
        yield ns, 1, TOPIC_TF, FrameTransforms(transforms=tfs)
        yield ns, 2, TOPIC_HANDS, SceneUpdate(deletions=deletions, entities=entities)


def _image_messages(labels: LabelSet, rec: RecordingInfo, every: int
                    ) -> Iterator[tuple[int, int, str, Any]]:
    m = rec.mid
    K = rec.intrinsic()
    P = np.hstack([K, np.zeros((3, 1))])
    index = {int(t): i for i, t in enumerate(labels.timestamps_ns)}
    for _seq, ns, fmt, data in rec.mid_images(every):
        yield ns, 3, TOPIC_CALIBRATION, CameraCalibration(
            timestamp=_stamp(ns), frame_id=HEAD_FRAME, width=m.width, height=m.height,
            distortion_model="kannala_brandt", D=[float(x) for x in m.k],
            K=[float(x) for x in K.ravel()], R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            P=[float(x) for x in P.ravel()])
        yield ns, 4, TOPIC_IMAGE, CompressedImage(timestamp=_stamp(ns), frame_id=HEAD_FRAME,
                                                  data=data, format=fmt)
        i = index.get(int(ns))
        points = []
        for side, h in labels.hands.items():
            if i is None or h.joints_mid is None or not h.present[i]:
                continue
            uv, ok = m.project(h.joints_mid[i])
            if not ok.all():
                continue
            pts = [Point2(x=float(u), y=float(v)) for u, v in uv]
            points.append(PointsAnnotation(timestamp=_stamp(ns), type=PointsAnnotation.POINTS,
                                           points=pts, outline_color=_color(side),
                                           fill_color=_color(side), thickness=4.0))
            points.append(PointsAnnotation(
                timestamp=_stamp(ns), type=PointsAnnotation.LINE_LIST,
                points=[pts[j] for bone in BONES for j in bone], outline_color=_color(side),
                thickness=2.0))
        yield ns, 5, TOPIC_ANNOTATIONS, ImageAnnotations(points=points)


def export_foxglove(labels: LabelSet, out: Path, recording: RecordingInfo | None = None,
                    image_every: int = 1) -> dict[str, Any]:
    """Write ``labels`` (and the MID images of ``recording``) as a Foxglove MCAP ``out``.

    Returns:
        A summary: frames, messages per topic, images.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    streams = [_label_messages(labels)]
    if recording is not None:
        streams.append(_image_messages(labels, recording, max(1, int(image_every))))
    counts: dict[str, int] = {}
    with open(out, "wb") as f, Writer(f) as w:
        w.add_metadata("megovista.labels", {
            "format": "megovista labels (DESIGN 4.4) for Foxglove",
            "qc_verdict": str((labels.qc or {}).get("verdict")), "files": ",".join(labels.files),
            "world_frame": "world: metric, z up (gravity -z); mid: the MID camera (OpenCV axes)"})
        for name, value in (("qc.json", labels.qc), ("manifest.json", labels.manifest)):
            if value is not None:
                w.add_attachment(0, int(labels.timestamps_ns[0]), name, "application/json",
                                 (json.dumps(value, indent=2) + "\n").encode())
        for ns, _order, topic, msg in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
            w.write_message(topic, msg, log_time=int(ns), publish_time=int(ns),
                            sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1
    return {"format": "foxglove-mcap", "frames": len(labels), "messages": counts,
            "images": counts.get(TOPIC_IMAGE, 0)}
