"""LeRobot-format dataset (codebase v2.1) of one labelled episode: Parquet frames + metadata.

Layout (what ``lerobot.datasets.LeRobotDataset`` reads)::

    OUT/meta/info.json              codebase_version v2.1, fps, features (dtype/shape/names), totals,
                                    data_path template, splits; no videos
    OUT/meta/episodes.jsonl         {"episode_index": 0, "tasks": [TASK], "length": T}
    OUT/meta/tasks.jsonl            {"task_index": 0, "task": TASK}
    OUT/meta/episodes_stats.jsonl   per-feature min/max/mean/std/count of episode 0
    OUT/data/chunk-000/episode_000000.parquet

One row per frame of the labels' timeline. Columns: LeRobot's ``timestamp`` (float32 seconds
from the first frame), ``frame_index``, ``episode_index``, ``index``, ``task_index``; then

- ``timestamp_ns`` (int64, the recording clock — exact, unlike float32 seconds);
- ``observation.head.pose`` (7: tx ty tz qx qy qz qw) ``world_from_rig``, metres, world z up;
  ``observation.head.valid`` (bool);
- per hand (``left``, ``right``): ``observation.{side}_wrist.pose`` (7) — the wrist joint's
  position from ``hands_world.csv`` and its rotation from MANO's ``global_orient`` (identity
  quaternion without ``hands_mano.npz``); ``observation.{side}_hand.joints`` (63: j0x…j20z, world,
  metres); ``observation.{side}_hand.present`` (bool); ``observation.{side}_hand.confidence``;
  ``mano.{side}.global_orient`` (3), ``.hand_pose`` (45), ``.betas`` (10), ``.transl`` (3) —
  exactly ``hands_mano.npz`` (world frame), when it exists;
- ``observation.state`` (21): head pose, left wrist pose, right wrist pose — the usual input
  of a policy.

Numbers are float32 as LeRobot stores them. Frames where a stream has no value (a hand not
present, no head pose) carry zeros (an identity quaternion for rotations) and their flag is
false: policies need finite numbers, so masking is the user's, by the flags.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from megovista_core.errors import InputError
from megovista_core.geometry.so3 import matrix_to_quat_wxyz, so3_exp
from megovista_core.labels.exports.labelset import SIDES, LabelSet
from megovista_core.labels.hands_table import JOINT_COLUMNS

CODEBASE_VERSION = "v2.1"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
CHUNKS_SIZE = 1000
POSE_NAMES = ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]
DEFAULT_TASK = "egocentric two-hand manipulation (MEgoVista labels)"
EPISODE_FILE = DATA_PATH.format(episode_chunk=0, episode_index=0)


def _pose7(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([t, q[:, 1:], q[:, :1]], axis=1)


def _identity_pose(T: int) -> np.ndarray:
    out = np.zeros((T, 7))
    out[:, 6] = 1.0
    return out


def frame_columns(labels: LabelSet) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
    """The feature columns (name -> (T, …) array) and their ``info.json`` entries."""
    T = len(labels)
    cols: dict[str, np.ndarray] = {}
    feats: dict[str, dict[str, Any]] = {}

    def add(name: str, value: np.ndarray, dtype: str, names: list[str] | None) -> None:
        v = np.asarray(value)
        cols[name] = v.astype(dtype)
        feats[name] = {"dtype": dtype, "shape": [1] if v.ndim == 1 else list(v.shape[1:]),
                       "names": names}

    add("timestamp_ns", labels.timestamps_ns, "int64", None)
    head = _pose7(labels.world_from_rig[:, :3, :3], labels.world_from_rig[:, :3, 3])
    head[~labels.head_valid] = _identity_pose(int((~labels.head_valid).sum()))
    add("observation.head.pose", head, "float32", POSE_NAMES)
    add("observation.head.valid", labels.head_valid, "bool", None)
    state = [head]
    for side in SIDES:
        h = labels.hands.get(side)
        m = labels.mano.get(side)
        present = h.present if h is not None else np.zeros(T, bool)
        wrist = _identity_pose(T)
        if h is not None:
            wrist[present, :3] = h.joints_world[present, 0]
        if m is not None:
            R = so3_exp(m.global_orient)
            q = matrix_to_quat_wxyz(R)
            ok = present & m.valid
            wrist[ok, 3:6], wrist[ok, 6] = q[ok, 1:], q[ok, 0]
        add(f"observation.{side}_wrist.pose", wrist, "float32", POSE_NAMES)
        state.append(wrist)
        if h is not None:
            joints = np.where(present[:, None, None], h.joints_world, 0.0).reshape(T, 63)
            add(f"observation.{side}_hand.joints", joints, "float32", list(JOINT_COLUMNS))
            add(f"observation.{side}_hand.present", present, "bool", None)
            add(f"observation.{side}_hand.confidence", h.confidence, "float32", None)
        if m is not None:
            add(f"mano.{side}.global_orient", m.global_orient, "float32", ["x", "y", "z"])
            add(f"mano.{side}.hand_pose", m.hand_pose, "float32",
                [f"j{j}_{a}" for j in range(1, 16) for a in "xyz"])
            add(f"mano.{side}.betas", np.broadcast_to(m.betas, (T, 10)), "float32",
                [f"beta{i}" for i in range(10)])
            add(f"mano.{side}.transl", m.transl, "float32", ["x", "y", "z"])
            add(f"mano.{side}.present", m.present & m.valid, "bool", None)
    add("observation.state", np.concatenate(state, axis=1), "float32",
        [f"head.{n}" for n in POSE_NAMES] + [f"{s}_wrist.{n}" for s in SIDES for n in POSE_NAMES])
    return cols, feats


def _stats(v: np.ndarray) -> dict[str, list]:
    a = np.asarray(v, np.float64).reshape(len(v), -1)
    return {"min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(),
            "std": a.std(0).tolist(), "count": [int(len(a))]}


def _arrow_column(pa: Any, v: np.ndarray) -> Any:
    types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
    t = types[v.dtype.name]
    if v.ndim == 1:
        return pa.array(v, type=t)
    flat = v.reshape(len(v), -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), type=t), flat.shape[1])


def export_lerobot(labels: LabelSet, out: Path, *, task: str = DEFAULT_TASK,
                   robot_type: str = "megovista_head_hands") -> dict[str, Any]:
    """Write ``labels`` as a one-episode LeRobot v2.1 dataset in the folder ``out``.

    Returns:
        A summary: frames, fps, features, files.

    Raises:
        InputError: ``out`` is a non-empty folder that is not an earlier LeRobot export.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (out / "meta" / "info.json").is_file():
            raise InputError(f"{out} exists and is not a LeRobot dataset; not overwriting it",
                             topic=str(out), rule="an empty folder, a new one, or an earlier export")
        shutil.rmtree(out)  # an earlier export of ours: replaced whole
    (out / "meta").mkdir(parents=True, exist_ok=True)
    T = len(labels)
    fps = labels.fps
    fps_value: float | int = int(round(fps)) if abs(fps - round(fps)) < 1e-3 else fps
    cols, feats = frame_columns(labels)
    base = {
        "timestamp": ((labels.timestamps_ns - labels.timestamps_ns[0]) * 1e-9).astype("float32"),
        "frame_index": np.arange(T, dtype=np.int64), "episode_index": np.zeros(T, np.int64),
        "index": np.arange(T, dtype=np.int64), "task_index": np.zeros(T, np.int64)}
    base_feats = {"timestamp": {"dtype": "float32", "shape": [1], "names": None},
                  **{k: {"dtype": "int64", "shape": [1], "names": None}
                     for k in ("frame_index", "episode_index", "index", "task_index")}}
    table = pa.table({k: _arrow_column(pa, v) for k, v in {**cols, **base}.items()})
    path = out / EPISODE_FILE
    path.parent.mkdir(parents=True)
    pq.write_table(table, path)
    features = {**feats, **base_feats}
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": 1, "total_frames": T, "total_tasks": 1, "total_videos": 0,
        "total_chunks": 1, "chunks_size": CHUNKS_SIZE, "fps": fps_value,
        "splits": {"train": "0:1"}, "data_path": DATA_PATH, "video_path": None,
        "features": features,
        "megovista": {"world_frame": "metric, z up (gravity -z), origin at the first frame",
                      "quaternion_order": "qx qy qz qw (scalar last)",
                      "source_files": labels.files,
                      "qc_verdict": (labels.qc or {}).get("verdict"),
                      "hand_model": ((labels.manifest or {}).get("stages", {}).get("mano", {})
                                     .get("summary") or {}).get("model")},
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    (out / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    (out / "meta" / "episodes.jsonl").write_text(
        json.dumps({"episode_index": 0, "tasks": [task], "length": T}) + "\n")
    stats = {k: _stats(v) for k, v in {**cols, **base}.items()}
    (out / "meta" / "episodes_stats.jsonl").write_text(
        json.dumps({"episode_index": 0, "stats": stats}) + "\n")
    return {"format": "lerobot", "frames": T, "fps": fps_value, "features": sorted(features),
            "files": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())}
