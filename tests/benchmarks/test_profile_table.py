"""The bench's profile table: the decode floor of an episode, the per-stage rows and the whole."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.profile_table import decode_floor, format_profile_table, profile_rows
from megovista_core.recording.reader import Recording


def test_the_decode_floor_extrapolates_the_timed_images_to_every_image(tiny_episode: Path) -> None:
    rec = tiny_episode / "recording.mcap"
    with Recording(rec) as r:
        n, cams = r.num_frames, len(r.camera_names)
    floor = decode_floor(rec, sample_frames=10)
    assert floor["frames"] == n and floor["cameras"] == cams == 3
    assert floor["sampled_images"] == 10 * cams
    assert floor["ms_per_image"] > 0
    assert floor["floor_s"] == pytest.approx(floor["ms_per_image"] * n * cams / 1e3, rel=0.01, abs=0.01)


def _manifest(wall: float, cpu: float, cpus: int, images: int, decode: float, peak_gib: float) -> dict:
    return {"wall_time_s": wall, "cpu_time_s": cpu, "cpus": cpus, "decode": {"images": images, "cpu_s": decode},
            "peak_rss_bytes": int(peak_gib * 2**30)}


def test_the_profile_sums_the_stages_and_compares_the_whole_with_the_floor() -> None:
    manifests = {"ingest": _manifest(2.0, 1.9, 2, 300, 0.8, 0.25),
                 "head": _manifest(10.0, 9.5, 1, 450, 1.2, 1.5),
                 "detect": _manifest(3.0, 2.5, 1, 0, 0.0, 0.5)}
    prof = profile_rows(manifests, 12.0, {"floor_s": 1.5, "ms_per_image": 5.0})
    assert prof["stages"]["head"] == {"wall_s": 10.0, "cpu_s": 9.5, "cpus": 1, "decode_images": 450,
                                      "decode_s": 1.2, "peak_gib": 1.5}
    e = prof["episode"]
    assert e["end_to_end_s"] == 12.0 and e["stage_wall_sum_s"] == 15.0  # head beside detect
    assert e["cpu_s"] == pytest.approx(13.9) and e["decode_images"] == 750 and e["decode_s"] == pytest.approx(2.0)
    assert e["peak_gib"] == 1.5 and e["ratio_to_floor"] == 8.0
    text = format_profile_table({"ep-d0-0": prof})
    rows = {line.split()[1]: line.split() for line in text.splitlines() if line.startswith("ep-d0-0")}
    assert set(rows) == {"ingest", "head", "detect", "whole"}
    assert rows["head"][2:8] == ["10.0", "9.5", "1", "450", "1.2", "1.50"]
    assert rows["whole"][2:6] == ["12.0", "13.9", "—", "750"]
    assert "8.0x the floor" in text


def test_manifests_without_the_profile_fields_show_dashes() -> None:
    prof = profile_rows({"head": {"wall_time_s": 4.0, "peak_rss_bytes": 2**30}}, 4.0, {"floor_s": 0.0})
    assert prof["episode"]["ratio_to_floor"] is None and prof["episode"]["cpu_s"] is None
    assert "—" in format_profile_table({"old": prof})
