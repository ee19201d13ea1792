"""The in-process runner (``megovista process``, the demo, the benchmark) and the label folder.

It executes a :class:`~megovista_core.plan.Plan` with :func:`~megovista_core.stage.run_stage` —
the same planner, keys and executor the service's workers use — under
``{root}/{stage}/{input_hash}/``, so a re-run skips what is done. Stages whose dependencies are
done run at the same time within a CPU budget (``head`` beside ``detect → depth``;
:mod:`megovista_core.scheduler`); a budget of 1 runs them one after another.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping

from megovista_core import __version__
from megovista_core.errors import InputError, MegovistaError
from megovista_core.params import Params
from megovista_core.plan import Plan, make_plan
from megovista_core.progress import Progress, silent
from megovista_core.scheduler import StageJob, cpu_budget, run_stages
from megovista_core.stage import MANIFEST, StageInputs, StageRun, content_sha256


def local_plan(stages: list[str] | tuple[str, ...] | None = None) -> Plan:
    """The plan of a local run: ``stages`` (default: all) and their dependencies. A local run
    may stop before ``qc`` — its label folder then holds what it ran, nothing is published."""
    return make_plan(wanted=stages, allow_ungated_publish=True)


def check_user_inputs(plan: Plan, recording: Path, inputs: Mapping[str, Path]) -> dict[str, str]:
    """Validate the user inputs against the plan and the recording; their content hashes.

    Raises:
        InputError: an input no stage of the plan reads, or one that fails its check.
    """
    known = plan.user_inputs()
    out = {}
    for name, path in inputs.items():
        if name not in known:
            raise InputError(f"no stage of the plan ({', '.join(plan.stages)}) reads an input "
                             f"{name!r}; inputs: {', '.join(known) or 'none'}", field=name)
        known[name].validate(Path(path), recording)
        out[name] = content_sha256(Path(path))
    return out


def run_local(recording: Path, root: Path, plan: Plan | None = None,
              params: Mapping[str, Mapping[str, Any] | Params] | None = None,
              inputs: Mapping[str, Path | None] | None = None,
              progress_factory: Callable[[str], Progress] | None = None, *,
              cpus: int | None = None) -> dict[str, StageRun]:
    """Run a plan in-process under ``root/{stage}/{input_hash}/``.

    Args:
        recording: the recording path.
        root: the episode's artifact root.
        plan: the stages (default: every registered stage).
        params: stage name -> parameter overrides (nested mappings, presets, or a ready
            instance; validated before any stage runs).
        inputs: user inputs by name (``detections``, ``mano_dir``, ...); ``None`` values are
            dropped.
        progress_factory: stage name -> progress callback (called in this process, from the
            thread that waits on the stage).
        cpus: the CPU budget (default: the machine's cores): stages whose dependencies are done
            run at the same time, each with a share of it and its threads capped at that share
            (:func:`megovista_core.scheduler.run_stages`); 1 runs them one after another here.
            The folders and files do not depend on it. With more than 1, a script that calls
            this needs multiprocessing's ``if __name__ == "__main__":`` guard (the stage
            processes import the main module).

    Returns:
        stage name -> its run, in plan order.

    Raises:
        MegovistaError: from the stage that failed, ``stage`` set to its name (stages running
            beside it are stopped); InputError for a bad recording, input, parameter or budget.
    """
    plan = plan or make_plan()
    budget = cpu_budget(cpus)
    recording = Path(recording)
    if not recording.is_file():
        raise InputError(f"recording {recording} does not exist", topic=str(recording))
    built = plan.check_params(params)
    given = {k: Path(v) for k, v in (inputs or {}).items() if v is not None}
    input_sha = check_user_inputs(plan, recording, given)
    rec_sha = content_sha256(recording)
    keys: dict[str, str] = {}
    jobs: dict[str, StageJob] = {}
    for name in plan.stages:  # every key is known before any stage runs
        spec = plan.specs[name]
        p = built.get(name) or plan.params(name)
        keys[name] = plan.key(name, p, rec_sha, {d: keys[d] for d in plan.deps(name)}, input_sha)
        mine = {k: v for k, v in given.items() if k in spec.input_names}
        stage_inputs = StageInputs(recording, {d: jobs[d].folder for d in plan.deps(name)}, mine,
                                   {"recording": rec_sha, **{k: input_sha[k] for k in mine}})
        jobs[name] = StageJob(spec, p, stage_inputs, Path(root) / name / keys[name], keys[name],
                              progress_factory(name) if progress_factory else silent)
    return run_stages(plan.stages, {n: plan.deps(n) for n in plan.stages}, jobs, budget)


def publish_labels(plan: Plan, runs: Mapping[str, StageRun], out: Path) -> Path:
    """Copy the stages' published artifacts into the label folder and write its manifest.

    Stages are copied in plan order, so a stage may republish a label path of a stage it
    depends on and its copy wins (the qc stage publishes the hand label files with its masked
    segments absent, in place of the mano stage's).

    Returns:
        The path of ``out/manifest.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, run in runs.items():
        for src_rel, dst_rel in plan.specs[name].publishes:
            src = run.folder / src_rel
            dst = out / dst_rel
            if not src.exists():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.is_dir():
                if dst.exists():
                    shutil.rmtree(dst)
                shutil.copytree(src, dst)
            else:
                shutil.copy2(src, dst)
    inputs: dict[str, str] = {}
    for r in runs.values():
        inputs.update(r.manifest.get("input_sha256", {}))
    manifest = {
        "software": {"name": "megovista", "version": __version__},
        "input_sha256": inputs,
        "stages": {name: {"input_hash": r.input_hash, "reused": r.skipped,
                          "wall_time_s": r.manifest.get("wall_time_s"),
                          "peak_rss_bytes": r.manifest.get("peak_rss_bytes"),
                          "params": r.manifest.get("params"), "summary": r.manifest.get("summary")}
                   for name, r in runs.items()},
    }
    path = out / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path
