"""The profile table of ``megovista bench`` (issue 15): where an episode's time goes.

Per scored episode and stage: wall time, CPU time (user + system of the process that ran it,
every thread), the CPUs it was given, the images it decoded and the CPU time decoding them took,
and its peak resident memory — all from the stage manifests
(:func:`megovista_core.stage.run_stage`). Per episode: the end-to-end wall time of the run, and
its ratio to the episode's **decode floor**, the CPU time to decode every image of every camera
once (to grey, as the issue measures it): :func:`decode_floor` times the decoding of frames
spread over the episode with the recording reader and extrapolates to all of them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from megovista_core.recording.reader import Recording

STAGE_COLUMNS = ("wall s", "CPU s", "CPUs", "images", "decode s", "peak GiB")


def decode_floor(recording: Path, sample_frames: int = 60) -> dict[str, Any]:
    """The CPU seconds to decode every image of ``recording`` once, to grey.

    Args:
        recording: the recording.
        sample_frames: frames timed (spread evenly; every camera of each).

    Returns:
        ``frames``, ``cameras``, ``sampled_images``, ``ms_per_image`` and ``floor_s``
        (``ms_per_image`` × frames × cameras / 1000).
    """
    with Recording(recording) as rec:
        n, cams = rec.num_frames, list(rec.camera_names)
        picks = np.unique(np.linspace(0, n - 1, min(n, sample_frames)).round().astype(int))
        cpu, count = 0.0, 0
        for i in picks:
            frame = rec.frame(int(i))
            for c in cams:
                buf = np.frombuffer(frame.encoded(c), np.uint8)
                t0 = time.thread_time()
                cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
                cpu += time.thread_time() - t0
                count += 1
    per_image = cpu / max(count, 1)
    return {"frames": n, "cameras": len(cams), "sampled_images": count,
            "ms_per_image": round(1e3 * per_image, 3), "floor_s": round(per_image * n * len(cams), 2)}


def profile_rows(manifests: Mapping[str, Mapping[str, Any]], end_to_end_s: float,
                 floor: Mapping[str, Any]) -> dict[str, Any]:
    """One episode's profile from its stage manifests (plan order).

    Args:
        manifests: stage -> its manifest.
        end_to_end_s: the wall time of the whole run (ingest to the last stage).
        floor: :func:`decode_floor` of the episode.

    Returns:
        ``stages`` (stage -> ``wall_s``, ``cpu_s``, ``cpus``, ``decode_images``, ``decode_s``,
        ``peak_gib``) and ``episode`` (``end_to_end_s``, the sums over the stages, the largest
        peak, ``floor_s`` and ``ratio_to_floor``).
    """
    stages = {}
    for name, m in manifests.items():
        dec = m.get("decode") or {}
        stages[name] = {"wall_s": m.get("wall_time_s"), "cpu_s": m.get("cpu_time_s"), "cpus": m.get("cpus"),
                        "decode_images": dec.get("images"), "decode_s": dec.get("cpu_s"),
                        "peak_gib": round(m.get("peak_rss_bytes", 0) / 2**30, 3)}

    def total(key: str) -> float | int | None:
        vals = [s[key] for s in stages.values() if s[key] is not None]
        if not vals:
            return None
        return int(sum(vals)) if all(isinstance(v, int) for v in vals) else round(float(sum(vals)), 3)

    floor_s = float(floor.get("floor_s") or 0.0)
    episode = {"end_to_end_s": round(end_to_end_s, 2), "stage_wall_sum_s": total("wall_s"),
               "cpu_s": total("cpu_s"), "decode_images": total("decode_images"), "decode_s": total("decode_s"),
               "peak_gib": max((s["peak_gib"] for s in stages.values()), default=0.0),
               "floor_s": floor_s, "floor_ms_per_image": floor.get("ms_per_image"),
               "ratio_to_floor": round(end_to_end_s / floor_s, 2) if floor_s > 0 else None}
    return {"stages": stages, "episode": episode}


def _cell(v: Any, digits: int = 1) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def format_profile_table(profiles: Mapping[str, Mapping[str, Any]]) -> str:
    """The profile table of every episode: a row per stage, then the episode's whole."""
    head = f"{'episode':<14}{'stage':<8}" + "".join(f"{c:>10}" for c in STAGE_COLUMNS)
    lines = ["Profile (per stage: wall, CPU of its process, CPUs given, images decoded and their decode "
             "CPU, peak memory; whole: end to end, sums, and the ratio to the decode floor)", head,
             "-" * len(head)]
    for ep, prof in profiles.items():
        for name, s in prof["stages"].items():
            vals = (s["wall_s"], s["cpu_s"], s["cpus"], s["decode_images"], s["decode_s"], s["peak_gib"])
            lines.append(f"{ep:<14}{name:<8}" + "".join(f"{_cell(v, 2 if i == 5 else 1):>10}"
                                                         for i, v in enumerate(vals)))
        e = prof["episode"]
        vals = (e["end_to_end_s"], e["cpu_s"], None, e["decode_images"], e["decode_s"], e["peak_gib"])
        lines.append(f"{ep:<14}{'whole':<8}" + "".join(f"{_cell(v, 2 if i == 5 else 1):>10}"
                                                       for i, v in enumerate(vals))
                     + f"   floor {_cell(e['floor_s'])} s ({_cell(e['floor_ms_per_image'], 2)} ms/image), "
                       f"end to end {_cell(e['ratio_to_floor'])}x the floor; stage walls sum to "
                       f"{_cell(e['stage_wall_sum_s'])} s")
    return "\n".join(lines)
