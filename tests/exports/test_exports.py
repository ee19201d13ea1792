"""Every export read back with its format's own library and compared to the labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.errors import InputError
from megovista_core.geometry.so3 import matrix_to_quat_wxyz, quat_wxyz_to_matrix, so3_exp
from megovista_core.labels.exports import FORMATS, export_labels, load_labels
from megovista_core.labels.exports.kinematics import (BONES, EGODEX_JOINT_NAMES, JOINT_NAMES,
                                                      egodex_name, joint_rotations)
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.mano.skeleton import OPENPOSE_PARENTS
from megovista_core.recording.reader import Recording

from .conftest import LEFT_ABSENT, T_FRAMES, Synthetic

F32 = 2e-6  # float32 storage, relative to magnitudes of a few metres


def _q_same(qa: np.ndarray, qb: np.ndarray, atol: float) -> bool:
    """Quaternions equal up to sign."""
    qa, qb = np.asarray(qa), np.asarray(qb)
    d = np.minimum(np.abs(qa - qb).max(-1), np.abs(qa + qb).max(-1))
    return bool((d < atol).all())


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


# ------------------------------------------------------------------------------ the label set
def test_label_set_aligns_the_files(synthetic_labels: Synthetic) -> None:
    ls = load_labels(synthetic_labels.folder)
    assert np.array_equal(ls.timestamps_ns, synthetic_labels.ts) and ls.fps == pytest.approx(30.0)
    assert ls.head_valid.all()
    assert np.abs(ls.world_from_rig - synthetic_labels.world_from_rig).max() < 1e-9
    left = ls.hands["left"]
    assert not left.present[list(LEFT_ABSENT)].any() and left.present.sum() == T_FRAMES - 3
    assert np.isnan(left.joints_world[3]).all()
    ok = left.present
    assert np.abs(left.joints_world[ok] - synthetic_labels.joints["left"][ok]).max() < 1e-9
    assert set(ls.files) >= {"head_trajectory.tum", "hands_world.csv", "hands_mano.npz", "qc.json"}


def test_joint_rotations_carry_the_rest_bones_onto_the_world_bones(synthetic_labels: Synthetic) -> None:
    """G_R[parent] · (rest child − rest parent) = the labelled world bone, for every bone."""
    for side in ("left", "right"):
        m = synthetic_labels.mano
        G = joint_rotations(m[f"{side}_global_orient"], m[f"{side}_hand_pose"])
        rest = builtin_hand_layer(side).joints_numpy(np.zeros((1, 3)), np.zeros((1, 45)),
                                                     m[f"{side}_betas"])[0]
        J = synthetic_labels.joints[side]
        for j, p in enumerate(OPENPOSE_PARENTS):
            if p >= 0:
                world = np.einsum("tij,j->ti", G[:, p], rest[j] - rest[p])
                assert np.abs(world - (J[:, j] - J[:, p])).max() < 2e-6, (side, j)


def test_a_folder_without_head_or_hands_is_refused(tmp_path: Path) -> None:
    (tmp_path / "qc.json").write_text("{}")
    with pytest.raises(InputError) as e:
        load_labels(tmp_path)
    assert e.value.field == "head_trajectory.tum"
    with pytest.raises(InputError):
        export_labels("nope", tmp_path, tmp_path / "x")


# ------------------------------------------------------------------------------------ LeRobot
def test_lerobot_round_trip(synthetic_labels: Synthetic, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    s = synthetic_labels
    out = tmp_path / "ds"
    summary = export_labels("lerobot", s.folder, out, task="pick things up")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 30
    assert info["total_episodes"] == 1 and info["total_frames"] == T_FRAMES == summary["frames"]
    path = out / info["data_path"].format(episode_chunk=0, episode_index=0)
    assert path == out / "data" / "chunk-000" / "episode_000000.parquet"
    table = pq.read_table(path)
    assert table.num_rows == T_FRAMES
    # every feature of info.json is a column of its shape and dtype, and nothing else is
    assert set(table.column_names) == set(info["features"])
    for name, ft in info["features"].items():
        col = np.asarray(table.column(name).to_pylist())
        assert col.shape == ((T_FRAMES,) if ft["shape"] == [1] else (T_FRAMES, *ft["shape"])), name
        if ft["names"] is not None:
            assert len(ft["names"]) == int(np.prod(ft["shape"])), name
    col = {n: np.asarray(table.column(n).to_pylist()) for n in table.column_names}
    assert np.array_equal(col["frame_index"], np.arange(T_FRAMES))
    assert np.array_equal(col["index"], np.arange(T_FRAMES))
    assert (col["episode_index"] == 0).all() and (col["task_index"] == 0).all()
    assert np.array_equal(col["timestamp_ns"], s.ts)
    assert np.allclose(col["timestamp"], (s.ts - s.ts[0]) * 1e-9, atol=1e-6)
    # the head and the wrists
    W = s.world_from_rig
    assert np.allclose(col["observation.head.pose"][:, :3], W[:, :3, 3], atol=F32)
    assert _q_same(col["observation.head.pose"][:, 3:], _xyzw(W[:, :3, :3]), 1e-6)
    for side in ("left", "right"):
        p = s.present[side]
        wrist = col[f"observation.{side}_wrist.pose"]
        assert np.allclose(wrist[p, :3], s.joints[side][p, 0], atol=F32)
        R = so3_exp(s.mano[f"{side}_global_orient"])
        assert _q_same(wrist[p, 3:], _xyzw(R)[p], 1e-6)
        assert np.array_equal(col[f"observation.{side}_hand.present"], p)
        joints = col[f"observation.{side}_hand.joints"].reshape(T_FRAMES, 21, 3)
        assert np.allclose(joints[p], s.joints[side][p], atol=F32)
        assert (joints[~p] == 0).all() and (wrist[~p] == [0, 0, 0, 0, 0, 0, 1]).all()
        assert np.allclose(col[f"observation.{side}_hand.confidence"][p], s.confidence[side][p],
                           atol=1e-6)
        for key in ("global_orient", "hand_pose", "transl"):
            assert np.allclose(col[f"mano.{side}.{key}"], s.mano[f"{side}_{key}"], atol=F32), key
        assert np.allclose(col[f"mano.{side}.betas"], s.mano[f"{side}_betas"][None], atol=F32)
    state = col["observation.state"]
    assert state.shape == (T_FRAMES, 21)
    assert np.array_equal(state[:, 7:14], col["observation.left_wrist.pose"])
    # meta files
    assert [json.loads(x) for x in (out / "meta" / "tasks.jsonl").read_text().splitlines()] == \
        [{"task_index": 0, "task": "pick things up"}]
    eps = [json.loads(x) for x in (out / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert eps == [{"episode_index": 0, "tasks": ["pick things up"], "length": T_FRAMES}]
    stats = json.loads((out / "meta" / "episodes_stats.jsonl").read_text())["stats"]
    assert np.allclose(stats["observation.head.pose"]["mean"], col["observation.head.pose"].mean(0),
                       atol=1e-6)
    assert stats["index"]["count"] == [T_FRAMES]
    export_labels("lerobot", s.folder, out)  # an earlier export is replaced
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(InputError):
        export_labels("lerobot", s.folder, tmp_path / "other")
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------------------------- EgoDex HDF5
def test_egodex_hdf5_round_trip(synthetic_labels: Synthetic, tmp_path: Path) -> None:
    import h5py

    s = synthetic_labels
    out = tmp_path / "episode.hdf5"
    summary = export_labels("egodex-hdf5", s.folder, out)
    assert summary["joint_rotations"] == {"left": "mano_forward_kinematics",
                                          "right": "mano_forward_kinematics"}
    with h5py.File(out, "r") as f:
        cam = f["transforms/camera"][()]
        assert cam.shape == (T_FRAMES, 4, 4) and np.abs(cam - s.world_from_rig).max() < 1e-9
        assert np.array_equal(f["timestamps_ns"][()], s.ts)
        assert "intrinsic" not in f["camera"]  # no recording given
        names = set(f["transforms"].keys())
        assert names == {"camera"} | {egodex_name(side, j) for side in ("left", "right")
                                      for j in range(21)}
        assert {"leftHand", "rightIndexFingerTip", "leftThumbKnuckle"} <= names
        for side in ("left", "right"):
            p = s.present[side]
            X = np.stack([f[f"transforms/{side}{n}"][()] for n in EGODEX_JOINT_NAMES], 1)
            c = np.stack([f[f"confidences/{side}{n}"][()] for n in EGODEX_JOINT_NAMES], 1)
            assert X.shape == (T_FRAMES, 21, 4, 4) and c.shape == (T_FRAMES, 21)
            assert np.abs(X[p, :, :3, 3] - s.joints[side][p]).max() < 1e-9
            assert np.allclose(c[p], s.confidence[side][p, None], atol=1e-6)
            assert np.isnan(X[~p]).all() and (c[~p] == 0).all()
            # the wrist's rotation is MANO's global_orient; every rotation is orthonormal
            R = X[p, :, :3, :3]
            assert np.abs(R[:, 0] - so3_exp(s.mano[f"{side}_global_orient"])[p]).max() < 1e-12
            assert np.abs(np.einsum("tjik,tjil->tjkl", R, R) - np.eye(3)).max() < 1e-12
            assert (X[p, :, 3] == [0, 0, 0, 1]).all()
            # rotations and translations agree: the parent's frame carries the rest bone
            rest = builtin_hand_layer(side).joints_numpy(np.zeros((1, 3)), np.zeros((1, 45)),
                                                         s.mano[f"{side}_betas"])[0]
            for par, j in BONES:
                bone = X[p, j, :3, 3] - X[p, par, :3, 3]
                assert np.abs(np.einsum("tij,j->ti", X[p, par, :3, :3], rest[j] - rest[par])
                              - bone).max() < 2e-6
        assert json.loads(f.attrs["joint_map"])["index_tip"] == "IndexFingerTip"
        assert "z up" in f.attrs["world_frame"]


def test_egodex_without_mano_says_rotations_are_identity(synthetic_labels: Synthetic,
                                                         tmp_path: Path) -> None:
    import shutil

    import h5py

    folder = tmp_path / "labels"
    shutil.copytree(synthetic_labels.folder, folder)
    (folder / "hands_mano.npz").unlink()
    export_labels("egodex-hdf5", folder, tmp_path / "e.hdf5")
    with h5py.File(tmp_path / "e.hdf5", "r") as f:
        assert "identity" in json.loads(f.attrs["joint_rotations"])["right"]
        assert (f["transforms/rightIndexFingerTip"][()][:, :3, :3] == np.eye(3)).all()


@pytest.mark.slow
def test_egodex_with_the_recording_has_intrinsics(tiny_episode: Path, tiny_labels: Path,
                                                  tmp_path: Path) -> None:
    import h5py

    rec = tiny_episode / "recording.mcap"
    export_labels("egodex-hdf5", tiny_labels, tmp_path / "e.hdf5", recording=rec)
    with Recording(rec) as r:
        mid = r.calibration.mid.model
    with h5py.File(tmp_path / "e.hdf5", "r") as f:
        K = f["camera/intrinsic"][()]
        assert K.shape == (3, 3) and (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == (mid.fx, mid.fy, mid.cx, mid.cy)
        assert np.array_equal(f["camera/kb4_distortion"][()], mid.k)


# -------------------------------------------------------------------------------- Foxglove MCAP
def _foxglove_messages(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, proto in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message, proto))
    return out


def test_foxglove_mcap_round_trip(synthetic_labels: Synthetic, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    s = synthetic_labels
    out = tmp_path / "review.mcap"
    export_labels("foxglove-mcap", s.folder, out)
    msgs = _foxglove_messages(out)
    assert {t: {m[0] for m in v} for t, v in msgs.items()} == {
        "/tf": {"foxglove.FrameTransforms"}, "/hands": {"foxglove.SceneUpdate"},
        "/head/path": {"foxglove.SceneUpdate"}}
    assert len(msgs["/tf"]) == len(msgs["/hands"]) == T_FRAMES
    for i, (_, message, tfs) in enumerate(msgs["/tf"]):
        assert message.log_time == s.ts[i]
        by_child = {t.child_frame_id: t for t in tfs.transforms}
        head = by_child["mid"]
        assert head.parent_frame_id == "world"
        assert head.timestamp.seconds * 10**9 + head.timestamp.nanos == s.ts[i]
        t = np.array([head.translation.x, head.translation.y, head.translation.z])
        q = np.array([head.rotation.w, head.rotation.x, head.rotation.y, head.rotation.z])
        assert np.abs(t - s.world_from_rig[i, :3, 3]).max() < 1e-9
        assert np.abs(quat_wxyz_to_matrix(q) - s.world_from_rig[i, :3, :3]).max() < 1e-9
        for side in ("left", "right"):
            names = [f"{side}_{n}" for n in JOINT_NAMES]
            if not s.present[side][i]:
                assert not set(names) & set(by_child)
                continue
            G = joint_rotations(s.mano[f"{side}_global_orient"][i:i + 1],
                                s.mano[f"{side}_hand_pose"][i:i + 1])[0]
            for j, name in enumerate(names):
                tj = by_child[name]
                p = np.array([tj.translation.x, tj.translation.y, tj.translation.z])
                qj = np.array([tj.rotation.w, tj.rotation.x, tj.rotation.y, tj.rotation.z])
                assert np.abs(p - s.joints[side][i, j]).max() < 1e-9
                assert np.abs(quat_wxyz_to_matrix(qj) - G[j]).max() < 1e-9
    for i, (_, _, upd) in enumerate(msgs["/hands"]):
        ents = {e.id: e for e in upd.entities}
        dels = {d.id for d in upd.deletions}
        for side in ("left", "right"):
            if s.present[side][i]:
                e = ents[f"{side}_hand"]
                assert e.frame_id == "world" and len(e.spheres) == 21
                pos = np.array([[sp.pose.position.x, sp.pose.position.y, sp.pose.position.z]
                                for sp in e.spheres])
                assert np.abs(pos - s.joints[side][i]).max() < 1e-9
                assert len(e.lines[0].points) == 2 * len(BONES)
            else:
                assert f"{side}_hand" in dels and f"{side}_hand" not in ents
    path = msgs["/head/path"][0][2].entities[0].lines[0].points
    assert np.abs(np.array([[p.x, p.y, p.z] for p in path]) - s.world_from_rig[:, :3, 3]).max() < 1e-9
    with open(out, "rb") as f:
        reader = make_reader(f)
        att = {a.name: a for a in reader.iter_attachments()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert json.loads(att["qc.json"].data) == s.qc
    assert meta["megovista.labels"]["qc_verdict"] == "pass"


@pytest.mark.slow
def test_foxglove_mcap_with_the_mid_images(tiny_episode: Path, tiny_labels: Path,
                                           tmp_path: Path) -> None:
    rec = tiny_episode / "recording.mcap"
    out = tmp_path / "review.mcap"
    assert main(["export", "foxglove-mcap", str(tiny_labels), str(out), "--recording", str(rec)]) == 0
    msgs = _foxglove_messages(out)
    with Recording(rec) as r:
        frames = list(r.iter_frames(cameras=["mid"]))
        mid = r.calibration.mid.model
    images = msgs["/cam/mid"]
    assert len(images) == len(frames) == len(msgs["/cam/mid/calibration"]) > 0
    for (_, message, img), fr in zip(images, frames):
        assert message.log_time == fr.timestamp_ns and img.frame_id == "mid"
        assert img.data == fr.encoded("mid") and img.format == fr.image_format("mid")
    cal = msgs["/cam/mid/calibration"][0][2]
    assert cal.distortion_model == "kannala_brandt" and list(cal.D) == list(mid.k)
    assert (cal.width, cal.height, cal.K[0], cal.K[2]) == (mid.width, mid.height, mid.fx, mid.cx)
    # the annotations are hands_mid.csv through the KB4 model
    ls = load_labels(tiny_labels)
    idx = {int(t): i for i, t in enumerate(ls.timestamps_ns)}
    checked = 0
    for _, message, ann in msgs["/cam/mid/hands"]:
        i = idx[message.log_time]
        for pa in ann.points:
            if pa.type != pa.POINTS:
                continue
            uv = np.array([[p.x, p.y] for p in pa.points])
            want = [mid.project(ls.hands[s].joints_mid[i])[0] for s in ls.hands if ls.hands[s].present[i]]
            assert any(np.abs(uv - w).max() < 1e-9 for w in want)
            checked += 1
    assert checked > 0


# ------------------------------------------------------------------------------------- Rerun
def _rrd_rows(path: Path) -> dict[str, list[dict]]:
    """entity path -> rows (column name -> value) of an .rrd file, read with rerun's reader."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        cols = {}
        for n in batch.schema.names:
            c = batch.column(n)
            if pa.types.is_duration(c.type) or pa.types.is_timestamp(c.type):
                c = c.cast(pa.int64())  # to_pylist would round to microseconds
            cols[n] = c.to_pylist()
        for r in range(batch.num_rows):
            rows.setdefault(chunk.entity_path, []).append({n: v[r] for n, v in cols.items()})
    return rows


