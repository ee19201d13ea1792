"""Issue 14's done-when: a planted detector failure ends masked or failed, never published as a
wrong label; a clean short episode publishes with nothing masked. A failure may also end held
back before QC: the mano stage's segment step drops observations that jump away and back (the
swap, the offset) from the solve, so those frames are never labelled (``mano.json`` lists them).

One 4 s, 30 fps, 256² episode with a bystander, simulated twice from one seed: clean, and with
the five failure kinds of :mod:`megovista_core.sim.planted` planted in its detections (the
recordings are the same file, so the two runs share their ingest and head stages under one
cache root). A 4 s episode cannot make the IMU route of the fitted-scale gate conclusive and
leaves the stereo seed's uncertainty just above its default limit, so these runs accept the
seed route up to σ = 0.01 (the gate is not what is tested here). "Published" is checked on the
label folder itself: every frame it holds as present is within 30 mm of the truth (wrist, MID
frame), whatever the verdict, so what a reviewer's override would publish is right too.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from megovista_core.labels.hands_table import read_hands_csv
from megovista_core.labels.trajectory import read_tum
from megovista_core.pipeline import local_plan, publish_labels, run_local
from megovista_core.qc.report import read_qc_json
from megovista_core.sim.episode import SimConfig, simulate_episode
from megovista_core.sim.planted import PlantedFailure, read_planted

pytestmark = pytest.mark.slow  # two simulations and two pipelines of a 4 s episode (~2 min)

CLEAN = SimConfig(seed=14, day=0, seconds=4.0, fps=30.0, width=256, height=256, bystanders=1, workers=1)
PLANTS = ("frozen:right:0.8:0.6", "swap:left:1.0:0.5", "missed:right:1.8:0.6",
          "offset:left:2.3:0.6:20,0", "bystander:right:2.8:0.6")
PLAN = local_plan()
SHORT_EPISODE = {"gates": {"max_seed_sigma": 0.01}}
MAX_WRIST_ERROR_MM = 30.0
RUNS: dict[str, dict] = {}  # name -> the stage runs of _process


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("masking")


def _episode(root: Path, name: str, cfg: SimConfig) -> Path:
    out = root / name
    simulate_episode(cfg, out)
    return out


@pytest.fixture(scope="module")
def clean(root: Path) -> Path:
    return _episode(root, "clean", CLEAN)


@pytest.fixture(scope="module")
def planted(root: Path) -> Path:
    cfg = SimConfig(**{**CLEAN.__dict__, "plants": tuple(PlantedFailure.parse(p) for p in PLANTS)})
    return _episode(root, "planted", cfg)


def _process(root: Path, episode: Path, name: str, qc: dict | None = None) -> Path:
    labels = root / f"labels_{name}"
    runs = run_local(episode / "recording.mcap", root / "work", PLAN,
                     {"qc": {**SHORT_EPISODE, **(qc or {})}}, {"detections": episode / "detections.jsonl"})
    publish_labels(PLAN, runs, labels)
    RUNS[name] = runs
    return labels


def wrist_errors_mm(labels: Path, episode: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """side -> (published present (T,), wrist error against the truth in the MID frame (T,) mm)."""
    lab = read_hands_csv(labels / "hands_mid.csv")
    truth = read_hands_csv(episode / "truth" / "hands_world.csv")
    head = read_tum(episode / "truth" / "world_from_rig.tum")
    out = {}
    for side in ("left", "right"):
        mid = np.einsum("tji,tj->ti", head.R, truth[side].joints[:, 0] - head.t)
        out[side] = (lab[side].present, 1e3 * np.linalg.norm(lab[side].joints[:, 0] - mid, axis=1))
    return out


def test_planted_failures_are_recorded_beside_the_reference(planted: Path) -> None:
    failures = read_planted(planted / "reference")
    assert [f"{f['kind']}:{f['hand']}" for f in failures] == [":".join(p.split(":")[:2]) for p in PLANTS]
    for f in failures:
        assert f["altered_frames"] > 0, f
        assert f["last_frame"] - f["first_frame"] + 1 == round(f["duration_s"] * CLEAN.fps)
    assert read_planted(planted.parent / "clean" / "reference") == []


def test_a_clean_short_episode_publishes_with_nothing_masked(root: Path, clean: Path) -> None:
    labels = _process(root, clean, "clean")
    qc = read_qc_json(labels)
    assert qc.verdict == "pass", qc.failed
    assert qc.masked == []
    for side, (present, err) in wrist_errors_mm(labels, clean).items():
        assert present.mean() > 0.97, side
        assert err[present].max() <= MAX_WRIST_ERROR_MM, (side, float(err[present].max()))


@pytest.fixture(scope="module")
def planted_labels(root: Path, planted: Path) -> Path:
    return _process(root, planted, "planted")


def test_planted_failures_are_masked_and_the_episode_fails(planted: Path, planted_labels: Path) -> None:
    qc = read_qc_json(planted_labels)
    present = {s: p for s, (p, _) in wrist_errors_mm(planted_labels, planted).items()}
    masked = {s: np.zeros(len(p), bool) for s, p in present.items()}
    for m in qc.masked:
        assert {"hand", "first_timestamp_ns", "last_timestamp_ns", "gate", "value"} <= set(m), m
        masked[m["hand"]][m["frames"][0]:m["frames"][1] + 1] = True
    summary = json.loads((RUNS["planted"]["mano"].folder / "mano.json").read_text())
    held = {s: np.zeros(len(p), bool) for s, p in present.items()}
    for seg in summary["convergence"]["segments"]:
        held[seg["side"]][seg["frames"][0]:seg["frames"][1] + 1] = True
    for f in read_planted(planted / "reference"):
        frames = slice(f["first_frame"], f["last_frame"] + 1)
        # bystander: ownership already refuses the jumped track; missed: nothing to publish
        assert not present[f["hand"]][frames].any(), f
        if f["kind"] in ("frozen", "swap", "offset"):
            assert (masked[f["hand"]] | held[f["hand"]])[frames].all(), f
        if f["kind"] in ("swap", "offset"):  # jumps away and back: the segment step's
            assert held[f["hand"]][frames].all(), f
    # this much masking of a 4 s episode is far over the default share: the verdict fails
    assert qc.verdict == "fail" and qc.failed == ["masked_share"], qc.failed


def test_no_published_frame_of_the_planted_episode_is_wrong(planted: Path, planted_labels: Path) -> None:
    # Before the mano stage's segment step the offset segment (its range measured off the hand)
    # inflated the left hand's one shape and published its frames 0-29 31-43 mm off.
    for side, (present, err) in wrist_errors_mm(planted_labels, planted).items():
        bad = np.nonzero(present & (err > MAX_WRIST_ERROR_MM))[0]
        assert len(bad) == 0, (side, bad.tolist(), err[bad].round(1).tolist())


def test_masked_share_under_its_limit_publishes_the_rest(root: Path, planted: Path) -> None:
    labels = _process(root, planted, "planted_lenient",
                      {"gates": {**SHORT_EPISODE["gates"], "max_masked_fraction": 0.9}})
    qc = read_qc_json(labels)
    assert qc.verdict == "pass", qc.failed
    mano = np.load(labels / "hands_mano.npz")
    mid, world = read_hands_csv(labels / "hands_mid.csv"), read_hands_csv(labels / "hands_world.csv")
    masked_any = False
    for side, (present, _) in wrist_errors_mm(labels, planted).items():
        assert np.array_equal(mano[f"{side}_present"], present), side
        assert np.array_equal(world[side].present, present), side
        assert np.isnan(mano[f"{side}_transl"][~present]).all(), side
        held = np.zeros(len(present), bool)
        for m in qc.masked:
            if m["hand"] == side:
                held[m["frames"][0]:m["frames"][1] + 1] = True
        masked_any |= bool(held.any())
        assert not present[held].any(), side
        assert (mid[side].confidence[held] == 0).all(), side
    assert masked_any
