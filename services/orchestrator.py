"""Episode lifecycle: start, advance the DAG, finish, cancel, restart — all recorded in the database.

The DAG of DESIGN 3 is driven from the database: a stage run is dispatched only by winning a
conditional ``pending -> queued`` update, so however many processes call :func:`advance`
(the task that just finished, the reconciler, the API) each stage gets one message; the
reconciler (:mod:`services.reconciler`) re-sends what was lost. Messages are sent after the
transaction that records them commits, so a worker always finds the state that sent it.

Finishing follows the plan's publication rule (:mod:`megovista_core.plan`): with a ``qc`` stage,
the qc run's ``qc.json`` verdict decides between ``published`` and ``qc_failed``; without one,
the last stage's success publishes. A publication is counted once: the final
``running -> published`` update is conditional, so a duplicate finisher changes nothing.

A process drives only the episodes of its own plan (:func:`drives`: the episode's recorded
``plan`` equals the context's): two deployments over one database — a head-only, ungated one
and the full, QC-gated one — never advance, finish or publish each other's episodes, so an
episode committed under a plan with ``qc`` can only be published by a process whose plan runs
(and obeys) ``qc``. A restart adopts the current plan, but never drops a ``qc`` stage.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from megovista_core.errors import InputError
from megovista_core.params import merge_overrides
from megovista_core.pipeline import publish_labels
from megovista_core.plan import QC_FILE, QC_STAGE, RULE_QC_VERDICT
from megovista_core.stage import MANIFEST, StageRun as CoreStageRun
from services import webhooks
from services.context import ServiceContext
from services.models import (ACTIVE_STATES, CANCELED, FAILED, PENDING, PUBLISHED, QC_FAILED, QUEUED,
                             SUCCEEDED, TERMINAL_STATES, Episode, Event, QcResult, StageRun,
                             new_id, utcnow)
from services.storage import keys

log = logging.getLogger(__name__)


class Conflict(InputError):
    """The request does not fit the episode's current state (HTTP 409)."""


@dataclass
class Outbox:
    """Messages to send once the transaction that decided them has committed."""

    stages: list[tuple[str, str, str]] = field(default_factory=list)  # episode, stage, message id
    webhooks: list[int | None] = field(default_factory=list)
    revoke: list[str] = field(default_factory=list)

    def flush(self, ctx: ServiceContext) -> None:
        """Send the messages. A send the broker refuses (down, restarting) does not fail the
        caller, whose transaction has committed: the run is marked unsent (``dispatched_at``
        cleared, a ``dispatch:failed`` event), so the reconciler's next pass sends it; a refused
        webhook is sent by the reconciler when its next attempt is due."""
        unsent = []
        for episode_id, stage, mid in self.stages:
            try:
                ctx.dispatcher.send_stage(episode_id, stage, mid)
            except Exception as e:
                log.warning("sending %s of %s failed (%s: %s); the reconciler re-sends it", stage,
                            episode_id, type(e).__name__, e)
                unsent.append((episode_id, stage, mid, f"{type(e).__name__}: the broker did not accept it"))
        for d in self.webhooks:
            if d is not None:
                try:
                    ctx.dispatcher.send_webhook(d)
                except Exception as e:
                    log.warning("sending webhook delivery %s failed (%s); the reconciler re-sends it", d,
                                type(e).__name__)
        if self.revoke:
            try:
                ctx.dispatcher.revoke(self.revoke)
            except Exception:  # best effort
                log.warning("revoking %d messages failed", len(self.revoke), exc_info=True)
        self.stages.clear(), self.webhooks.clear(), self.revoke.clear()
        if unsent:
            _mark_unsent(ctx, unsent)


