"""``megovista import``: command-line arguments -> the typed options of each importer."""

from __future__ import annotations

import argparse
from pathlib import Path

from megovista_core.errors import InputError
from megovista_core.importers.output import ImportReport
from megovista_core.importers.rig_conversion import ConversionPolicy
from megovista_core.progress import progress_printer

FORMATS = ("euroc", "asl", "tumvi", "kitti", "aria")


def _names(text: str | None, default: tuple[str, ...]) -> tuple[str, ...]:
    if not text:
        return default
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if any("=" in s for s in names):
        raise InputError(f"--cameras {text!r}: give the names of cam0,cam1,... (e.g. mid,right)",
                         field="--cameras", rule="comma-separated names, mid first")
    return names


def _mapping(text: str | None) -> dict[str, str] | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        if "=" not in item:
            raise InputError(f"--cameras {text!r}: expected NAME=LABEL pairs", field="--cameras",
                             rule="e.g. mid=slam-front-left,right=slam-front-right")
        k, v = (s.strip() for s in item.split("=", 1))
        out[k] = v
    return out


def _policy(a: argparse.Namespace, names: tuple[str, ...] = ("mid", "left", "right")
            ) -> ConversionPolicy:
    size = getattr(a, "size", None)
    return ConversionPolicy(sizes={n: tuple(size) for n in names} if size else {})


def _path(v: str | None) -> Path | None:
    return Path(v) if v else None


def run_import(fmt: str, src: Path, out: Path, a: argparse.Namespace) -> ImportReport:
    """Run one importer with the command line's arguments.

    Raises:
        InputError: a bad argument or input.
    """
    if out.suffix.lower() != ".mcap":
        raise InputError(f"the output {out} must be a .mcap file", topic=str(out),
                         rule="OUT.mcap")
    only = {"calibration": ("euroc", "asl", "tumvi"), "imu_calibration": ("euroc", "asl", "tumvi"),
            "ground_truth": ("euroc", "asl", "tumvi"), "imu": ("aria",), "detections": ("aria",)}
    for key, fmts in only.items():
        if getattr(a, key, None) and fmt not in fmts:
            raise InputError(f"--{key.replace('_', '-')} applies to {'/'.join(fmts)}, not {fmt}",
                             field=f"--{key.replace('_', '-')}", rule="an option of another format")
    progress = progress_printer("import")
    ref = _path(getattr(a, "reference", None))
    max_frames = getattr(a, "max_frames", None)
    image_format = getattr(a, "image_format", "png")
    if fmt in ("euroc", "asl", "tumvi"):
        from megovista_core.importers.asl import AslImportOptions, import_asl

        flavour = "tumvi" if fmt == "tumvi" else "euroc"
        opts = AslImportOptions(flavour=flavour,
                                camera_names=_names(getattr(a, "cameras", None), ("mid", "left")),
                                calibration=_path(getattr(a, "calibration", None)),
                                imu_calibration=_path(getattr(a, "imu_calibration", None)),
                                ground_truth=_path(getattr(a, "ground_truth", None)),
                                image_format=image_format, max_frames=max_frames,
                                policy=_policy(a))
        return import_asl(src, out, ref, opts, progress)
    if fmt == "kitti":
        from megovista_core.importers.kitti import KittiImportOptions, import_kitti

        opts_k = KittiImportOptions(fps=float(getattr(a, "fps", 10.0) or 10.0),
                                    image_format=image_format, max_frames=max_frames,
                                    policy=_policy(a))
        return import_kitti(src, out, ref, opts_k, progress)
    if fmt == "aria":
        from megovista_core.importers.aria import AriaImportOptions, import_aria

        opts_a = AriaImportOptions(cameras=_mapping(getattr(a, "cameras", None)),
                                   imu=getattr(a, "imu", None),
                                   detections=_path(getattr(a, "detections", None)),
                                   write_detections=not getattr(a, "no_detections", False),
                                   image_format=image_format, max_frames=max_frames,
                                   policy=_policy(a))
        return import_aria(src, out, ref, opts_a, progress)
    raise InputError(f"unknown import format {fmt!r}", field="format",
                     rule=f"one of {', '.join(FORMATS)}")
