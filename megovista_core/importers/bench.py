"""Benchmark of the importers on real Aria clips: FISHEYE624 → KB4 refit error, import time.

``bench_aria(paths)`` returns one row per SLAM camera (refit RMS / p99 / max over every valid
pixel, the valid field of view, refit time) and per file (import wall time, frames);
``format_rows`` prints them as a table. Nothing here runs in a unit test.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any, Iterable

from megovista_core.importers.resample import in_bounds, in_circle, refit_kb4
from megovista_core.importers.source_cameras import Fisheye624


def bench_aria(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """Refit every FISHEYE624 SLAM camera of each clip and import each clip once.

    Args:
        paths: Aria ``.vrs`` files.

    Returns:
        Rows: ``{"file", "camera", "rms_px", "p99_px", "max_px", "fov_deg", "fit_s"}`` per
        camera, then ``{"file", "camera": "(import)", "frames", "import_s"}`` per file.
    """
    from projectaria_tools.core import data_provider

    from megovista_core.importers.aria import import_aria

    rows: list[dict[str, Any]] = []
    for path in map(Path, paths):
        p = data_provider.create_vrs_data_provider(str(path))
        dc = p.get_device_calibration()
        for label in dc.get_camera_labels():
            c = dc.get_camera_calib(label)
            if "slam" not in label or str(c.get_model_name()).split(".")[-1] != "FISHEYE624":
                continue
            w, h = (int(x) for x in c.get_image_size())
            m = Fisheye624.from_aria_params(c.get_projection_params(), w, h)
            r = c.get_valid_radius()
            region = in_circle(w, h, m.cx, m.cy, float(r)) if r else in_bounds(w, h)
            t0 = time.perf_counter()
            _, rep = refit_kb4(m, region)
            rows.append({"file": path.name, "camera": label, "rms_px": rep.rms_px,
                         "p99_px": rep.p99_px, "max_px": rep.max_px,
                         "fov_deg": 2 * rep.theta_max_deg, "fit_s": time.perf_counter() - t0})
        with tempfile.TemporaryDirectory(prefix="megovista-bench-") as tmp:
            t0 = time.perf_counter()
            rep_i = import_aria(path, Path(tmp) / "bench.mcap")
            rows.append({"file": path.name, "camera": "(import)", "frames": rep_i.frames,
                         "import_s": time.perf_counter() - t0})
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The rows of :func:`bench_aria` as a text table."""
    lines = [f"{'file':<48} {'camera':<18} {'rms px':>7} {'p99 px':>7} {'max px':>7} "
             f"{'fov':>6} {'time s':>7}"]
    for r in rows:
        if r["camera"] == "(import)":
            lines.append(f"{r['file']:<48} {'import, ' + str(r['frames']) + ' frames':<18} "
                         f"{'':>7} {'':>7} {'':>7} {'':>6} {r['import_s']:7.2f}")
        else:
            lines.append(f"{r['file']:<48} {r['camera']:<18} {r['rms_px']:7.3f} "
                         f"{r['p99_px']:7.3f} {r['max_px']:7.3f} {r['fov_deg']:6.1f} "
                         f"{r['fit_s']:7.2f}")
    return "\n".join(lines)