def _mark_unsent(ctx: ServiceContext, unsent: list[tuple[str, str, str, str]]) -> None:
    """Clear ``dispatched_at`` of runs whose message was refused (the reconciler sends a
    queued run without one on its next pass) and record why."""
    try:
        with ctx.db.session() as s:
            for episode_id, stage, mid, reason in unsent:
                r = s.execute(update(StageRun)
                              .where(StageRun.episode_id == episode_id, StageRun.stage == stage,
                                     StageRun.celery_id == mid, StageRun.status == QUEUED)
                              .values(dispatched_at=None, message="not sent (broker unavailable); "
                                                                  "the reconciler sends it")
                              .execution_options(synchronize_session=False))
                ep = s.get(Episode, episode_id)
                if r.rowcount == 1 and ep is not None:
                    record_event(s, ep, "dispatch:failed", stage=stage, detail={"reason": reason})
    except Exception:  # the database too: the reconciler's resend_after_s still finds them
        log.warning("recording %d unsent messages failed", len(unsent), exc_info=True)


def drives(ctx: ServiceContext, ep: Episode) -> bool:
    """True when ``ctx`` runs ``ep``'s plan (an episode is driven only under its own plan)."""
    return set(ep.plan or []) == set(ctx.plan.stages)  # the same stages (their order is the graph's)


def record_event(s: Session, ep: Episode, kind: str, stage: str | None = None,
                 detail: dict[str, Any] | None = None) -> None:
    s.add(Event(episode_id=ep.id, project=ep.project, kind=kind, stage=stage, detail=detail))


def set_state(s: Session, ep: Episode, new: str, allowed_from: tuple[str, ...], **values: Any) -> bool:
    """Conditional state change; True when this call made it (and logged it)."""
    now = utcnow()
    r = s.execute(update(Episode).where(Episode.id == ep.id, Episode.state.in_(allowed_from))
                  .values(state=new, updated_at=now, **values)
                  .execution_options(synchronize_session=False))
    if r.rowcount != 1:
        return False
    record_event(s, ep, f"state:{new}", detail={"from": ep.state})
    s.refresh(ep)
    return True


def runs_of(s: Session, episode_id: str) -> dict[str, StageRun]:
    return {r.stage: r for r in s.scalars(select(StageRun).where(StageRun.episode_id == episode_id))}


def start_episode(ctx: ServiceContext, episode_id: str) -> None:
    """Create the plan's stage runs for a committed episode and dispatch its first stages."""
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        existing = runs_of(s, episode_id)
        for name in ctx.plan.stages:
            if name not in existing:
                s.add(StageRun(episode_id=episode_id, stage=name, status=PENDING))
        ep.plan = list(ctx.plan.stages)
    advance(ctx, episode_id)


def _claim_ready(s: Session, ctx: ServiceContext, ep: Episode, outbox: Outbox) -> list[str]:
    runs = runs_of(s, ep.id)
    now = utcnow()
    sent = []
    for name in ctx.plan.stages:
        run = runs.get(name)
        if run is None or run.status != PENDING:
            continue
        if not all(runs.get(d) is not None and runs[d].status == SUCCEEDED for d in ctx.plan.deps(name)):
            continue
        mid = new_id()
        r = s.execute(update(StageRun).where(StageRun.id == run.id, StageRun.status == PENDING)
                      .values(status=QUEUED, dispatched_at=now, dispatch_count=StageRun.dispatch_count + 1,
                              celery_id=mid, progress=0.0, message="queued", error=None)
                      .execution_options(synchronize_session=False))
        if r.rowcount == 1:
            outbox.stages.append((ep.id, name, mid))
            sent.append(name)
    return sent


def advance(ctx: ServiceContext, episode_id: str) -> list[str]:
    """Dispatch every pending stage whose dependencies succeeded; finish a complete episode.

    Returns:
        The stages dispatched by this call.
    """
    outbox = Outbox()
    complete = False
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        if ep is None or ep.state not in ACTIVE_STATES or not drives(ctx, ep):
            return []
        sent = _claim_ready(s, ctx, ep, outbox)
        runs = runs_of(s, episode_id)
        complete = bool(runs) and all(runs.get(n) is not None and runs[n].status == SUCCEEDED
                                      for n in ctx.plan.stages)
    outbox.flush(ctx)
    if complete:
        finish(ctx, episode_id)
    return sent


