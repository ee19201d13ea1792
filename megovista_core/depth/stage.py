"""The ``depth`` stage: wrist range of every tracked hand in every frame, dense keyframes.

Reads the recording and the detect stage's ``tracks.jsonl``; writes (DESIGN 4.4)

    hands.csv              timestamp,track,u,v,range_m,confidence,valid_fraction — one row per
                           tracked hand (wearer's and others') and frame: the range from MID's
                           centre along the ray of the wrist keypoint's MID pixel (u, v), a
                           robust estimate over the wrist's neighbourhood; NaN range and 0
                           confidence where nothing is trustworthy
    keyframes/{seq}.npz    ``range`` (H×W float16 metres, NaN invalid), ``confidence`` (H×W
                           uint8) on the MID grid, and ``timestamp_ns``, one per
                           ``keyframe_interval_s``

Run it with ``megovista process REC OUT --stages depth`` (``--stereo-onnx FILE`` for a
FoundationStereo export).
"""

from __future__ import annotations

import csv
import math
import time
from collections import Counter
from pathlib import Path

import numpy as np

from megovista_core.depth.config import DepthParams, DepthRig
from megovista_core.depth.dense import dense_depth
from megovista_core.depth.roi import RoiDepth, RoiRequest, roi_depth
from megovista_core.detect.detections import TRACKS_FILE, read_tracks, tracks_by_timestamp
from megovista_core.errors import InputError, QualityError
from megovista_core.labels.npz import save_npz
from megovista_core.progress import Progress
from megovista_core.recording.reader import Recording
from megovista_core.stage import StageInputs, StageResult, StageSpec, UserInput, register

HANDS_FILE = "hands.csv"
KEYFRAMES_DIR = "keyframes"
HANDS_HEADER = ["timestamp", "track", "u", "v", "range_m", "confidence", "valid_fraction"]


def read_wrist_ranges(path: str | Path) -> dict[tuple[int, int], tuple[float, float]]:
    """Read ``hands.csv``: (timestamp_ns, track) -> (range_m, confidence ≤ 1).

    Rows with a non-finite or non-positive range or confidence are skipped.

    Raises:
        InputError: a malformed file (line named).
    """
    p = Path(path)
    out: dict[tuple[int, int], tuple[float, float]] = {}
    with open(p, newline="") as f:
        rows = csv.reader(f)
        header = [h.strip() for h in next(rows, [])]
        if header != HANDS_HEADER:
            raise InputError(f"{p}: header must be {','.join(HANDS_HEADER)}", topic=str(p),
                             field="header", rule="depth/hands.csv (DESIGN 4.4)")
        for lineno, row in enumerate(rows, 2):
            if not row:
                continue
            try:
                ts, tr, r, c = int(row[0]), int(row[1]), float(row[4]), float(row[5])
            except (ValueError, IndexError):
                raise InputError(f"{p}:{lineno}: malformed row", topic=str(p),
                                 rule="depth/hands.csv (DESIGN 4.4)") from None
            if math.isfinite(r) and r > 0 and math.isfinite(c) and c > 0:
                out[(ts, tr)] = (r, min(c, 1.0))
    return out


def keyframe_indices(timestamps_ns: np.ndarray, interval_s: float) -> list[int]:
    """Frames for dense depth: the first, then the first frame at least ``interval_s`` after
    the previous keyframe (half a frame period of slack).

    Args:
        timestamps_ns: (N,) frame times, ns.
        interval_s: seconds between keyframes.

    Returns:
        Frame indices, increasing.
    """
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if len(ts) == 0:
        return []
    period = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
    step = interval_s * 1e9 - 0.5 * period
    out = [0]
    for i in range(1, len(ts)):
        if ts[i] - ts[out[-1]] >= step:
            out.append(i)
    return out


def _row(ts: int, track: int, res: RoiDepth) -> list[str]:
    pt = res.request.point
    u, v = (pt if pt is not None else (math.nan, math.nan))
    r = res.point.range_m
    ok = res.status == "ok" and math.isfinite(r) and res.point.confidence > 0
    return [str(ts), str(track), f"{u:.2f}", f"{v:.2f}", f"{r:.5f}" if ok else "nan",
            f"{res.point.confidence:.3f}" if ok else "0", f"{res.valid_fraction:.3f}"]


