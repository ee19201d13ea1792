"""The depth benchmark: accuracy and speed on simulated episodes against exact range maps.

Each case renders a few 800×800 frames of a simulated episode with
:meth:`~megovista_core.sim.episode.Episode.render`, whose MID ``range`` (metres along each
pixel's ray) and ``ids`` (1, 2: the wearer's hands) are the truth. Boxes and wrist points
come from the truth joints projected with MID's model (the depth stage in isolation, no
detector noise). Measured per case and matcher setting:

* hand pixels — MID pixels of a wearer hand inside its box: median / 95th-percentile
  absolute range error (% of range), the share of gross errors (> 10 %), and the share of
  those pixels with a valid, confident range (ROI mode);
* wrist — ``|range_m − truth|`` at the wrist keypoint's pixel, where the render shows that
  hand there (median / 95th percentile, mm), and how often a range came back;
* time — ROI depth for one frame's two hands (best of 5 runs, wall clock; and the median
  CPU time of this process, which a shared machine inflates less), dense keyframe depth of
  the 800×800 frame; OpenCV uses its default threads (the machine's cores).

``megovista bench`` prints :func:`format_depth_table` of :func:`depth_bench`; the figure of
``docs/`` comes from :func:`write_depth_figure`.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.depth.config import DepthParams, DepthRig, RoiParams
from megovista_core.depth.dense import dense_depth
from megovista_core.depth.roi import RoiRequest, roi_depth
from megovista_core.geometry.boxes import keypoint_box
from megovista_core.sim.bodies import hand_group_id
from megovista_core.sim.episode import Episode, SimConfig

ROI_REPEATS = 5
TARGETS = {"hand_med_pct": (1.5, 0.7), "wrist_med_mm": (6.0, 3.0), "wrist_p95_mm": (15.0, 8.0),
           "valid_pct": (80.0, 95.0), "roi_ms": (30.0, 10.0), "dense_ms": (1500.0, 400.0)}


@dataclass(frozen=True)
class BenchCase:
    """One simulated episode and the frames measured.

    Attributes:
        name: label in the table.
        sim: the episode (size, seed, capture day, bystanders).
        frames: frame indices rendered and measured.
    """

    name: str
    sim: SimConfig
    frames: tuple[int, ...]


@dataclass
class _Acc:
    err: list[NDArray] = field(default_factory=list)
    hand_px: int = 0
    valid_px: int = 0
    wrist: list[float] = field(default_factory=list)
    ranges: list[float] = field(default_factory=list)
    roi_ms: list[float] = field(default_factory=list)
    roi_cpu_ms: list[float] = field(default_factory=list)
    dense_ms: list[float] = field(default_factory=list)
    dense_cpu_ms: list[float] = field(default_factory=list)
    frames: int = 0
    hands: int = 0


def default_cases(quick: bool = False) -> list[BenchCase]:
    """Three 800×800 episodes (one bystander each), 6 frames each; quick: one, 4 frames."""
    def sim(seed: int) -> SimConfig:
        return SimConfig(seed=seed, day=seed, seconds=4.0, fps=30.0, width=800, height=800,
                         bystanders=1, workers=1)
    if quick:
        return [BenchCase("ep0", sim(0), (10, 40, 70, 100))]
    return [BenchCase(f"ep{s}", sim(s), tuple(range(5, 120, 20))) for s in (0, 1, 2)]


def default_variants() -> dict[str, DepthParams]:
    """The settings compared: the default (both pairs fused, a square around the wrist), the
    whole box (maps of the whole hand) and the one-pair mode on the whole box."""
    base = DepthParams()
    return {"sgbm": base, "sgbm-box": replace(base, roi=RoiParams(window="box")),
            "sgbm-best-pair": replace(base, roi=RoiParams(window="box", pairs="best"))}


def truth_requests(ep: Episode, index: int, states: dict, min_joints: int = 10) -> list[RoiRequest]:
    """The wearer's hands as ROI requests: box of the projected joints (+10 %), wrist point.

    Args:
        ep: the episode.
        index: frame index.
        states: its hand states (from :meth:`Episode.render`).
        min_joints: joints that must project inside MID's image.

    Returns:
        Requests keyed by the hand's id in the render (1 left, 2 right).
    """
    model = ep.device.calibration.mid.model
    cam_from_world = ep.world_from_cam(float(ep.frame_times[index]), "mid").inverse()
    reqs = []
    for side, h in states["wearer"].items():
        uv, ok = model.project(cam_from_world.apply(h.joints[0]))
        ok &= model.in_image(uv)
        if ok.sum() < min_joints:
            continue
        box = keypoint_box(uv, ok, model.width, model.height, 0.1, 6.0)
        reqs.append(RoiRequest(tuple(box), (float(uv[0, 0]), float(uv[0, 1])), hand_group_id("wearer", side)))
    return reqs


def _score_frame(acc: _Acc, results, mid_range: NDArray, mid_ids: NDArray) -> None:
    for res in results:
        gid = res.request.key
        b = res.request.bbox
        hand = np.zeros(mid_ids.shape, bool)
        hand[int(math.ceil(b[1])):int(b[3]) + 1, int(math.ceil(b[0])):int(b[2]) + 1] = True
        hand &= mid_ids == gid
        acc.hands += 1
        if res.range.size:
            u0, v0 = res.origin
            h, w = res.range.shape
            # The hand's pixels the map covers: all of them for a box window, those in the
            # wrist's square for a point window.
            sub = hand[v0:v0 + h, u0:u0 + w]
            acc.hand_px += int(sub.sum())
            est = res.range[sub]
            tru = mid_range[v0:v0 + h, u0:u0 + w][sub]
            ok = np.isfinite(est)
            acc.valid_px += int(ok.sum())
            acc.err.append(np.abs(est[ok] - tru[ok]) / tru[ok])
        else:
            acc.hand_px += int(hand.sum())  # nothing measured
        iu, iv = (int(round(c)) for c in res.request.point)
        if 0 <= iv < mid_ids.shape[0] and 0 <= iu < mid_ids.shape[1] and mid_ids[iv, iu] == gid:
            acc.ranges.append(float(mid_range[iv, iu]))
            acc.wrist.append(res.point.range_m - float(mid_range[iv, iu]))


def _row(name: str, variant: str, acc: _Acc) -> dict:
    e = np.concatenate(acc.err) if acc.err else np.zeros(0)
    w = np.asarray(acc.wrist, np.float64)
    wf = np.abs(w[np.isfinite(w)])
    pct = lambda a, q: float(np.percentile(a, q)) if len(a) else float("nan")  # noqa: E731
    return {
        "case": name, "matcher": variant, "frames": acc.frames, "hands": acc.hands,
        "wrist_range_m": [round(min(acc.ranges), 3), round(max(acc.ranges), 3)] if acc.ranges else None,
        "hand_med_pct": 100 * pct(e, 50), "hand_p95_pct": 100 * pct(e, 95),
        "hand_gross_pct": 100 * float(np.mean(e > 0.1)) if len(e) else float("nan"),
        "valid_pct": 100 * acc.valid_px / max(acc.hand_px, 1),
        "wrist_med_mm": 1e3 * pct(wf, 50), "wrist_p95_mm": 1e3 * pct(wf, 95),
        "wrist_found_pct": 100 * float(np.isfinite(w).mean()) if len(w) else float("nan"),
        "roi_ms": pct(acc.roi_ms, 50), "roi_ms_max": pct(acc.roi_ms, 100),
        "roi_cpu_ms": pct(acc.roi_cpu_ms, 50),
        "dense_ms": pct(acc.dense_ms, 50), "dense_ms_max": pct(acc.dense_ms, 100),
        "dense_cpu_ms": pct(acc.dense_cpu_ms, 50),
        "threads": cv2.getNumThreads(), "load_avg": round(os.getloadavg()[0], 2),
    }


def depth_bench(cases: Sequence[BenchCase] | None = None, *, quick: bool = False,
                variants: dict[str, DepthParams] | None = None,
                log: Callable[[str], None] | None = None) -> list[dict]:
    """Run the benchmark.

    Args:
        cases: episodes and frames (default :func:`default_cases`).
        quick: the quick default cases.
        variants: setting name -> parameters (default :func:`default_variants`).
        log: progress lines (e.g. ``print``).

    Returns:
        One row (dict) per case and setting, then one ``all`` row per setting.
    """
    cases = list(cases) if cases is not None else default_cases(quick)
    variants = variants or default_variants()
    say = log or (lambda s: None)
    totals = {v: _Acc() for v in variants}
    rows = []
    for case in cases:
        ep = Episode(case.sim)
        renderer = ep.renderer()
        per = {v: _Acc() for v in variants}
        rigs = {v: DepthRig(ep.device.calibration, p) for v, p in variants.items()}
        for index in case.frames:
            t0 = time.perf_counter()
            outs, states = ep.render(renderer, index)
            say(f"{case.name} frame {index}: rendered in {time.perf_counter() - t0:.1f} s")
            images = {k: o.image for k, o in outs.items()}
            reqs = truth_requests(ep, index, states)
            for v, rig in rigs.items():
                for acc in (per[v], totals[v]):
                    acc.frames += 1
                roi_depth(images, reqs, rig)  # warm: rectification tables, matcher objects
                best, cpu = math.inf, []
                for _ in range(ROI_REPEATS):
                    t0, c0 = time.perf_counter(), time.process_time()
                    results = roi_depth(images, reqs, rig)
                    best = min(best, time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)
                t0, c0 = time.perf_counter(), time.process_time()
                dense_depth(images, rig)
                dense_s, dense_c = time.perf_counter() - t0, time.process_time() - c0
                for acc in (per[v], totals[v]):
                    _score_frame(acc, results, outs["mid"].range, outs["mid"].ids)
                    if len(reqs) == 2:
                        acc.roi_ms.append(1e3 * best)
                        acc.roi_cpu_ms.append(1e3 * float(np.median(cpu)))
                    acc.dense_ms.append(1e3 * dense_s)
                    acc.dense_cpu_ms.append(1e3 * dense_c)
        rows += [_row(case.name, v, per[v]) for v in variants]
    if len(cases) > 1:
        rows += [_row("all", v, totals[v]) for v in variants]
    return rows


def _fmt(x: float, nd: int = 1) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def format_depth_table(rows: Sequence[dict]) -> str:
    """The benchmark as a text table, with the issue's targets and goals underneath."""
    head = (f"{'case':<6} {'setting':<15} {'fr':>3} {'hands':>5} {'wrist m':>11} "
            f"{'px med%':>7} {'p95%':>6} {'>10%':>5} {'valid%':>6} "
            f"{'wr med':>6} {'wr p95':>6} {'found%':>6} {'roi ms':>7} {'max':>6} {'cpu':>6} "
            f"{'dense ms':>8} {'cpu':>6}")
    lines = ["Depth (TriVP): simulated 800x800 episodes vs exact range maps; hands = wearer's",
             head, "-" * len(head)]
    for r in rows:
        wr = r.get("wrist_range_m")
        span = f"{wr[0]:.2f}-{wr[1]:.2f}" if wr else "—"
        lines.append(
            f"{r['case']:<6} {r['matcher']:<15} {r['frames']:>3} {r['hands']:>5} {span:>11} "
            f"{_fmt(r['hand_med_pct'], 2):>7} {_fmt(r['hand_p95_pct'], 2):>6} {_fmt(r['hand_gross_pct'], 2):>5} "
            f"{_fmt(r['valid_pct']):>6} {_fmt(r['wrist_med_mm'], 2):>6} {_fmt(r['wrist_p95_mm'], 2):>6} "
            f"{_fmt(r['wrist_found_pct'], 0):>6} {_fmt(r['roi_ms']):>7} {_fmt(r['roi_ms_max']):>6} "
            f"{_fmt(r['roi_cpu_ms']):>6} {_fmt(r['dense_ms'], 0):>8} {_fmt(r['dense_cpu_ms'], 0):>6}")
    t = TARGETS
    lines.append("-" * len(head))
    lines.append(f"target/goal: px med ≤ {t['hand_med_pct'][0]}/{t['hand_med_pct'][1]} %, wrist "
                 f"≤ {t['wrist_med_mm'][0]:.0f}/{t['wrist_med_mm'][1]:.0f} mm median and "
                 f"{t['wrist_p95_mm'][0]:.0f}/{t['wrist_p95_mm'][1]:.0f} mm p95, valid ≥ "
                 f"{t['valid_pct'][0]:.0f}/{t['valid_pct'][1]:.0f} %, ROI (2 hands) ≤ "
                 f"{t['roi_ms'][0]:.0f}/{t['roi_ms'][1]:.0f} ms, dense ≤ {t['dense_ms'][0]:.0f}/"
                 f"{t['dense_ms'][1]:.0f} ms")
    if rows:
        lines.append(f"times: median over frames of the wall clock (ROI: best of {ROI_REPEATS} runs) and of "
                     f"this process's CPU time, {rows[-1]['threads']} OpenCV threads; load average "
                     f"{rows[-1]['load_avg']} at the end")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- figure