def finish(ctx: ServiceContext, episode_id: str) -> str | None:
    """Apply the publication rule to an episode whose stages all succeeded.

    Returns:
        The state this call moved the episode to, or ``None`` when another call did.
    """
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        if ep is None or ep.state not in ACTIVE_STATES or not drives(ctx, ep):
            return None
        runs = runs_of(s, episode_id)
        if not all(runs.get(n) is not None and runs[n].status == SUCCEEDED for n in ctx.plan.stages):
            return None
        if ctx.plan.publication_rule == RULE_QC_VERDICT:
            qc = _record_qc(ctx, s, ep, runs[QC_STAGE])
            verdict = qc.effective_verdict
        else:
            verdict = "pass"
    if verdict != "pass":
        outbox = Outbox()
        with ctx.db.session() as s:
            ep = s.get(Episode, episode_id)
            moved = set_state(s, ep, QC_FAILED, ACTIVE_STATES, finished_at=utcnow())
            if moved:
                outbox.webhooks.append(webhooks.enqueue(s, ep, QC_FAILED))
        outbox.flush(ctx)
        return QC_FAILED if moved else None
    return publish(ctx, episode_id, allowed_from=ACTIVE_STATES)


def _record_qc(ctx: ServiceContext, s: Session, ep: Episode, run: StageRun) -> QcResult:
    """Read ``qc.json`` of the qc run into ``qc_results`` (kept when already there)."""
    qc = s.get(QcResult, ep.id)
    if qc is not None:
        return qc
    try:
        data = json.loads(ctx.store.get_bytes(run.artifact_key + QC_FILE))
        verdict = data.get("verdict")
        gates = list(data.get("gates", []))
    except Exception as e:  # an unreadable verdict never publishes
        data, verdict, gates = {}, "fail", [{"name": "qc.json", "value": None, "threshold": None,
                                              "passed": False, "detail": f"unreadable: {e}"}]
    if verdict not in ("pass", "fail"):
        gates = gates + [{"name": "qc.json", "value": verdict, "threshold": "pass|fail",
                          "passed": False, "detail": "verdict is neither pass nor fail"}]
        verdict = "fail"
    failing = [g.get("name") for g in gates if isinstance(g, dict) and not g.get("passed", False)]
    scale = None
    for g in gates:
        if isinstance(g, dict) and "scale" in str(g.get("name", "")) and isinstance(g.get("value"), (int, float)):
            scale = float(g["value"])
    qc = QcResult(episode_id=ep.id, verdict=verdict, gates=gates, failing_gates=failing, fitted_scale=scale)
    s.add(qc)
    s.flush()
    return qc


def publish(ctx: ServiceContext, episode_id: str, allowed_from: tuple[str, ...]) -> str | None:
    """Assemble the label folder from the stages' artifacts, store it, mark ``published``.

    The folder is assembled from the runs read at the start; it is stored and the state changed
    only while this call holds the episode's row (a conditional update taken first, so a
    restart or a second publisher waits) and only if those runs are still the episode's
    succeeded runs. A publisher that a restart overtook (it read the old runs, the restart reset
    them) so stores nothing and publishes nothing: the restarted run publishes its own labels.
    ``published`` always has its labels, and a download racing a publisher reads a whole folder.
    """
    with ctx.db.session() as s:
        runs = _run_keys(s, episode_id)
    if any(runs.get(n) is None for n in ctx.plan.stages):
        return None
    prefix = keys.labels_prefix(episode_id)
    outbox = Outbox()
    moved = False
    with tempfile.TemporaryDirectory(prefix="megovista-publish-", dir=_scratch(ctx)) as tmp:
        core_runs = {}
        for name in ctx.plan.stages:
            input_hash, artifact = runs[name]
            folder = Path(tmp) / "stages" / name
            ctx.store.download_folder(artifact, folder)
            manifest = json.loads((folder / MANIFEST).read_text())
            core_runs[name] = CoreStageRun(name, input_hash, folder, True, manifest)
        out = Path(tmp) / "labels"
        publish_labels(ctx.plan, core_runs, out)
        with ctx.db.session() as s:
            now = utcnow()
            held = s.execute(update(Episode).where(Episode.id == episode_id, Episode.state.in_(allowed_from))
                             .values(updated_at=now).execution_options(synchronize_session=False))
            if held.rowcount != 1 or _run_keys(s, episode_id) != runs:
                log.info("episode %s: not publishing (its state or its runs changed meanwhile)", episode_id)
                s.rollback()   # nothing of this call is kept
                return None
            ctx.store.replace_folder(out, prefix)
            ep = s.get(Episode, episode_id)
            moved = set_state(s, ep, PUBLISHED, allowed_from, published_at=now, finished_at=now,
                              publish_count=Episode.publish_count + 1, last_error=None)
            if moved:
                outbox.webhooks.append(webhooks.enqueue(s, ep, PUBLISHED))
    outbox.flush(ctx)
    return PUBLISHED if moved else None


