"""The benchmark's episodes: held-out-style simulated captures over two days, cached.

Each capture day has a hand-eye calibration capture and scored episodes with a bystander.
Episodes are deterministic per configuration; a cached one is reused when its recorded
configuration matches.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from megovista_core.progress import Progress, silent
from megovista_core.sim.episode import SimConfig, simulate_episode


@dataclass(frozen=True)
class BenchEpisode:
    """name: folder name. day: capture day. calibration: a hand-eye capture. cfg: what to simulate."""

    name: str
    day: int
    calibration: bool
    cfg: SimConfig


def bench_plan(quick: bool) -> list[BenchEpisode]:
    """Calibration captures and scored episodes for two capture days.

    Full: 3 scored episodes of 40 s at 800×800 and 60 fps (two on day 0, one on day 1), 20 s
    calibration captures. Quick: the same shape at 4 s and 320×320.
    """
    seconds, calib_seconds, size = (4.0, 4.0, 320) if quick else (40.0, 20.0, 800)
    base = SimConfig(seconds=seconds, width=size, height=size, bystanders=1)
    plan = []
    for day in (0, 1):
        plan.append(BenchEpisode(f"calib-d{day}", day, True,
                                 replace(base, seed=900 + day, day=day, seconds=calib_seconds,
                                         calibration_capture=True, bystanders=0)))
    for seed, day in ((101, 0), (102, 0), (103, 1)):
        plan.append(BenchEpisode(f"ep{seed}-d{day}", day, False, replace(base, seed=seed, day=day)))
    return plan


def _content(cfg: dict) -> dict:
    """The configuration fields that decide an episode's content: the defaults filled in for
    fields an older cache did not record, the rendering process count left out."""
    full = {**asdict(SimConfig()), **cfg}
    full.pop("workers", None)
    return json.loads(json.dumps(full))


def ensure_episode(ep: BenchEpisode, root: Path, progress: Progress = silent) -> Path:
    """The episode's folder under ``root``, simulated unless an identical one is cached."""
    out = root / ep.name
    meta = out / "simulation.json"
    want = _content(asdict(ep.cfg))
    if meta.exists() and (out / "recording.mcap").exists():
        if _content(json.loads(meta.read_text()).get("config") or {}) == want:
            return out
    simulate_episode(ep.cfg, out, progress=progress)
    return out