def _by_frame(rows: list[dict], column: str) -> dict[int, object]:
    return {r["frame"]: r[column] for r in rows if r.get(column) is not None and "frame" in r}


def test_rerun_rrd_round_trip(synthetic_labels: Synthetic, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    s = synthetic_labels
    out = tmp_path / "labels.rrd"
    summary = export_labels("rerun", s.folder, out)
    assert summary["frames"] == T_FRAMES
    rows = _rrd_rows(out)
    head = rows["/world/head"]
    tr = _by_frame(head, "Transform3D:translation")
    qs = _by_frame(head, "Transform3D:quaternion")
    assert sorted(tr) == list(range(T_FRAMES))
    for i in range(T_FRAMES):
        assert np.abs(np.array(tr[i]).reshape(3) - s.world_from_rig[i, :3, 3]).max() < F32
        q = np.array(qs[i]).reshape(4)
        assert _q_same(q, _xyzw(s.world_from_rig[i, :3, :3]), 1e-6)
    times = {r["frame"]: r["capture_time"] for r in head if "frame" in r}
    assert [times[i] for i in range(T_FRAMES)] == s.ts.tolist()
    for side in ("left", "right"):
        pts = _by_frame(rows[f"/world/hands/{side}/joints"], "Points3D:positions")
        p = s.present[side]
        assert sorted(pts) == [i for i in range(T_FRAMES) if p[i]]
        for i, v in pts.items():
            assert np.abs(np.array(v) - s.joints[side][i]).max() < F32
        mano = rows[f"/world/hands/{side}/mano"]
        go = {r["frame"]: r for r in mano if "frame" in r}
        for i in range(T_FRAMES):
            cols = {k.split(":")[-1]: v for k, v in go[i].items()}
            assert np.allclose(np.array(cols["global_orient"], float).reshape(-1),
                               s.mano[f"{side}_global_orient"][i], atol=1e-12)
            assert np.allclose(np.array(cols["hand_pose"], float).reshape(-1),
                               s.mano[f"{side}_hand_pose"][i], atol=1e-12)
            assert bool(np.array(cols["present"]).reshape(-1)[0]) == bool(p[i])
        static = [r for r in mano if "frame" not in r]
        betas = next(v for r in static for k, v in r.items() if k.endswith("betas") and v is not None)
        assert np.allclose(np.array(betas, float).reshape(-1), s.mano[f"{side}_betas"], atol=1e-12)
    assert "/qc" in rows and "/world/head_path" in rows


@pytest.mark.slow
def test_rerun_rrd_with_the_mid_images(tiny_episode: Path, tiny_labels: Path, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rec = tiny_episode / "recording.mcap"
    out = tmp_path / "labels.rrd"
    summary = export_labels("rerun", tiny_labels, out, recording=rec, image_every=2)
    with Recording(rec) as r:
        frames = [f for f in r.iter_frames(cameras=["mid"]) if f.sequence % 2 == 0]
    assert summary["images"] == len(frames) > 0
    rows = _rrd_rows(out)
    blobs = _by_frame(rows["/mid/image"], "EncodedImage:blob")
    assert len(blobs) == len(frames)
    for i, fr in enumerate(frames):
        assert bytes(np.array(blobs[fr.sequence], np.uint8).reshape(-1)) == fr.encoded("mid")
    assert "/mid/hands/left" in rows or "/mid/hands/right" in rows


def test_every_format_has_a_command(synthetic_labels: Synthetic, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    for name, fmt in FORMATS.items():
        out = tmp_path / f"x{fmt.suffix}"
        assert main(["export", name, str(synthetic_labels.folder), str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["frames"] == T_FRAMES
        assert out.is_dir() if fmt.target == "dir" else out.is_file()
    assert main(["export", "lerobot", str(tmp_path / "none"), str(tmp_path / "y")]) == 2
    assert "not a label folder" in capsys.readouterr().err
    assert main(["export", "lerobot", str(synthetic_labels.folder), str(tmp_path / "z"),
                 "--recording", str(tmp_path / "r.mcap")]) == 2
