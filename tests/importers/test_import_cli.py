"""``megovista import FORMAT SRC OUT``: exit codes, reports, option routing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from megovista_core.cli import main
from megovista_core.recording.reader import Recording

from .conftest import ARIA_GEN2, aria_available
from .synth import AslDataset, KittiDataset


def test_import_euroc_with_reference(asl_radtan: AslDataset, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rec.mcap"
    assert main(["import", "euroc", str(asl_radtan.root / "mav0"), str(out), "--reference",
                 str(tmp_path / "ref"), "--max-frames", "8", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames"] == 8 and rep["format"] == "euroc" and rep["reference"]
    assert rep["validation"]["num_frames"] == 8
    assert (tmp_path / "ref" / "head_cluster.tum").is_file()
    assert main(["validate", str(out)]) == 0


def test_import_camera_names_and_image_format(asl_radtan: AslDataset, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rec.mcap"
    assert main(["import", "asl", str(asl_radtan.root), str(out), "--cameras", "mid,right",
                 "--image-format", "jpeg", "--max-frames", "3", "--size", "200x140"]) == 0
    text = capsys.readouterr().out
    assert "right  <- cam1" in text
    with Recording(out) as rec:
        assert rec.camera_names == ["mid", "right"]
        assert rec.frame(0).image_format("mid") == "jpeg"
        assert (rec.calibration.mid.model.width, rec.calibration.mid.model.height) == (200, 140)


def test_import_kitti_and_bad_arguments(kitti_small: KittiDataset, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["import", "kitti", str(kitti_small.root), str(tmp_path / "k.mcap"),
                 "--reference", str(tmp_path / "ref")]) == 0
    capsys.readouterr()
    # Options of another format, a non-.mcap output, a missing folder: exit 2, named.
    assert main(["import", "kitti", str(kitti_small.root), str(tmp_path / "x.mcap"),
                 "--calibration", "camchain.yaml"]) == 2
    assert "--calibration" in capsys.readouterr().err
    assert main(["import", "kitti", str(kitti_small.root), str(tmp_path / "x.bag")]) == 2
    assert ".mcap" in capsys.readouterr().err
    assert main(["import", "euroc", str(tmp_path / "none"), str(tmp_path / "x.mcap")]) == 2
    assert "mav0/cam0" in capsys.readouterr().err
    assert main(["import", "euroc", str(kitti_small.root), str(tmp_path / "x.mcap"),
                 "--cameras", "mid=cam0"]) == 2


@pytest.mark.realdata
@pytest.mark.skipif(not aria_available(), reason="needs projectaria_tools and ../shared/realdata/aria/")
def test_import_aria_two_cameras(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "a.mcap"
    assert main(["import", "aria", str(ARIA_GEN2), str(out), "--cameras",
                 "mid=slam-front-left,right=slam-front-right", "--no-detections",
                 "--max-frames", "3"]) == 0
    text = capsys.readouterr().out
    assert "KB4 refit error rms" in text and "detections" not in text
    with Recording(out) as rec:
        assert rec.camera_names == ["mid", "right"] and rec.num_frames == 3
