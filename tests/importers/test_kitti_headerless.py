"""The headerless ``calib.txt`` variant (bare rows of 12 numbers, P0, P1, … in order)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from megovista_core.cli import main
from megovista_core.errors import InputError
from megovista_core.geometry.se3 import Rigid3
from megovista_core.importers.kitti import (CALIB_HEADERLESS, CALIB_NAMED, KittiImportOptions,
                                            import_kitti, read_calib_variant)
from megovista_core.recording.reader import Recording
from megovista_core.recording.validate import validate_recording

from .conftest import REALDATA, Imported, rigid_close
from .synth import KittiDataset

KITTI_SEQ2 = REALDATA / "kitti_seq2"


def _headerless(src: Path, dst: Path, keep: tuple[str, ...] = ("P0", "P1")) -> Path:
    shutil.copytree(src, dst)
    rows = {ln.split(":")[0].strip(): ln.split(":", 1)[1].strip()
            for ln in (dst / "calib.txt").read_text().splitlines() if ln.strip()}
    (dst / "calib.txt").write_text("".join(rows[k] + "\n" for k in keep))
    return dst


def test_headerless_rows_are_p0_p1_in_order(tmp_path: Path) -> None:
    p = tmp_path / "calib.txt"
    p.write_text("1 0 2 0 0 1 3 0 0 0 1 0\n\n1 0 2 -0.5 0 1 3 0 0 0 1 0")  # no final newline
    calib, variant = read_calib_variant(p)
    assert variant == CALIB_HEADERLESS and list(calib) == ["P0", "P1"]
    assert calib["P1"].shape == (3, 4) and calib["P1"][0, 3] == -0.5
    p.write_text("P0: 1 0 2 0 0 1 3 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert read_calib_variant(p)[1] == CALIB_NAMED


@pytest.mark.parametrize("text,field", [
    ("1 0 2 0 0 1 3 0 0 0 1 0\n1 0 2 0 0 1 3 0 0 0 1\n", "P1 (line 2)"),   # 11 numbers
    ("P0: 1 0 2 0 0 1 3 0 0 0 1 0\n1 0 2 0 0 1 3 0 0 0 1 0\n", "line 2"),   # a mix
    ("1 0 2 0 0 1 x 0 0 0 1 0\n", "line 1"),                                # not numeric
    ("\n\n", "line 1"),                                                     # empty
])
def test_malformed_headerless_files_name_the_row(tmp_path: Path, text: str, field: str) -> None:
    p = tmp_path / "calib.txt"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_calib_variant(p)
    assert e.value.field == field and e.value.topic == str(p)


def test_headerless_import_equals_the_named_one(kitti_small: KittiDataset,
                                                kitti_small_import: Imported,
                                                tmp_path: Path) -> None:
    root = _headerless(kitti_small.root, tmp_path / "seq")
    rep = import_kitti(root, tmp_path / "rec.mcap", tmp_path / "ref")
    assert any("headerless" in n and "P0, P1" in n for n in rep.notes)
    assert any("named rows" in n for n in kitti_small_import.report.notes)
    with Recording(tmp_path / "rec.mcap") as a, Recording(kitti_small_import.recording) as b:
        for n in ("mid", "right"):
            assert np.allclose(a.calibration[n].model.params, b.calibration[n].model.params,
                               atol=1e-12)
            assert rigid_close(a.calibration[n].cam_from_rig, b.calibration[n].cam_from_rig,
                               1e-12)
        assert np.array_equal(a.frame(3).image("right"), b.frame(3).image("right"))
    assert rigid_close(a.calibration["right"].cam_from_rig,
                       Rigid3(np.eye(3), np.array([-kitti_small.baseline_m, 0, 0])), 1e-12)


def test_headerless_two_rows_serve_the_colour_pair(kitti_small: KittiDataset,
                                                   tmp_path: Path) -> None:
    root = _headerless(kitti_small.root, tmp_path / "seq")
    for a, b in (("image_0", "image_2"), ("image_1", "image_3")):
        (root / a).rename(root / b)
    rep = import_kitti(root, tmp_path / "rec.mcap", None, KittiImportOptions(max_frames=3))
    assert rep.camera_map == {"mid": "image_2", "right": "image_3"}
    assert any("P0/P1 used" in n for n in rep.notes)


def test_cli_says_which_variant_it_read(kitti_small: KittiDataset, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    root = _headerless(kitti_small.root, tmp_path / "seq")
    assert main(["import", "kitti", str(root), str(tmp_path / "k.mcap"), "--max-frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "calib.txt: headerless variant (2 rows of 12 numbers, taken as P0, P1 in order)" in out
    (root / "calib.txt").write_text("1 2 3\n")
    assert main(["import", "kitti", str(root), str(tmp_path / "x.mcap")]) == 2
    assert "12" in capsys.readouterr().err


@pytest.mark.realdata
@pytest.mark.skipif(not (KITTI_SEQ2 / "calib.txt").is_file(),
                    reason="needs ../shared/realdata/kitti_seq2/ (a real headerless calib.txt)")
def test_real_headerless_kitti_sequence(tmp_path: Path) -> None:
    calib, variant = read_calib_variant(KITTI_SEQ2 / "calib.txt")
    assert variant == CALIB_HEADERLESS and list(calib) == ["P0", "P1"]
    rep = import_kitti(KITTI_SEQ2, tmp_path / "rec.mcap", None, KittiImportOptions(max_frames=3))
    assert rep.camera_map == {"mid": "image_l", "right": "image_r"}
    assert any("headerless" in n for n in rep.notes)
    s = validate_recording(tmp_path / "rec.mcap")
    assert s.num_frames == 3 and s.cameras == ["mid", "right"]
    with Recording(tmp_path / "rec.mcap") as rec:
        baseline = float(np.linalg.norm(rec.calibration["right"].cam_from_rig.t))
    # P1's t_x = -fx * b: -386.1448 / 718.856
    assert baseline == pytest.approx(386.1448 / 718.856, abs=1e-9)