def _run_keys(s: Session, episode_id: str) -> dict[str, tuple[str | None, str | None] | None]:
    """Each stage's (input hash, artifact key) if it succeeded, else None."""
    return {n: (r.input_hash, r.artifact_key) if r.status == SUCCEEDED else None
            for n, r in runs_of(s, episode_id).items()}


def _scratch(ctx: ServiceContext) -> Path:
    p = Path(ctx.settings.work_dir)
    p.mkdir(parents=True, exist_ok=True)
    return p


def fail(ctx: ServiceContext, episode_id: str, stage: str, kind: str, message: str,
         detail: dict[str, Any] | None = None) -> bool:
    """Mark the episode failed with ``last_error`` naming the stage; True when this call did."""
    outbox = Outbox()
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        err = {"stage": stage, "kind": kind, "message": message, **(detail or {})}
        moved = set_state(s, ep, FAILED, ACTIVE_STATES, last_error=err, finished_at=utcnow())
        if moved:
            outbox.webhooks.append(webhooks.enqueue(s, ep, FAILED))
    outbox.flush(ctx)
    return moved


def cancel(ctx: ServiceContext, episode_id: str) -> Episode:
    """Cancel an uploading, queued or running episode (running stages stop at their next
    progress report or heartbeat; what they finish is kept for a restart)."""
    outbox = Outbox()
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        if ep.state in TERMINAL_STATES:
            raise Conflict(f"episode {ep.id} is {ep.state}; only an active episode can be canceled",
                           field="state")
        if not set_state(s, ep, CANCELED, ("uploading",) + ACTIVE_STATES, finished_at=utcnow()):
            raise Conflict(f"episode {ep.id} changed state while canceling; try again", field="state")
        for run in runs_of(s, episode_id).values():
            if run.status in (PENDING, QUEUED):
                if run.status == QUEUED and run.celery_id:
                    outbox.revoke.append(run.celery_id)
                run.status, run.message = CANCELED, "canceled"
        outbox.webhooks.append(webhooks.enqueue(s, ep, CANCELED))
    outbox.flush(ctx)
    return ep


