"""Exports of a label folder (DESIGN 4.4) into formats users have (DESIGN 9 ``megovista export``).

============== ============================================ ===================================
format         what                                         output
============== ============================================ ===================================
lerobot        LeRobot v2.1 dataset: Parquet frames + meta  a folder
egodex-hdf5    EgoDex-layout HDF5: per-joint 4×4 transforms a ``.hdf5`` file
foxglove-mcap  MCAP with Foxglove schemas (+ MID images)    a ``.mcap`` file
rerun          Rerun recording (+ MID images)               a ``.rrd`` file
============== ============================================ ===================================

``lerobot`` needs ``pyarrow``, ``egodex-hdf5`` ``h5py`` and ``rerun`` ``rerun-sdk`` (the
``export`` extra); ``foxglove-mcap`` needs only the core. Each is imported when it is used.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from megovista_core.errors import InputError
from megovista_core.labels.exports.labelset import LabelSet, RecordingInfo, load_labels


@dataclass(frozen=True)
class ExportFormat:
    """One export: its function (``module:function``), output kind and the package it needs.

    Attributes:
        name: the CLI/API name. target: ``dir`` or ``file``. suffix: the file's suffix.
        function: ``module:function`` taking ``(labels, out, **options)``.
        requires: the import the export needs (None: the core only).
        media_type: of the file (or the zip of the folder) served by the API.
        images: accepts a recording for the MID images.
    """

    name: str
    target: str
    suffix: str
    function: str
    requires: str | None
    media_type: str
    images: bool = False


FORMATS: dict[str, ExportFormat] = {f.name: f for f in (
    ExportFormat("lerobot", "dir", "", "megovista_core.labels.exports.lerobot:export_lerobot",
                 "pyarrow", "application/zip"),
    ExportFormat("egodex-hdf5", "file", ".hdf5", "megovista_core.labels.exports.egodex:export_egodex",
                 "h5py", "application/x-hdf5"),
    ExportFormat("foxglove-mcap", "file", ".mcap",
                 "megovista_core.labels.exports.foxglove:export_foxglove", None,
                 "application/octet-stream", images=True),
    ExportFormat("rerun", "file", ".rrd", "megovista_core.labels.exports.rerun_rrd:export_rerun",
                 "rerun", "application/octet-stream", images=True),
)}


def export_format(name: str) -> ExportFormat:
    """The format called ``name``.

    Raises:
        InputError: an unknown format.
    """
    if name not in FORMATS:
        raise InputError(f"unknown export format {name!r}", field="format",
                         rule=f"one of {', '.join(FORMATS)}")
    return FORMATS[name]


def check_available(fmt: ExportFormat) -> None:
    """Raise :class:`InputError` when the package the export needs is not installed."""
    if fmt.requires is None:
        return
    try:
        importlib.import_module(fmt.requires)
    except ImportError as e:
        raise InputError(f"the {fmt.name} export needs {fmt.requires!r}, which is not installed "
                         f"({e}); install megovista[export]", field="format",
                         rule="export dependencies (the export extra)") from None


def export_labels(fmt: str, labels: str | Path | LabelSet, out: str | Path, *,
                  recording: str | Path | None = None, **options: Any) -> dict[str, Any]:
    """Export a label folder.

    Args:
        fmt: a name of :data:`FORMATS`.
        labels: the label folder (or one already loaded).
        out: the folder (``lerobot``) or file to write.
        recording: the episode's recording, for the MID camera's intrinsics (``egodex-hdf5``)
            and images (``foxglove-mcap``, ``rerun``).
        **options: passed to the export (``task`` for lerobot, ``image_every`` for the image
            formats).

    Returns:
        The export's summary, with ``out``.

    Raises:
        InputError: an unknown format, a missing dependency, a bad label folder or recording,
            or a recording given to a format that takes none.
    """
    f = export_format(fmt)
    check_available(f)
    ls = labels if isinstance(labels, LabelSet) else load_labels(labels)
    kwargs = dict(options)
    if recording is not None:
        if f.name == "lerobot":
            raise InputError("the lerobot export takes no recording", field="--recording",
                             rule="recordings serve egodex-hdf5, foxglove-mcap and rerun")
        kwargs["recording"] = RecordingInfo.open(recording)
    module, func = f.function.split(":")
    summary = getattr(importlib.import_module(module), func)(ls, Path(out), **kwargs)
    return {**summary, "out": str(out)}


__all__ = ["ExportFormat", "FORMATS", "LabelSet", "RecordingInfo", "check_available",
           "export_format", "export_labels", "load_labels"]
