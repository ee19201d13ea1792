"""Stages side by side (issue 15): with a CPU budget of 2 the local runner runs ``head`` beside
``detect → depth`` — their runs overlap in time — and the published labels are byte-identical to
a budget of 1, which runs the stages one after another. A small graph of sleeping stages checks
the scheduler itself: progress reaches the parent from a stage process, the stage that fails is
named, the stage beside it is stopped, and the budget caps how many run at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import pytest

from megovista_core.errors import InputError, QualityError
from megovista_core.params import Params
from megovista_core.pipeline import local_plan, publish_labels, run_local
from megovista_core.plan import make_plan
from megovista_core.progress import Progress
from megovista_core.sim.episode import SimConfig, simulate_episode
from megovista_core.stage import StageInputs, StageResult, StageRun, StageSpec

EPISODE = SimConfig(seed=1, day=0, seconds=3.0, fps=30.0, width=256, height=256, bystanders=1, workers=1)


def _interval(run: StageRun) -> tuple[datetime, datetime]:
    m = run.manifest
    return datetime.fromisoformat(m["started_at"]), datetime.fromisoformat(m["finished_at"])


def _overlap(a: StageRun, b: StageRun) -> bool:
    (a0, a1), (b0, b1) = _interval(a), _interval(b)
    return a0 < b1 and b0 < a1


def _label_files(folder: Path) -> dict[str, bytes]:
    """Every label file but the manifest (it holds wall times and paths)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "manifest.json" and "work" not in p.relative_to(folder).parts}


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("concurrent_episode")
    simulate_episode(EPISODE, out)
    return out


def _process(episode: Path, out: Path, cpus: int) -> dict[str, StageRun]:
    plan = local_plan()
    runs = run_local(episode / "recording.mcap", out / "work", plan,
                     inputs={"detections": episode / "detections.jsonl"}, cpus=cpus)
    publish_labels(plan, runs, out)
    return runs


def test_head_runs_beside_detect_and_depth_and_the_labels_are_those_of_a_sequential_run(
        episode: Path, tmp_path: Path) -> None:
    side = _process(episode, tmp_path / "cpus2", 2)
    assert _overlap(side["head"], side["detect"]) or _overlap(side["head"], side["depth"]), \
        {n: r.manifest["started_at"] + " .. " + r.manifest["finished_at"] for n, r in side.items()}
    assert side["head"].manifest["cpus"] == 1 and side["detect"].manifest["cpus"] == 1
    assert side["mano"].manifest["cpus"] == 2  # alone: the whole budget

    seq = _process(episode, tmp_path / "cpus1", 1)
    names = list(seq)
    for i, a in enumerate(names):  # one after another: no two runs overlap
        for b in names[i + 1:]:
            assert not _overlap(seq[a], seq[b]), (a, b)
    assert {n: r.input_hash for n, r in seq.items()} == {n: r.input_hash for n, r in side.items()}
    ours, theirs = _label_files(tmp_path / "cpus2"), _label_files(tmp_path / "cpus1")
    assert {"head_trajectory.tum", "hands_world.csv", "hands_mano.npz", "depth/hands.csv", "qc.json"} <= set(ours)
    assert sorted(ours) == sorted(theirs)
    assert [p for p in ours if ours[p] != theirs[p]] == []
    for name, run in side.items():  # the profile of every run is in its manifest
        m = run.manifest
        assert m["cpu_time_s"] >= 0 and m["peak_rss_bytes"] > 0 and m["decode"]["images"] >= 0, name
    assert side["ingest"].manifest["decode"]["images"] == 3 * seq["depth"].manifest["summary"]["frames"]
    assert side["head"].manifest["decode"]["images"] > 0 and side["head"].manifest["decode"]["cpu_s"] > 0
    steps = side["mano"].manifest["summary"]["timings_s"]  # the mano stage's steps
    assert set(steps) == {"init", "shape_pass", "chunks", "resolves", "other", "optimise"}
    assert steps["init"] > 0 and steps["chunks"] > 0
    assert steps["shape_pass"] + steps["chunks"] + steps["resolves"] + steps["other"] == \
        pytest.approx(steps["optimise"], abs=0.05)


# --- the scheduler on a graph of sleeping stages ------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class NapParams(Params):
    """seconds: how long the stage sleeps; fail: raise a QualityError halfway."""

    seconds: float = 0.0
    fail: bool = False


def nap(params: NapParams, inputs: StageInputs, workdir: Path, progress: Progress) -> StageResult:
    progress(0.5, "halfway")
    time.sleep(params.seconds / 2)
    if params.fail:
        raise QualityError("the nap went wrong")
    time.sleep(params.seconds / 2)
    (workdir / "out.txt").write_text("slept\n")
    return StageResult(["out.txt"])


NAP_GRAPH = {n: StageSpec(name=n, deps=deps, run=nap, params_type=NapParams, writes=("out.txt",))
             for n, deps in (("root", ()), ("left", ("root",)), ("right", ("root",)), ("join", ("left", "right")))}


def _naps(tmp_path: Path, cpus: int, **params) -> tuple[dict[str, StageRun], dict[str, list[str]]]:
    recording = tmp_path / "any.bin"
    recording.write_bytes(b"not read by these stages")
    seen: dict[str, list[str]] = {}

    def factory(name: str) -> Progress:
        return lambda fraction, message="": seen.setdefault(name, []).append(message)

    plan = make_plan(NAP_GRAPH, allow_ungated_publish=True)
    runs = run_local(recording, tmp_path / "work", plan, params=params, progress_factory=factory, cpus=cpus)
    return runs, seen


def test_a_budget_of_two_runs_the_two_branches_at_once_and_forwards_their_progress(tmp_path: Path) -> None:
    runs, seen = _naps(tmp_path, 2, left={"seconds": 1.0}, right={"seconds": 1.0})
    assert _overlap(runs["left"], runs["right"])
    assert not _overlap(runs["root"], runs["left"]) and not _overlap(runs["right"], runs["join"])
    assert "halfway" in seen["left"] and "done" in seen["right"]
    assert runs["left"].manifest["cpus"] == 1 and runs["join"].manifest["cpus"] == 2
    again, _ = _naps(tmp_path, 2, left={"seconds": 1.0}, right={"seconds": 1.0})
    assert all(r.skipped for r in again.values())


def test_a_budget_of_one_runs_the_branches_one_after_another(tmp_path: Path) -> None:
    runs, _ = _naps(tmp_path, 1, left={"seconds": 0.4}, right={"seconds": 0.4})
    assert not _overlap(runs["left"], runs["right"])
    assert [n for n, _ in sorted(runs.items(), key=lambda kv: kv[1].manifest["started_at"])] == \
        ["root", "left", "right", "join"]


def test_a_failing_stage_process_is_named_and_the_stage_beside_it_stopped(tmp_path: Path) -> None:
    with pytest.raises(QualityError, match="the nap went wrong") as e:
        _naps(tmp_path, 2, left={"seconds": 0.6, "fail": True}, right={"seconds": 30.0})
    assert e.value.stage == "left"  # type: ignore[attr-defined]
    assert any("in the stage process" in n for n in e.value.__notes__)
    assert not list((tmp_path / "work" / "right").glob("*/manifest.json"))  # stopped, not finished
    assert not list((tmp_path / "work" / "right").glob("*.tmp-*"))  # and its scratch removed


def test_the_budget_is_checked(tmp_path: Path) -> None:
    with pytest.raises(InputError) as e:
        _naps(tmp_path, 0)
    assert e.value.field == "cpus"