def restart(ctx: ServiceContext, episode_id: str, from_stage: str | None = None,
            params: dict[str, Any] | None = None) -> Episode:
    """Run a finished episode again from ``from_stage``; nothing is deleted.

    ``from_stage`` and every stage after it in the DAG are run again; earlier stages keep their
    runs and their artifacts. A stage whose inputs did not change finds its artifacts by input
    hash and is reused rather than recomputed; new ``params`` (only for re-run stages) change the
    input hashes and so the artifacts. Default ``from_stage``: the first stage not succeeded.
    """
    outbox = Outbox()
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id, with_for_update=True)  # a publisher finishes first
        if ep.state not in TERMINAL_STATES:
            raise Conflict(f"episode {ep.id} is {ep.state}; cancel it or wait for it to finish "
                           "before a restart", field="state")
        if ep.recording_key is None:
            raise Conflict(f"episode {ep.id} was never committed; nothing to restart", field="state")
        if QC_STAGE in (ep.plan or []) and ctx.plan.publication_rule != RULE_QC_VERDICT:
            raise Conflict(f"episode {ep.id} was committed under a QC-gated plan; this deployment's "
                           f"plan ({', '.join(ctx.plan.stages)}) has no qc stage, so a restart here "
                           "would publish unchecked labels", field="plan", rule="only a qc pass publishes")
        ep.plan = list(ctx.plan.stages)
        runs = runs_of(s, episode_id)
        if from_stage is None:
            from_stage = next((n for n in ctx.plan.stages
                               if runs.get(n) is None or runs[n].status != SUCCEEDED), ctx.plan.stages[0])
        if from_stage not in ctx.plan.stages:
            raise InputError(f"unknown stage {from_stage!r}; the plan has {', '.join(ctx.plan.stages)}",
                             field="from_stage")
        again = set(ctx.plan.descendants(from_stage))
        if params:
            merged = merge_overrides(ep.params or {}, params)
            ctx.plan.check_params(merged)
            outside = sorted(set(params) - again)
            if outside:
                raise InputError(f"params for {', '.join(outside)} would change stages that are not "
                                 f"re-run from {from_stage}", field="params")
            ep.params = merged
        for name in ctx.plan.stages:
            run = runs.get(name)
            if run is None:
                s.add(StageRun(episode_id=episode_id, stage=name, status=PENDING))
            elif name in again or run.status != SUCCEEDED:
                run.status, run.progress, run.message, run.error = PENDING, 0.0, "restart", None
                run.reused, run.attempt = False, 0  # a restart gets a fresh attempt budget
        if QC_STAGE in again:
            qc = s.get(QcResult, episode_id)
            if qc is not None:
                s.delete(qc)
        if not set_state(s, ep, QUEUED, TERMINAL_STATES, last_error=None, finished_at=None):
            raise Conflict(f"episode {ep.id} changed state during the restart; try again", field="state")
        record_event(s, ep, "restart", stage=from_stage, detail={"stages": sorted(again)})
    outbox.flush(ctx)
    advance(ctx, episode_id)
    with ctx.db.session() as s:
        return s.get(Episode, episode_id)


def override_qc(ctx: ServiceContext, episode_id: str, verdict: str, reason: str, key_id: str) -> Episode:
    """A reviewer's verdict, with its reason recorded; ``pass`` publishes a ``qc_failed``
    episode, ``fail`` withdraws a published one."""
    if verdict not in ("pass", "fail"):
        raise InputError("verdict must be pass or fail", field="verdict")
    if not reason or not reason.strip():
        raise InputError("an override needs a reason", field="reason")
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        qc = s.get(QcResult, episode_id)
        if qc is None or ep.state not in (QC_FAILED, PUBLISHED):
            raise Conflict(f"episode {ep.id} has no QC verdict to override (state {ep.state})",
                           field="state")
        if not drives(ctx, ep):
            raise Conflict(f"episode {ep.id} was processed under the plan {', '.join(ep.plan or [])}; "
                           f"this deployment runs {', '.join(ctx.plan.stages)}", field="plan")
        qc.override_verdict, qc.override_reason = verdict, reason.strip()
        qc.override_by, qc.override_at = key_id, utcnow()
        record_event(s, ep, "qc:override", detail={"verdict": verdict, "reason": reason.strip(),
                                                   "by": key_id})
        state = ep.state
    if verdict == "pass" and state == QC_FAILED:
        publish(ctx, episode_id, allowed_from=(QC_FAILED,))
    elif verdict == "fail" and state == PUBLISHED:
        with ctx.db.session() as s:
            ep = s.get(Episode, episode_id)
            set_state(s, ep, QC_FAILED, (PUBLISHED,))
        ctx.store.delete_prefix(keys.labels_prefix(episode_id))
    with ctx.db.session() as s:
        return s.get(Episode, episode_id)


def scratch_dir(ctx: ServiceContext, name: str) -> Path:
    """A fresh scratch folder under the work dir (the caller removes it)."""
    p = _scratch(ctx) / name
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)
    return p