def _colourise(rng: NDArray, lo: float = 0.2, hi: float = 4.0) -> NDArray[np.uint8]:
    """Inverse-depth colouring (near: warm), NaN black."""
    with np.errstate(invalid="ignore"):
        inv = (1.0 / np.clip(rng, lo, hi) - 1.0 / hi) / (1.0 / lo - 1.0 / hi)
    inv = np.nan_to_num(inv, nan=0.0)
    img = cv2.applyColorMap(np.clip(inv * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~np.isfinite(rng)] = 0
    return img


def write_depth_figure(path: str | Path, case: BenchCase | None = None, index: int | None = None) -> dict:
    """A PNG of one frame: MID image with the hands' wrist ranges, fused dense depth, and the
    ROI depth of the hands over the image (colour scale: inverse range, 0.2–4 m).

    Args:
        path: the PNG to write.
        case: the episode (default: the quick case).
        index: the frame (default: the case's first).

    Returns:
        Facts about the frame (wrist ranges estimated and true, dense coverage).
    """
    case = case or default_cases(quick=True)[0]
    index = case.frames[0] if index is None else index
    ep = Episode(case.sim)
    outs, states = ep.render(ep.renderer(), index)
    images = {k: o.image for k, o in outs.items()}
    rig = DepthRig(ep.device.calibration)
    dd = dense_depth(images, rig)
    reqs = truth_requests(ep, index, states)
    rois = roi_depth(images, reqs, rig)
    mid = images["mid"].copy()
    overlay = (0.45 * images["mid"]).astype(np.uint8)
    facts = {"frame": index, "dense_valid_pct": round(100 * float(np.isfinite(dd.range).mean()), 1), "hands": []}
    for res in rois:
        u0, v0 = res.origin
        h, w = res.range.shape
        if h and w:
            col = _colourise(res.range)
            sel = np.isfinite(res.range)
            overlay[v0:v0 + h, u0:u0 + w][sel] = col[sel]
        b = [int(round(x)) for x in res.request.bbox]
        cv2.rectangle(mid, (b[0], b[1]), (b[2], b[3]), (255, 255, 255), 2)
        u, v = res.request.point
        cv2.circle(mid, (int(round(u)), int(round(v))), 5, (0, 0, 255), -1)
        true_r = float(outs["mid"].range[int(round(v)), int(round(u))])
        cv2.putText(mid, f"{res.point.range_m * 100:.1f} cm", (b[0], min(b[3] + 22, mid.shape[0] - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        cv2.putText(mid, f"(true {true_r * 100:.1f})", (b[0], min(b[3] + 42, mid.shape[0] - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        facts["hands"].append({"range_m": round(res.point.range_m, 4), "true_m": round(true_r, 4),
                               "status": res.status})
    panels = [mid, _colourise(dd.range), overlay]
    titles = ["MID fisheye + wrist range (ROI)", "fused dense range (keyframe)", "ROI depth of the hands"]
    for p, t in zip(panels, titles):
        cv2.putText(p, t, (12, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    # The colour bar, even in inverse range like the colouring, labelled in metres.
    inv = np.linspace(1 / 0.2, 1 / 4.0, 600)
    bar_img = _colourise(1.0 / inv[None, :].repeat(24, 0))
    strip = np.zeros((60, sum(p.shape[1] for p in panels), 3), np.uint8)
    strip[8:32, 20:620] = bar_img
    for r in (0.2, 0.3, 0.5, 1.0, 4.0):
        x = 20 + int(round((1 / 0.2 - 1 / r) / (1 / 0.2 - 1 / 4.0) * 599))
        cv2.putText(strip, f"{r:g} m", (min(x, 590), 52), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    fig = np.vstack([np.hstack(panels), strip])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), fig, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return facts
