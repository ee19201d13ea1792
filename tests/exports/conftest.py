"""Label folders for the export tests: a small synthetic one written with the library's own
writers (exact and fast), and one made from the tiny simulated episode's truth (for images)."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from megovista_core.geometry.so3 import so3_exp
from megovista_core.labels.hands_table import HandTrack, read_hands_csv, write_hands_csv
from megovista_core.labels.npz import save_npz
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum
from megovista_core.mano.layer import builtin_hand_layer

T_FRAMES = 12
FPS = 30.0
LEFT_ABSENT = (3, 4, 5)


@dataclass
class Synthetic:
    """A label folder and the exact arrays written into it."""

    folder: Path
    ts: np.ndarray                  # (T,) ns
    world_from_rig: np.ndarray      # (T, 4, 4)
    joints: dict[str, np.ndarray]   # side -> (T, 21, 3) world
    present: dict[str, np.ndarray]  # side -> (T,)
    confidence: dict[str, np.ndarray]
    mano: dict[str, np.ndarray]     # the npz's arrays
    qc: dict


def write_label_folder(folder: Path, ts: np.ndarray, world_from_rig: np.ndarray,
                       joints: dict[str, np.ndarray], present: dict[str, np.ndarray],
                       confidence: dict[str, np.ndarray], mano: dict[str, np.ndarray] | None,
                       qc: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_tum(folder / "head_trajectory.tum",
              PoseTrajectory(ts, world_from_rig[:, :3, :3], world_from_rig[:, :3, 3]))
    rig_from_world = np.linalg.inv(world_from_rig)
    world = {s: HandTrack(ts, present[s], np.where(present[s][:, None, None], joints[s], np.nan),
                          np.where(present[s], confidence[s], 0.0)) for s in joints}
    mid = {s: HandTrack(ts, present[s],
                        np.where(present[s][:, None, None],
                                 np.einsum("tij,tkj->tki", rig_from_world[:, :3, :3], joints[s])
                                 + rig_from_world[:, None, :3, 3], np.nan),
                        np.where(present[s], confidence[s], 0.0)) for s in joints}
    write_hands_csv(folder / "hands_world.csv", world)
    write_hands_csv(folder / "hands_mid.csv", mid)
    if mano is not None:
        save_npz(folder / "hands_mano.npz", **mano)
    (folder / "qc.json").write_text(json.dumps(qc, indent=2) + "\n")
    (folder / "manifest.json").write_text(json.dumps(
        {"software": {"name": "megovista", "version": "test"},
         "stages": {"mano": {"summary": {"model": "builtin-skeleton"}}}}) + "\n")


@pytest.fixture(scope="session")
def synthetic_labels(tmp_path_factory: pytest.TempPathFactory) -> Synthetic:
    """12 frames at 30 fps; the hands' joints are the built-in skeleton's forward kinematics of
    the MANO parameters written beside them; the left hand is absent in frames 3–5."""
    rng = np.random.default_rng(17)
    T = T_FRAMES
    ts = 1_000_000_000 + np.round(np.arange(T) * 1e9 / FPS).astype(np.int64)
    W = np.tile(np.eye(4), (T, 1, 1))
    W[:, :3, :3] = so3_exp(rng.normal(0, 0.4, (T, 3)))
    W[:, :3, 3] = rng.normal(0, 0.5, (T, 3)) + [0, 0, 1.6]
    # TUM keeps 9 decimals: round so that what the files hold is exactly these numbers
    W[:, :3, 3] = np.round(W[:, :3, 3], 9)
    joints, present, conf, mano = {}, {}, {}, {"timestamps_ns": ts}
    for side in ("left", "right"):
        go = rng.normal(0, 1.0, (T, 3))
        hp = rng.normal(0, 0.25, (T, 45))
        betas = rng.normal(0, 0.5, 10)
        transl = rng.normal(0, 0.2, (T, 3)) + [0.1 if side == "right" else -0.1, 0.3, 1.2]
        j = builtin_hand_layer(side).joints_numpy(go, hp, betas, transl)
        joints[side] = np.round(j, 6)  # the CSV's precision
        p = np.ones(T, bool)
        if side == "left":
            p[list(LEFT_ABSENT)] = False
        present[side] = p
        conf[side] = np.round(rng.uniform(0.5, 1.0, T), 4)
        mano.update({f"{side}_global_orient": go, f"{side}_hand_pose": hp, f"{side}_betas": betas,
                     f"{side}_transl": transl, f"{side}_present": p})
    qc = {"verdict": "pass", "gates": [{"name": "coverage", "value": 1.0, "threshold": 0.5,
                                        "passed": True, "detail": "synthetic"}]}
    folder = tmp_path_factory.mktemp("synthetic_labels") / "labels"
    write_label_folder(folder, ts, W, joints, present, conf, mano, qc)
    return Synthetic(folder, ts, W, joints, present, conf, mano, qc)


@pytest.fixture(scope="session")
def tiny_labels(tiny_episode: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A label folder from the tiny episode's truth (every rig frame of its recording)."""
    truth = tiny_episode / "truth"
    head = read_tum(truth / "world_from_rig.tum")
    hands = read_hands_csv(truth / "hands_world.csv")
    with np.load(truth / "hands_mano.npz") as z:
        mano = {k: z[k] for k in z.files}
    folder = tmp_path_factory.mktemp("tiny_labels") / "labels"
    write_label_folder(folder, head.timestamps_ns, head.matrices(),
                       {s: h.joints for s, h in hands.items()},
                       {s: h.present for s, h in hands.items()},
                       {s: np.ones(len(h)) for s, h in hands.items()}, mano,
                       {"verdict": "pass", "gates": []})
    shutil.copy(truth / "hands_mano.npz", folder / "hands_mano.npz")
    return folder
