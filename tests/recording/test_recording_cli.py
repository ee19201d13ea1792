"""``megovista validate FILE``: exit 0 with a summary, exit 2 with the InputError."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest

from megovista_core.camera.rig import RigCalibration
from megovista_core.cli import main

from .conftest import RawRecording


def test_validate_good_recording(calib3: RigCalibration, write_recording: Callable[..., Path],
                                 capsys: pytest.CaptureFixture[str]) -> None:
    p = write_recording(calib3, n_frames=4, n_imu=10)
    assert main(["validate", str(p)]) == 0
    out = capsys.readouterr().out
    assert "valid MEgoVista recording" in out and "4 at 60.00 fps" in out and "unit-test" in out


def test_validate_bad_recording_exits_2(raw: RawRecording, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    raw.drop_topic("/cam/right")
    p = raw.write(tmp_path / "bad.mcap")
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "topic /cam/right" in err and "rule: " in err


def test_validate_missing_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", str(tmp_path / "none.mcap")]) == 2
    assert "must exist" in capsys.readouterr().err
