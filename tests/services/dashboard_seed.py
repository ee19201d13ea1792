"""An episode with the core's head, mano and qc artifacts, for the dashboard's tests.

The service's test graph has no head or hand stages, so its episodes have nothing to plot. This
builds the artifacts of the core's ``head`` and ``mano`` stages from a simulated episode's
ground truth (``truth/world_from_rig.tum``, ``truth/hands_world.csv``), with faults a reviewer
should see — a frozen stretch of the left hand, an optimiser-residual spike on the right hand,
frames without a confident observation — then runs the core's real ``qc`` stage on them, and
writes the episode into a service's database and object store as if the fleet had processed
it (``Episode``, ``StageRun`` rows with artifact keys, ``QcResult``, events).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

from megovista_core.labels.hands_table import HandTrack, read_hands_csv, write_hands_csv
from megovista_core.labels.trajectory import read_tum, write_tum
from megovista_core.qc.gates import QcParams
from megovista_core.qc.stage import QcStageParams, run as run_qc
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs
from services.db import Database
from services.models import Episode, Event, QcResult, StageRun, new_id
from services.storage import ObjectStore, keys

PLAN = ["ingest", "head", "detect", "depth", "mano", "qc"]
WALL_S = {"ingest": 0.4, "head": 21.5, "detect": 3.2, "depth": 8.8, "mano": 12.1, "qc": 0.6}
FROZEN = (8, 19)  # left-hand frames held still (inclusive)
SPIKE = 14  # right-hand frame with a residual spike
UNOBSERVED = {"left": (22, 29), "right": (0, 3)}  # frames without a confident observation


def build_artifacts(sim_dir: Path, out: Path) -> dict[str, Path]:
    """The head, mano and qc stage folders of the simulated episode ``sim_dir``, under ``out``."""
    out = Path(out)
    head, mano, qc = out / "head", out / "mano", out / "qc"
    for d in (head, mano, qc):
        d.mkdir(parents=True, exist_ok=True)
    recording = Path(sim_dir) / "recording.mcap"
    with Recording(recording) as rec:
        ts = rec.frame_timestamps_ns
        model = rec.calibration.mid.model
    traj = read_tum(Path(sim_dir) / "truth" / "world_from_rig.tum")
    assert np.array_equal(traj.timestamps_ns, ts), "truth and recording frames disagree"
    write_tum(head / "head_trajectory.tum", traj)
    (head / "head.json").write_text(json.dumps({"seed_scale": 1.0041, "seed_scale_sigma": 0.0021,
                                                "interpolated_frames": [27, 28, 29]}, indent=2))
    world = read_hands_csv(Path(sim_dir) / "truth" / "hands_world.csv")
    left = world["left"]
    a, b = FROZEN
    # frozen fingers: the hand's pose relative to the wrist held, the wrist moving on
    rel = left.joints[a] - left.joints[a, :1]
    left.joints[a:b + 1] = left.joints[a:b + 1, :1] + rel[None]
    mid = {}
    for side, h in world.items():
        j_mid = np.einsum("nji,nkj->nki", traj.R, h.joints - traj.t[:, None, :])
        mid[side] = HandTrack(h.timestamps_ns, h.present, j_mid, h.confidence)
    write_hands_csv(mano / "hands_world.csv", world)
    write_hands_csv(mano / "hands_mid.csv", mid)
    rng = np.random.default_rng(7)
    arrays: dict[str, np.ndarray] = {"timestamps_ns": ts, "has_head_pose": np.ones(len(ts), bool)}
    for side, h in mid.items():
        observed = h.present.copy()
        lo, hi = UNOBSERVED[side]
        observed[lo:hi + 1] = False
        residual = rng.uniform(0.8, 1.2, len(ts))
        if side == "right":
            residual[SPIKE] = 25.0
        uv, ok = model.project(h.joints)
        kp = np.where((observed & ok.all(axis=1))[:, None, None], uv, np.nan).astype(np.float32)
        arrays.update({f"{side}_observed": observed, f"{side}_residual": residual, f"{side}_keypoints": kp})
    np.savez(mano / "qc_inputs.npz", **arrays)
    # The stage's summary: QC lists what its segment step held back (nothing here).
    (mano / "mano.json").write_text(json.dumps({"convergence": {"segments": []}}) + "\n")
    shutil.copyfile(Path(sim_dir) / "truth" / "hands_mano.npz", mano / "hands_mano.npz")  # the label format
    # the gates fail rather than mask here: the review pages show failing gates (masked
    # segments are seeded separately, see seed_episode)
    params = QcStageParams(gates=QcParams(frozen_window_s=0.25, mask_hand_gates=False))
    run_qc(params, StageInputs(recording, {"head": head, "mano": mano}), qc, lambda f, m="": None)
    return {"head": head, "mano": mano, "qc": qc}


def seed_episode(db: Database, store: ObjectStore, project: str, recording: Path,
                 folders: dict[str, Path], name: str = "sim-review",
                 masked: list[dict] | None = None) -> str:
    """Write an episode processed by the core's stages into ``db`` and ``store``; its id.

    Its plan (:data:`PLAN`) is not the test graph's, so a deployment on the test graph shows
    it but does not drive it (an override answers 409). ``masked`` segments, when given, are
    added to its ``qc.json``.
    """
    eid = new_id()
    data = Path(recording).read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    store.put_bytes(keys.recording_key(eid), data)
    qc_doc = json.loads((folders["qc"] / "qc.json").read_text())
    if masked:
        qc_doc["masked"] = masked
    now = dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)
    t0 = now - dt.timedelta(seconds=sum(WALL_S.values()) + 5)
    verdict = qc_doc["verdict"]
    state = "published" if verdict == "pass" else "qc_failed"
    with db.session() as s:
        s.add(Episode(id=eid, project=project, name=name, state=state, sha256=sha, size_bytes=len(data),
                      expected_sha256=sha, expected_size=len(data), recording_key=keys.recording_key(eid),
                      plan=PLAN, params={}, inputs={}, meta={"source": "simulator"}, created_at=t0,
                      committed_at=t0, started_at=t0 + dt.timedelta(seconds=1), finished_at=now))
        s.flush()
        t = t0 + dt.timedelta(seconds=1)
        for stage in PLAN:
            h = hashlib.sha256(f"{eid}/{stage}".encode()).hexdigest()
            prefix = keys.artifact_prefix(eid, stage, h)
            if stage in folders:
                for p in sorted(folders[stage].iterdir()):
                    if p.is_file():
                        body = json.dumps(qc_doc, indent=2).encode() if p.name == "qc.json" else p.read_bytes()
                        store.put_bytes(prefix + p.name, body)
            store.put_bytes(prefix + "manifest.json", json.dumps({"stage": stage}).encode())
            wall = WALL_S[stage]
            s.add(StageRun(episode_id=eid, stage=stage, status="succeeded", attempt=1, input_hash=h,
                           artifact_key=prefix, lease_owner="sim-worker:1", dispatched_at=t, started_at=t,
                           heartbeat_at=t + dt.timedelta(seconds=wall),
                           finished_at=t + dt.timedelta(seconds=wall), progress=100.0, message="done",
                           wall_time_s=wall, peak_rss_bytes=200 << 20, summary={}))
            t += dt.timedelta(seconds=wall)
        gates = qc_doc["gates"]
        scale = next((g["value"] for g in gates if "scale" in g["name"] and isinstance(g["value"], (int, float))),
                     None)
        s.add(QcResult(episode_id=eid, verdict=verdict, gates=gates,
                       failing_gates=[g["name"] for g in gates if not g["passed"]], fitted_scale=scale,
                       created_at=now))
        for kind, at in (("state:queued", t0), ("state:running", t0 + dt.timedelta(seconds=1)),
                         (f"state:{state}", now)):
            s.add(Event(episode_id=eid, project=project, at=at, kind=kind))
    return eid

