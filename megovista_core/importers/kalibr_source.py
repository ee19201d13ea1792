"""A Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` (+ ``imu.yaml``) as a foreign rig.

:func:`megovista_core.camera.kalibr.import_kalibr_camchain` reads the chain (extrinsics,
``T_cam_imu``, time shift, IMU noise) and accepts only ``pinhole`` + ``equidistant`` cameras,
which are KB4 already. Importers also meet ``pinhole`` + ``radtan`` (EuRoC's own Kalibr
calibration) and ``pinhole`` + ``none``: their intrinsics are read here, and the chain is
read by the same reader from a copy of the file in which those cameras' intrinsics are
stand-ins (their extrinsics, IMU and time entries untouched), so one reader interprets every
Kalibr transform and time convention.
"""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from megovista_core.camera.kalibr import import_kalibr_camchain
from megovista_core.camera.kannala_brandt import KannalaBrandt
from megovista_core.errors import InputError
from megovista_core.importers.rig_conversion import SourceCamera, SourceRig
from megovista_core.importers.source_cameras import PinholeRadtan


def _load(path: Path) -> dict[str, Any]:
    try:
        d = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise InputError(f"cannot read Kalibr file: {e}", topic=str(path),
                         rule="file must exist and be readable") from None
    except yaml.YAMLError as e:
        raise InputError(f"Kalibr file is not valid YAML: {e}", topic=str(path),
                         rule="file must be YAML") from None
    if not isinstance(d, Mapping):
        raise InputError("Kalibr camchain is not a mapping of cam0, cam1, ...", topic=str(path),
                         field="(root)", rule="must be a mapping")
    return dict(d)


def _radtan_model(c: Mapping[str, Any], key: str, src: str) -> PinholeRadtan:
    def bad(fieldname: str, rule: str) -> InputError:
        return InputError(f"camera {key} has a bad '{fieldname}'", topic=src,
                          field=f"{key}.{fieldname}", rule=rule)

    intr = c.get("intrinsics")
    if not isinstance(intr, list) or len(intr) != 4:
        raise bad("intrinsics", "must be a list of 4 finite numbers")
    res = c.get("resolution")
    if not isinstance(res, list) or len(res) != 2 or not all(isinstance(x, int) for x in res):
        raise bad("resolution", "must be [width, height], positive integers")
    coeffs = c.get("distortion_coeffs") or []
    if c.get("distortion_model") == "radtan" and len(coeffs) not in (4, 5):
        raise bad("distortion_coeffs", "radtan needs [k1, k2, p1, p2]")
    try:
        return PinholeRadtan(res[0], res[1], *[float(x) for x in intr],
                             np.asarray(coeffs, np.float64))
    except (TypeError, ValueError):
        raise bad("intrinsics", "must be a list of 4 finite numbers") from None


def read_kalibr_rig(camchain: str | Path, imu_yaml: str | Path | None = None,
                    names: Sequence[str] = ("mid", "left", "right")) -> SourceRig:
    """Read a Kalibr calibration as a foreign rig (cameras in their own models).

    Args:
        camchain: ``camchain.yaml`` or ``camchain-imucam.yaml``.
        imu_yaml: optional Kalibr ``imu.yaml`` (noise densities go to ``extra["imu_noise"]``).
        names: our names for ``cam0, cam1, ...`` (``mid`` first).

    Returns:
        The rig; ``imu_from_rig`` is None for a camera-only chain.

    Raises:
        InputError: naming the file and field, for an unsupported model or a bad entry.
    """
    path = Path(camchain)
    src = str(path)
    d = _load(path)
    stand_ins: dict[str, PinholeRadtan] = {}
    sanitised = copy.deepcopy(d)
    for key, c in d.items():
        if not (isinstance(key, str) and key.startswith("cam") and key[3:].isdigit()):
            continue
        if not isinstance(c, Mapping) or c.get("camera_model") != "pinhole":
            continue  # the reader names the problem
        if c.get("distortion_model") in ("radtan", "none"):
            stand_ins[key] = _radtan_model(c, key, src)
            sanitised[key] = dict(c, distortion_model="equidistant",
                                  distortion_coeffs=[0.0, 0.0, 0.0, 0.0])
    if stand_ins:
        with tempfile.TemporaryDirectory(prefix="megovista-kalibr-") as tmp:
            copy_path = Path(tmp) / path.name
            copy_path.write_text(yaml.safe_dump(sanitised, sort_keys=False))
            try:
                rig = import_kalibr_camchain(copy_path, imu_yaml, names)
            except InputError as e:  # name the user's file, not the copy
                raise InputError(e.message.replace(str(copy_path), src), topic=src if e.topic ==
                                 str(copy_path) else e.topic, field=e.field, rule=e.rule) from None
    else:
        rig = import_kalibr_camchain(path, imu_yaml, names)
    cameras: dict[str, SourceCamera] = {}
    for i, name in enumerate(names):
        if name not in rig.cameras:
            break
        key = f"cam{i}"
        cal = rig.cameras[name]
        model: Any = stand_ins.get(key, cal.model)
        if not isinstance(model, (KannalaBrandt, PinholeRadtan)):  # pragma: no cover
            raise InputError(f"camera {key} has an unsupported model", topic=src, field=key)
        cameras[name] = SourceCamera(name, key, model, cal.cam_from_rig)
    return SourceRig(cameras, rig.imu_from_rig, rig.time_offset_ns, dict(rig.extra))