def run(params: DepthParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    """The depth stage (see the module docstring).

    Raises:
        InputError: a rig with mid only (or no mid), a bad ONNX export, a malformed
            ``tracks.jsonl``.
        QualityError: the detect stage left no ``tracks.jsonl``.
    """
    tracks_path = inputs.deps["detect"] / TRACKS_FILE
    if not tracks_path.is_file():
        raise QualityError(f"the detect stage wrote no {TRACKS_FILE} in {inputs.deps['detect']}")
    tracks = tracks_by_timestamp(read_tracks(tracks_path))
    kf_dir = workdir / KEYFRAMES_DIR
    statuses: Counter[str] = Counter()
    roi_ms: list[float] = []
    dense_ms: list[float] = []
    rows = 0
    valid_rows = 0
    with Recording(inputs.recording) as rec:
        rig = DepthRig(rec.calibration, params, onnx_path=inputs.user.get("stereo_onnx"))
        kf_dir.mkdir(exist_ok=True)
        cams = ["mid", *rig.partners]
        keyframes = set(keyframe_indices(rec.frame_timestamps_ns, params.keyframe_interval_s))
        n = rec.num_frames
        seen = set()
        with open(workdir / HANDS_FILE, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(HANDS_HEADER)
            for frame in rec.iter_frames(cameras=cams):
                ts = frame.timestamp_ns
                hands = tracks.get(ts, [])
                seen.add(ts)
                is_kf = frame.sequence in keyframes
                # Decoded when read (a box seen by one side camera never decodes the other one),
                # to grey for a matcher that does not use colour.
                images = frame.images(cams, grey=not rig.matcher.color)
                if hands:
                    reqs = [RoiRequest(tuple(float(v) for v in h.bbox),  # type: ignore[arg-type]
                                       (float(h.wrist[0]), float(h.wrist[1])), h.track) for h in hands]
                    t0 = time.perf_counter()
                    results = roi_depth(images, reqs, rig)
                    roi_ms.append(1e3 * (time.perf_counter() - t0))
                    for h, res in zip(hands, results):
                        row = _row(ts, h.track, res)
                        w.writerow(row)
                        rows += 1
                        valid_rows += row[4] != "nan"
                        statuses[res.status] += 1
                if is_kf:
                    t0 = time.perf_counter()
                    dd = dense_depth(images, rig)
                    dense_ms.append(1e3 * (time.perf_counter() - t0))
                    save_npz(kf_dir / f"{frame.sequence}.npz", compressed=True,
                                             range=dd.range.astype(np.float16),
                                             confidence=dd.confidence_u8(), timestamp_ns=np.int64(ts))
                progress((frame.sequence + 1) / n, f"frame {frame.sequence + 1}/{n}")
    files = [HANDS_FILE] + [f"{KEYFRAMES_DIR}/{p.name}" for p in sorted(kf_dir.iterdir())]
    summary = {
        "matcher": rig.matcher.name, "pairs": rig.partners, "frames": n, "keyframes": len(keyframes),
        "hand_rows": rows, "hand_rows_with_range": valid_rows,
        "statuses": dict(statuses), "unmatched_track_frames": len(set(tracks) - seen),
        "roi_ms_median": round(float(np.median(roi_ms)), 2) if roi_ms else None,
        "dense_ms_median": round(float(np.median(dense_ms)), 1) if dense_ms else None,
    }
    return StageResult(files, summary)


STEREO_ONNX = UserInput(name="stereo_onnx", kind="file", source="plugin",
                        help="a FoundationStereo ONNX export (the onnx matcher; default SGBM)")

SPEC = register(StageSpec(
    name="depth", deps=("ingest", "detect"), run=run, params_type=DepthParams, inputs=(STEREO_ONNX,),
    reads=(("detect", TRACKS_FILE),), writes=(HANDS_FILE, KEYFRAMES_DIR),
    publishes=((HANDS_FILE, "depth/hands.csv"), (KEYFRAMES_DIR, "depth/keyframes"))))
