"""Read models of the QC dashboard: the episode list, an episode's plot series and thumbnails,
and the fleet numbers of a project (served by :mod:`services.api.routes.review`).

Artifacts are found through the ``stage_runs`` rows (``artifact_key``, the folder
``episodes/{id}/{stage}/{input_hash}/``), else under the published label folder, and copied
into ``{work_dir}/review-cache``: a stage folder is immutable (its key holds the input hash), so
a cached copy or a cached plot answer never goes stale; label-folder copies are not kept. The
recording is read from the workers' cache (``{work_dir}/cache/{sha256}.mcap``) when this process
has one (embedded mode), else fetched once into the review cache.

Series are decimated to at most :data:`MAX_POINTS` points (finger speed by the largest value
of each bucket, so a one-frame spike survives); times are seconds from the first rig frame.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
from sqlalchemy import select

from megovista_core.eval.audit import finger_speed
from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.mano.skeleton import OPENPOSE_PARENTS
from megovista_core.recording.reader import Recording
from services.context import ServiceContext
from services.executor import prune_cache
from services.models import (ACTIVE_STATES, PENDING, PUBLISHED, QUEUED, RUNNING, SUCCEEDED, Episode, QcResult,
                             StageRun, utcnow)
from services.redact import public_error
from services.storage import ObjectNotFound, keys
from services.views import iso

MAX_POINTS = 2000  # per series
MAX_FLAGGED = 12  # thumbnails offered per episode
CACHE_VERSION = "1"  # bump when the plot answer changes shape
HEAD_FILE, HANDS_WORLD_FILE, HANDS_MID_FILE, QC_INPUTS_FILE, QC_FILE = (
    "head_trajectory.tum", "hands_world.csv", "hands_mid.csv", "qc_inputs.npz", "qc.json")
# each file's stage, and whether the published label folder has it
SOURCES = {HEAD_FILE: ("head", True), HANDS_WORLD_FILE: ("mano", True), HANDS_MID_FILE: ("mano", True),
           QC_INPUTS_FILE: ("mano", False), QC_FILE: ("qc", True)}
SIDES = ("left", "right")
SIDE_BGR = {"left": (40, 140, 255), "right": (230, 190, 40)}  # orange, blue (the page's colours)
SORT_KEYS = ("created_at", "name", "state", "verdict", "duration", "fitted_scale", "progress")
VERDICTS = ("pass", "fail", "none", "overridden")

Found = tuple[str, bool]  # (object key, immutable)


# ------------------------------------------------------------------------------ episode list

def episode_list(ctx: ServiceContext, project: str, state: str | None = None, verdict: str | None = None,
                 gate: str | None = None, q: str | None = None, sort: str = "created_at", order: str = "desc",
                 limit: int = 50, offset: int = 0) -> dict[str, Any]:
    """The project's episodes with their QC verdict, failing gates, fitted scale, duration and
    the progress of their queued and running stages; filtered, searched, sorted, one page.

    Args:
        state: an episode state, or ``active`` (queued or running).
        verdict: the effective verdict ``pass``/``fail``, ``none`` (no verdict yet) or
            ``overridden``.
        gate: QC failed this gate.
        q: a case-insensitive part of the name, or the start of the id.
        sort: one of :data:`SORT_KEYS` (ties newest first; missing values last).

    A deduplicated upload shows its original's processing (state, QC, stages), as everywhere.
    ``counts`` is by state over the whole project.
    """
    now = utcnow()
    with ctx.db.session() as s:
        rows = {r.id: r for r in s.execute(select(
            Episode.id, Episode.name, Episode.state, Episode.duplicate_of, Episode.plan, Episode.created_at,
            Episode.committed_at, Episode.finished_at, Episode.last_error).where(Episode.project == project))}
        qcs = {r.episode_id: r for r in s.execute(select(
            QcResult.episode_id, QcResult.verdict, QcResult.override_verdict, QcResult.failing_gates,
            QcResult.fitted_scale).join(Episode, Episode.id == QcResult.episode_id)
            .where(Episode.project == project))}
        counts: dict[str, int] = {}
        items = []
        for r in rows.values():
            work = rows.get(r.duplicate_of, r) if r.duplicate_of else r
            qc = qcs.get(work.id)
            counts[work.state] = counts.get(work.state, 0) + 1
            if not _matches(r, work, qc, state, verdict, gate, q):
                continue
            items.append({"id": r.id, "name": r.name, "state": work.state, "duplicate_of": r.duplicate_of,
                          "created_at": r.created_at, "work_id": work.id, "plan": list(work.plan or []),
                          "verdict": None if qc is None else (qc.override_verdict or qc.verdict),
                          "stage_verdict": None if qc is None else qc.verdict,
                          "overridden": qc is not None and qc.override_verdict is not None,
                          "failing_gates": list(qc.failing_gates or []) if qc is not None else [],
                          "fitted_scale": None if qc is None else qc.fitted_scale,
                          "duration_s": _duration(work.committed_at, work.finished_at, now),
                          "finished": work.finished_at is not None,
                          "last_error": _brief_error(work.last_error)})
        total = len(items)
        if sort != "progress":  # sorting by progress needs the stage runs of every match
            items = _sorted(items, sort, order)[offset:offset + limit]
        wanted = {i["work_id"] for i in items}
        q_runs = select(StageRun.episode_id, StageRun.stage, StageRun.status, StageRun.progress, StageRun.message)
        q_runs = (q_runs.where(StageRun.episode_id.in_(wanted)) if sort != "progress" else
                  q_runs.join(Episode, Episode.id == StageRun.episode_id).where(Episode.project == project))
        runs: dict[str, list] = {}
        for run in s.execute(q_runs) if wanted else ():
            runs.setdefault(run.episode_id, []).append(run)
    for i in items:
        mine = runs.get(i["work_id"], [])
        i["progress"] = round(sum(r.progress for r in mine) / max(1, len(i["plan"])), 1)
        i["running"] = [{"stage": r.stage, "status": r.status, "progress": round(r.progress, 1),
                         "message": (r.message or "")[:120]} for r in mine if r.status in (QUEUED, RUNNING)]
    if sort == "progress":
        items = _sorted(items, sort, order)[offset:offset + limit]
    out = [{**{k: v for k, v in i.items() if k not in ("work_id", "plan")}, "created_at": iso(i["created_at"])}
           for i in items]
    return {"items": out, "total": total, "counts": counts, "limit": limit, "offset": offset}


def _matches(r: Any, work: Any, qc: Any, state: str | None, verdict: str | None, gate: str | None,
             q: str | None) -> bool:
    if state == "active" and work.state not in ACTIVE_STATES or state not in (None, "active") and work.state != state:
        return False
    eff = None if qc is None else (qc.override_verdict or qc.verdict)
    if verdict == "none" and eff is not None or verdict in ("pass", "fail") and eff != verdict \
            or verdict == "overridden" and (qc is None or qc.override_verdict is None):
        return False
    if gate and (qc is None or gate not in (qc.failing_gates or [])):
        return False
    if q and q.lower() not in (r.name or "").lower() and not r.id.startswith(q.lower()):
        return False
    return True


def _sorted(items: list[dict], key: str, order: str) -> list[dict]:
    field = {"duration": "duration_s"}.get(key, key)
    out = sorted(items, key=lambda i: i["created_at"], reverse=True)
    if key == "created_at":
        return out if order == "desc" else out[::-1]
    present = [i for i in out if i.get(field) is not None]
    absent = [i for i in out if i.get(field) is None]
    present.sort(key=lambda i: i[field].lower() if isinstance(i[field], str) else i[field], reverse=order == "desc")
    return present + absent  # a stable sort: ties stay newest first


def _duration(t0: dt.datetime | None, t1: dt.datetime | None, now: dt.datetime) -> float | None:
    """Commit to finish (to now while it runs), seconds."""
    return None if t0 is None else round(((t1 or now) - t0).total_seconds(), 1)


def _brief_error(err: dict | None) -> dict | None:
    e = public_error(err)
    return None if not e else {"stage": e.get("stage"), "message": str(e.get("message", ""))[:300]}


# ------------------------------------------------------------------------------ artifacts

def stage_runs(ctx: ServiceContext, episode_id: str) -> dict[str, StageRun]:
    with ctx.db.session() as s:
        return {r.stage: r for r in s.scalars(select(StageRun).where(StageRun.episode_id == episode_id))}


def find_artifact(ctx: ServiceContext, ep: Episode, runs: dict[str, StageRun], name: str) -> Found | None:
    """Where an artifact file of the episode is: its stage run's folder, else the published
    label folder; None when neither has it."""
    stage, published = SOURCES[name]
    run = runs.get(stage)
    if run is not None and run.status == SUCCEEDED and run.artifact_key:
        key = run.artifact_key + name
        if ctx.store.exists(key):
            return key, True
    if published and ep.state == PUBLISHED:
        key = keys.labels_prefix(ep.id) + name
        if ctx.store.exists(key):
            return key, False
    return None


def _cache_dir(ctx: ServiceContext) -> Path:
    d = Path(ctx.settings.work_dir) / "review-cache"
    d.mkdir(parents=True, exist_ok=True)
    return d


class _Local:
    """An object as a local file for a ``with`` block: kept in the cache when immutable,
    else a temporary copy removed afterwards."""

    def __init__(self, ctx: ServiceContext, found: Found, suffix: str = "") -> None:
        key, self.keep = found
        name = hashlib.sha256(key.encode()).hexdigest()[:40] + suffix
        folder = _cache_dir(ctx) / "objects"
        self.path = folder / (name if self.keep else f"tmp-{os.getpid()}-{os.urandom(4).hex()}-{name}")
        if self.keep and self.path.exists():
            os.utime(self.path)
            return
        folder.mkdir(parents=True, exist_ok=True)
        ctx.store.get_file(key, self.path)  # atomic: a partial file never appears
        prune_cache(folder, max(64 << 20, ctx.settings.cache_max_bytes // 10), keep=self.path)

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc: object) -> None:
        if not self.keep:
            self.path.unlink(missing_ok=True)


def recording_path(ctx: ServiceContext, ep: Episode) -> Path | None:
    """The committed recording as a local file, or None when there is none."""
    if not ep.recording_key or not ep.sha256:
        return None
    shared = Path(ctx.settings.work_dir) / "cache" / f"{ep.sha256}.mcap"
    if shared.exists():
        return shared
    try:
        return _Local(ctx, (ep.recording_key, True), ".mcap").path
    except ObjectNotFound:
        return None


# ------------------------------------------------------------------------------ plots

def plot_data(ctx: ServiceContext, ep: Episode) -> dict[str, Any]:
    """The plot series of ``ep`` (the episode holding the work: resolve duplicates first).

    Returns:
        ``frames``, ``t0_ns``, ``duration_s``; ``head`` (``t_s``, ``x``, ``y``, ``z``,
        ``path_length_m``, ``missing`` ranges), ``coverage`` (per hand the rolling fraction of
        observed frames), ``speed`` (per hand the finger speed relative to the wrist in
        mm/frame, ``frozen`` and ``spikes`` ranges), ``scale`` (value, threshold, each route's
        scale and sigma), ``masked`` (``qc.json``'s segments when it has them),
        ``flagged_frames``, ``thumbnails``/``skeletons`` (what the frame route can show) and
        ``notes`` (why a plot is missing). Each part is None when its artifacts are absent.
    """
    runs = stage_runs(ctx, ep.id)
    found = {name: find_artifact(ctx, ep, runs, name) for name in SOURCES}
    cacheable = all(f is None or f[1] for f in found.values())
    fingerprint = hashlib.sha256(json.dumps([CACHE_VERSION, ep.id, bool(ep.recording_key),
                                             {k: v and v[0] for k, v in found.items()}]).encode()).hexdigest()
    cached = _cache_dir(ctx) / f"plots-{fingerprint[:40]}.json"
    if cacheable and cached.exists():
        return json.loads(cached.read_text())
    out = _plot_data(ctx, ep, found)
    if cacheable:
        tmp = cached.with_name(f".{cached.name}.{os.getpid()}.{os.urandom(3).hex()}")
        tmp.write_text(json.dumps(out))
        tmp.replace(cached)
    return out


def _plot_data(ctx: ServiceContext, ep: Episode, found: dict[str, Found | None]) -> dict[str, Any]:
    notes: list[str] = []
    plan = list(ep.plan or [])
    qc_doc: dict = {}
    if found[QC_FILE] is not None:
        with _Local(ctx, found[QC_FILE]) as path:
            try:
                qc_doc = json.loads(path.read_text())
            except ValueError:
                notes.append("qc.json is not JSON")
    qc_doc = qc_doc if isinstance(qc_doc, dict) else {}
    gates = [g for g in qc_doc.get("gates", []) if isinstance(g, dict)]
    by_name = {str(g.get("name")): g for g in gates}

    traj = None
    if found[HEAD_FILE] is not None:
        with _Local(ctx, found[HEAD_FILE]) as path:
            traj = read_tum(path)
    else:
        notes.append(f"no head trajectory: the plan ({', '.join(plan)}) has no head stage" if "head" not in plan
                     else "no head trajectory yet (the head stage has not finished)")
    hands = None
    if found[HANDS_WORLD_FILE] is not None:
        with _Local(ctx, found[HANDS_WORLD_FILE]) as path:
            hands = read_hands_csv(path)
    else:
        notes.append(f"no hand labels: the plan ({', '.join(plan)}) has no mano stage" if "mano" not in plan
                     else "no hand labels yet (the mano stage has not finished)")
    qin: dict[str, np.ndarray] = {}
    if found[QC_INPUTS_FILE] is not None:
        with _Local(ctx, found[QC_INPUTS_FILE], ".npz") as path, np.load(path) as z:
            qin = {k: z[k] for k in z.files if not k.endswith("_keypoints")}

    ts = None  # the rig frames' timestamps
    for cand in (qin.get("timestamps_ns"), None if traj is None else traj.timestamps_ns,
                 None if not hands else next(iter(hands.values())).timestamps_ns):
        if cand is not None and len(cand):
            ts = np.asarray(cand, dtype=np.int64)
            break
    t0 = int(ts[0]) if ts is not None else None

    def secs(a: np.ndarray) -> np.ndarray:
        return (np.asarray(a, dtype=np.int64) - t0) * 1e-9

    out: dict[str, Any] = {"frames": None if ts is None else int(len(ts)), "t0_ns": t0,
                           "duration_s": None if ts is None else round(float(secs(ts[-1:])[0]), 3),
                           "plan": plan, "max_points": MAX_POINTS,
                           "head": None, "coverage": None, "speed": None, "scale": None}

    if traj is not None and len(traj):  # top view (x, y) and height (z) over time
        idx, xyz = _stride(len(traj)), traj.t
        cov = by_name.get("coverage_head")
        out["head"] = {"t_s": _list(secs(traj.timestamps_ns)[idx], 3), "x": _list(xyz[idx, 0], 4),
                       "y": _list(xyz[idx, 1], 4), "z": _list(xyz[idx, 2], 4),
                       "path_length_m": round(float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()), 3),
                       "missing": _ranges_t(_gate_ranges(cov, None, "missing"), ts, t0)}

    if ts is not None and (hands or qin):  # the rolling fraction of frames observed, ~1 s window
        fps = _fps(ts)
        window = max(1, min(int(round(fps)), len(ts) // 10 or 1))
        cov_out: dict[str, Any] = {"window_frames": window, "window_s": round(window / fps, 3) if fps else None,
                                   "hands": {}}
        for side in SIDES:
            mask, what = qin.get(f"{side}_observed"), "observed"
            if mask is None and hands and side in hands:  # no qc inputs: the labels' presence
                mask, what = hands[side].present, "present"
            if mask is None or len(mask) != len(ts):
                continue
            mask = np.asarray(mask, bool)
            idx = _stride(len(ts))
            gate = by_name.get(f"coverage_{side}")
            cov_out["hands"][side] = {
                "what": what, "t_s": _list(secs(ts)[idx], 3), "fraction": _list(_rolling(mask, window)[idx], 3),
                "overall": round(float(mask.mean()), 4), "threshold": None if gate is None else gate.get("threshold"),
                "missing": _ranges_t(_gate_ranges(gate, None, "missing"), ts, t0)}
        out["coverage"] = cov_out if cov_out["hands"] else None

    if hands:  # finger speed relative to the wrist, with the frozen and spike flags
        frozen, spikes = by_name.get("frozen_fingers"), by_name.get("solver_spikes")
        sp: dict[str, Any] = {"unit": "mm/frame", "hands": {},
                              "frozen_threshold": _detail(frozen).get("speed_threshold_mm_per_frame")}
        for side in SIDES:
            if side not in hands:
                continue
            h = hands[side]
            present = h.present & np.isfinite(h.joints).all(axis=(1, 2))
            speed, ok = finger_speed(np.nan_to_num(h.joints), present)
            t_b, v_b = _bucket_max(secs(h.timestamps_ns), np.where(ok, speed * 1e3, np.nan))
            sp["hands"][side] = {
                "t_s": _list(t_b, 3), "speed": _list(v_b, 4),
                "frozen": _ranges_t(_gate_ranges(frozen, side, "ranges"), h.timestamps_ns, t0),
                "spikes": _ranges_t(_gate_ranges(spikes, side, "out_and_back")
                                    + _gate_ranges(spikes, side, "residual"), h.timestamps_ns, t0)}
        out["speed"] = sp

    sg = by_name.get("fitted_scale") or next((g for n, g in by_name.items() if "scale" in n), None)
    if sg is not None:  # each route's scale with its 1-sigma uncertainty
        d = _detail(sg)
        routes = [{"name": name, "scale": _num(r.get("scale")), "sigma": _num(r.get("sigma")),
                   "conclusive": bool(r.get("conclusive")), "reason": str(r.get("reason") or "")}
                  for name, r in (d.get("routes") or {}).items() if isinstance(r, dict)]
        out["scale"] = {"value": _num(sg.get("value")), "threshold": _num(sg.get("threshold")),
                        "max_abs_error": _num(d.get("max_abs_error")), "passed": bool(sg.get("passed")),
                        "routes": routes, "decisive_route": d.get("decisive_route"), "reason": d.get("reason")}

    out["masked"] = []
    masked = qc_doc.get("masked")
    for m in masked if isinstance(masked, list) else []:
        if not isinstance(m, dict):
            continue
        item = {k: m.get(k) for k in ("hand", "first_timestamp_ns", "last_timestamp_ns", "gate", "value")}
        a, b = m.get("first_timestamp_ns"), m.get("last_timestamp_ns")
        if t0 is not None and isinstance(a, int) and isinstance(b, int):
            item["t_s"] = [round((a - t0) * 1e-9, 3), round((b - t0) * 1e-9, 3)]
        out["masked"].append(item)

    out["flagged_frames"] = _flagged(gates, ts, t0)
    out["thumbnails"] = bool(ep.recording_key)
    out["skeletons"] = found[HANDS_MID_FILE] is not None
    if ts is None:
        notes.append("no per-frame artifacts to plot")
    out["notes"] = notes
    return out


def _detail(g: dict | None) -> dict:
    d = None if g is None else g.get("detail")
    return d if isinstance(d, dict) else {}


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _list(a: np.ndarray, nd: int) -> list[float | None]:
    """Rounded, NaN as None (JSON)."""
    return [None if not math.isfinite(v) else v for v in np.round(np.asarray(a, dtype=np.float64), nd).tolist()]


def _stride(n: int) -> np.ndarray:
    """At most MAX_POINTS indices spread evenly over n, the first and last kept."""
    if n <= MAX_POINTS:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, MAX_POINTS).round().astype(np.int64))


def _bucket_max(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At most MAX_POINTS points, each the largest value of its bucket (a spike survives)."""
    n = len(v)
    if n <= MAX_POINTS:
        return t, v
    size = -(-n // MAX_POINTS)
    vb = np.concatenate([v, np.full(size * -(-n // size) - n, np.nan)]).reshape(-1, size)
    ok = np.isfinite(vb).any(axis=1)
    best = np.full(len(vb), np.nan)
    best[ok] = np.nanmax(vb[ok], axis=1)
    return t[::size], best


def _rolling(mask: np.ndarray, window: int) -> np.ndarray:
    """The fraction of True in a centred window (shorter at the ends)."""
    c = np.concatenate([[0.0], np.cumsum(mask.astype(np.float64))])
    n = len(mask)
    lo = np.clip(np.arange(n) - window // 2, 0, n)
    hi = np.clip(np.arange(n) - window // 2 + window, 0, n)
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)


def _fps(ts: np.ndarray) -> float:
    d = float(np.median(np.diff(ts))) if len(ts) >= 2 else 0.0
    return 1e9 / d if d > 0 else 0.0


def _gate_ranges(g: dict | None, side: str | None, field: str) -> list[list[int]]:
    """The [first, last] frame ranges a gate's detail lists under ``field`` (of ``side``)."""
    d = _detail(g)
    if side is not None:
        d = (d.get("hands") or {}).get(side) or {}
    out = []
    for r in d.get(field) or []:
        f = r.get("frames") if isinstance(r, dict) else None
        if isinstance(f, list) and len(f) == 2 and all(isinstance(x, int) for x in f):
            out.append([int(f[0]), int(f[1])])
    return out


def _ranges_t(ranges: list[list[int]], ts: np.ndarray | None, t0: int | None) -> list[dict]:
    out = []
    for a, b in ranges:
        r: dict[str, Any] = {"frames": [a, b]}
        if ts is not None and t0 is not None and 0 <= a <= b < len(ts):
            r["t_s"] = [round((int(ts[a]) - t0) * 1e-9, 3), round((int(ts[b]) - t0) * 1e-9, 3)]
        out.append(r)
    return out


def _walk_ranges(node: Any, side: str | None = None) -> Iterator[tuple[list[int], str | None]]:
    """Every ``{"frames": [a, b]}`` in a gate's detail, with the hand it is under."""
    if isinstance(node, dict):
        f = node.get("frames")
        if isinstance(f, list) and len(f) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in f):
            yield [int(f[0]), int(f[1])], side
        for k, v in node.items():
            yield from _walk_ranges(v, k if k in SIDES else side)
    elif isinstance(node, list):
        for v in node:
            yield from _walk_ranges(v, side)


def _flagged(gates: list[dict], ts: np.ndarray | None, t0: int | None) -> list[dict]:
    """Up to MAX_FLAGGED frames the failing gates name: the middle frame of each range."""
    frames: dict[int, dict] = {}
    for g in gates:
        if g.get("passed"):
            continue
        for (a, b), side in _walk_ranges(g.get("detail")):
            if a > b or a < 0 or (ts is not None and b >= len(ts)):
                continue
            e = frames.setdefault((a + b) // 2, {"frame": (a + b) // 2, "range": [a, b], "gates": [], "hands": []})
            if str(g.get("name")) not in e["gates"]:
                e["gates"].append(str(g.get("name")))
            if side and side not in e["hands"]:
                e["hands"].append(side)
    out = sorted(frames.values(), key=lambda e: e["frame"])
    if len(out) > MAX_FLAGGED:  # spread the choice over the episode
        out = [out[i] for i in np.unique(np.linspace(0, len(out) - 1, MAX_FLAGGED).round().astype(int))]
    for e in out:
        if ts is not None and t0 is not None:
            e["t_s"] = round((int(ts[e["frame"]]) - t0) * 1e-9, 3)
    return out


# ------------------------------------------------------------------------------ thumbnails

class NoFrame(LookupError):
    """The episode has no recording, or the recording no such frame."""


def frame_jpeg(ctx: ServiceContext, ep: Episode, frame: int, width: int) -> tuple[bytes, int, list[str]]:
    """The MID image of rig frame ``frame`` scaled to ``width`` pixels, with the label
    skeletons of ``hands_mid.csv`` projected through the recording's MID calibration.

    Returns:
        (JPEG bytes, the frame's timestamp in ns, the hands drawn).

    Raises:
        NoFrame: no committed recording, or ``frame`` beyond its last frame.
        InputError: the frame's image does not decode.
    """
    path = recording_path(ctx, ep)
    if path is None:
        raise NoFrame(f"episode {ep.id} has no committed recording")
    with Recording(path) as rec:
        if frame >= rec.num_frames:
            raise NoFrame(f"no frame {frame}: the recording has {rec.num_frames} frames")
        ns = int(rec.frame_timestamps_ns[frame])
        img = rec.frame(frame, cameras=["mid"]).image("mid")
        model = rec.calibration.mid.model
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h0, w0 = img.shape[:2]
    s = width / w0
    img = cv2.resize(img, (width, max(1, int(round(h0 * s)))), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    drawn = []
    found = find_artifact(ctx, ep, stage_runs(ctx, ep.id), HANDS_MID_FILE)
    if found is not None:
        with _Local(ctx, found) as local:
            joints = hands_at(local, ns)
        thick = max(1, int(round(width / 240)))
        for side, j in sorted(joints.items()):
            uv, ok = model.project(j)
            if not ok.all() or not np.isfinite(uv).all():
                continue
            color = SIDE_BGR.get(side, (255, 255, 255))
            pts = [(int(round(u)), int(round(v))) for u, v in uv * s]
            for child, parent in enumerate(OPENPOSE_PARENTS):
                if parent >= 0:
                    cv2.line(img, pts[parent], pts[child], color, thick, cv2.LINE_AA)
            for q in pts:
                cv2.circle(img, q, thick + 1, color, -1, cv2.LINE_AA)
            cv2.putText(img, side[0].upper(), (pts[0][0] + 4, pts[0][1] + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35 * thick + 0.1, color, thick, cv2.LINE_AA)
            drawn.append(side)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok, "OpenCV encodes any uint8 BGR image"
    return buf.tobytes(), ns, drawn


def hands_at(path: Path, ns: int) -> dict[str, np.ndarray]:
    """side -> (21, 3) joints of the hands present at ``ns`` in a label hands CSV. Its rows are
    sorted by timestamp: the scan parses only that frame's rows and stops past them."""
    prefix = f"{ns},"
    out: dict[str, np.ndarray] = {}
    with open(path, newline="") as f:
        header = f.readline().strip().split(",")
        k = 4 if "confidence" in header else 3
        for line in f:
            if not line.startswith(prefix):
                head = line.split(",", 1)[0]
                if head.isdigit() and int(head) > ns:
                    break
                continue
            row = line.rstrip("\r\n").split(",")
            if len(row) != len(header) or row[2] != "1":
                continue
            try:
                out[row[1]] = np.asarray([float(v) for v in row[k:k + 63]]).reshape(21, 3)
            except ValueError:
                continue
    return out


# ------------------------------------------------------------------------------ fleet

def _percentiles(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"count": 0}
    a = np.asarray(values, dtype=np.float64)
    q = np.percentile(a, [50, 90, 95, 99])
    return {"count": int(a.size), "mean": round(float(a.mean()), 3), "p50": round(float(q[0]), 3),
            "p90": round(float(q[1]), 3), "p95": round(float(q[2]), 3), "p99": round(float(q[3]), 3),
            "max": round(float(a.max()), 3)}


def fleet_numbers(ctx: ServiceContext, project: str, window_min: int = 15, hours: int = 24) -> dict[str, Any]:
    """The project's side of the fleet: its stage runs pending, queued and running per stage,
    the workers (lease owners) that heartbeat or finished one of its runs in the last
    ``window_min`` minutes, and the wall-time and queue-wait percentiles of its computed (not
    reused) runs finished in the last ``hours``.

    The broker's queue depths are fleet-wide, across projects: like ``/metrics``, which shows
    them only with the metrics token, this leaves them out of what a project's key sees.
    """
    now = utcnow()
    seen_since, since = now - dt.timedelta(minutes=window_min), now - dt.timedelta(hours=hours)
    mine = select(Episode.id).where(Episode.project == project)
    queues: dict[str, dict[str, int]] = {st: {"pending": 0, "queued": 0, "running": 0} for st in ctx.plan.stages}
    workers: dict[str, dict[str, Any]] = {}
    durations: dict[str, list[float]] = {}
    waits: dict[str, list[float]] = {}
    with ctx.db.session() as s:
        for stage, status in s.execute(select(StageRun.stage, StageRun.status).where(
                StageRun.episode_id.in_(mine), StageRun.status.in_((PENDING, QUEUED, RUNNING)))):
            queues.setdefault(stage, {"pending": 0, "queued": 0, "running": 0})[status] += 1
        for stage, eid, owner, hb, fin, status, prog in s.execute(select(
                StageRun.stage, StageRun.episode_id, StageRun.lease_owner, StageRun.heartbeat_at,
                StageRun.finished_at, StageRun.status, StageRun.progress).where(
                StageRun.episode_id.in_(mine), StageRun.lease_owner.is_not(None),
                (StageRun.heartbeat_at >= seen_since) | (StageRun.finished_at >= seen_since))):
            last = max(t for t in (hb, fin) if t is not None)
            w = workers.setdefault(owner, {"owner": owner, "last_seen_at": last, "runs": 0, "running": []})
            w["last_seen_at"] = max(w["last_seen_at"], last)
            w["runs"] += 1
            if status == RUNNING:
                w["running"].append({"episode_id": eid, "stage": stage, "progress": round(prog, 1)})
        for stage, wall, sent, start in s.execute(select(
                StageRun.stage, StageRun.wall_time_s, StageRun.dispatched_at, StageRun.started_at).where(
                StageRun.episode_id.in_(mine), StageRun.status == SUCCEEDED, StageRun.reused.is_(False),
                StageRun.finished_at >= since)):
            if wall is not None:
                durations.setdefault(stage, []).append(float(wall))
            if sent is not None and start is not None and start >= sent:
                waits.setdefault(stage, []).append((start - sent).total_seconds())
        active = len(s.execute(select(Episode.id).where(Episode.project == project,
                                                        Episode.state.in_(ACTIVE_STATES))).all())
    plan = list(ctx.plan.stages)
    order = plan + sorted((set(durations) | set(waits)) - set(plan))
    return {
        "now": iso(now), "window_min": window_min, "hours": hours, "episodes_active": active,
        "queues": [{"stage": st, **queues[st]} for st in plan + sorted(set(queues) - set(plan))],
        "workers": sorted(({**w, "last_seen_at": iso(w["last_seen_at"])} for w in workers.values()),
                          key=lambda w: w["last_seen_at"], reverse=True),
        "stage_durations_s": [{"stage": st, **_percentiles(durations.get(st, []))} for st in order],
        "queue_wait_s": [{"stage": st, **_percentiles(waits.get(st, []))} for st in order],
        "broker_queue_depths": None,
        "broker_note": "the broker's fleet-wide queue depths are the operators' (/metrics with the metrics "
                       "token); these are this project's stage runs",
    }
