"""Run one stage of one episode: the body of every worker task, Celery or in-process.

Thin by design — fetch inputs, call the core stage, store, record:

1. check the episode is active and the stage's dependencies succeeded;
2. take the stage run's **lease** (a conditional update: ``queued``, or ``running`` with an
   expired lease -> ``running`` with a new lease token); a second message for the same run finds
   it leased and does nothing, so a stage never runs twice at once;
3. build the stage's parameters and key with the plan (:meth:`megovista_core.plan.Plan.key`, the
   same key ``megovista process`` computes: recording, parameters, user inputs — the episode's
   uploaded ones and this worker's plug-ins — and the dependencies' keys); when the store
   already holds ``manifest.json`` under ``episodes/{id}/{stage}/{hash}/`` the artifacts are reused;
4. otherwise download the recording and the uploaded inputs (cached by content hash) and the
   dependencies' folders, call :func:`megovista_core.stage.run_stage` under a heartbeat that renews the lease,
   writes progress and watches for cancellation, and upload the folder, manifest last;
5. record the outcome (fenced by the lease token: a worker that lost its lease records nothing)
   and advance the DAG.

Errors map to outcomes: :class:`InputError` and :class:`QualityError` fail the episode at once
with ``last_error`` naming the stage; :class:`TransientError` (and OS / database trouble) are
retried with exponential back-off until ``max_attempts``; anything else is a bug and fails.
"""

from __future__ import annotations

import enum
import json
import logging
import os
import shutil
import threading
import time
import traceback
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import select, update
from sqlalchemy.exc import OperationalError

from megovista_core.errors import InputError, QualityError, TransientError
from megovista_core.stage import StageInputs, StageSpec, run_stage
from services import orchestrator
from services.context import ServiceContext
from services.models import (ACTIVE_STATES, CANCELED, FAILED, QUEUED, RUN_TERMINAL, RUNNING, SUCCEEDED,
                             Episode, StageRun, utcnow)
from services.redact import redact
from services.storage import ObjectNotFound, keys

log = logging.getLogger(__name__)
# run_stage's signature: (spec, params, inputs, folder, key, progress) -> the core's StageRun
StageRunner = Callable[..., Any]


class Outcome(str, enum.Enum):
    NOOP = "noop"            # nothing to do: finished, canceled or unknown
    WAITING = "waiting"      # dependencies not done (the DAG sends it again)
    LEASED = "leased"        # another worker holds the run
    SUCCEEDED = "succeeded"
    REUSED = "reused"        # artifacts found by input hash
    FAILED = "failed"
    CANCELED = "canceled"
    RETRY = "retry"          # transient trouble: send again after retry_in_s
    LOST = "lost"            # the lease was taken over while running


@dataclass
class ExecResult:
    outcome: Outcome
    retry_in_s: float | None = None
    detail: str = ""


class StageAborted(Exception):
    """Raised from the progress callback when the run must stop (``canceled`` or ``lost``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Heartbeat:
    """Renews a lease, stores progress and watches for cancellation while a stage runs."""

    def __init__(self, ctx: ServiceContext, run_id: int, token: int, episode_id: str) -> None:
        self.ctx, self.run_id, self.token, self.episode_id = ctx, run_id, token, episode_id
        self.fraction, self.message = 0.0, "running"
        self.abort: str | None = None
        self._checked = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name=f"heartbeat-{run_id}")

    def progress(self, fraction: float, message: str = "") -> None:
        """The stage's progress callback; it also looks at the episode's state (at most every
        ``cancel_check_s``), so a cancel stops the stage at its next report, not its next beat."""
        self.fraction = max(0.0, min(1.0, float(fraction)))
        self.message = message or self.message
        every = self.ctx.settings.cancel_check_s
        if not self.abort and every > 0 and time.monotonic() - self._checked >= every:
            self._checked = time.monotonic()
            try:
                with self.ctx.db.session() as s:
                    state = s.scalar(select(Episode.state).where(Episode.id == self.episode_id))
                if state == CANCELED:
                    self.abort = "canceled"
            except Exception:  # the heartbeat looks again
                log.debug("cancel check of run %s failed", self.run_id, exc_info=True)
        if self.abort:
            raise StageAborted(self.abort)

    def beat(self) -> None:
        now = utcnow()
        ttl = timedelta(seconds=self.ctx.settings.lease_ttl_s)
        with self.ctx.db.session() as s:
            r = s.execute(update(StageRun)
                          .where(StageRun.id == self.run_id, StageRun.lease_token == self.token,
                                 StageRun.status == RUNNING)
                          .values(heartbeat_at=now, lease_expires_at=now + ttl,
                                  progress=round(100 * self.fraction, 1), message=self.message[:500])
                          .execution_options(synchronize_session=False))
            state = s.scalar(select(Episode.state).where(Episode.id == self.episode_id))
        if r.rowcount != 1:
            self.abort = "lost"
        elif state == CANCELED:
            self.abort = "canceled"

    def _loop(self) -> None:
        down: tuple[float, object, str] | None = None  # since (monotonic, wall), why
        while not self._stop.wait(self.ctx.settings.heartbeat_s):
            try:
                self.beat()
            except Exception as e:  # a database blip: the lease outlives several beats
                if down is None:
                    down = (time.monotonic(), utcnow(), public_reason(e))
                log.warning("heartbeat of run %s failed (%s)", self.run_id, public_reason(e))
                continue
            if down is not None:
                self._outage(*down)
                down = None

    def _outage(self, since_s: float, since, reason: str) -> None:
        """The heartbeats failed for a while and work again: record it on the episode (the run
        kept its lease when ``abort`` is not ``lost``)."""
        detail = {"seconds": round(time.monotonic() - since_s, 1), "since": since.isoformat() + "Z",
                  "reason": reason, "lease_kept": self.abort != "lost"}
        log.warning("run %s: the database was unreachable for %.1f s", self.run_id, detail["seconds"])
        try:
            with self.ctx.db.session() as s:
                ep = s.get(Episode, self.episode_id)
                stage = s.scalar(select(StageRun.stage).where(StageRun.id == self.run_id))
                if ep is not None:
                    orchestrator.record_event(s, ep, "database:unreachable", stage=stage, detail=detail)
        except Exception:
            log.warning("recording the database outage of run %s failed", self.run_id, exc_info=True)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _takeable(now):
    """Runs a worker may take: queued, or running with an expired lease."""
    return (StageRun.status == QUEUED) | ((StageRun.status == RUNNING) & (StageRun.lease_expires_at < now))


def _lease(ctx: ServiceContext, run_id: int, owner: str) -> int | None:
    """Take the run's lease (and count an attempt); its new token, or None."""
    now = utcnow()
    ttl = timedelta(seconds=ctx.settings.lease_ttl_s)
    with ctx.db.session() as s:
        r = s.execute(update(StageRun)
                      .where(StageRun.id == run_id, StageRun.attempt < ctx.settings.max_attempts,
                             _takeable(now))
                      .values(status=RUNNING, lease_owner=owner[:200], lease_token=StageRun.lease_token + 1,
                              lease_expires_at=now + ttl, heartbeat_at=now, started_at=now,
                              finished_at=None, attempt=StageRun.attempt + 1, progress=0.0,
                              message="starting", error=None, reused=False)
                      .execution_options(synchronize_session=False))
        if r.rowcount != 1:
            return None
        return s.scalar(select(StageRun.lease_token).where(StageRun.id == run_id))


def _give_up(ctx: ServiceContext, run_id: int) -> bool:
    """Fail a takeable run whose attempts are spent; True when this call did."""
    with ctx.db.session() as s:
        r = s.execute(update(StageRun)
                      .where(StageRun.id == run_id, StageRun.attempt >= ctx.settings.max_attempts,
                             _takeable(utcnow()))
                      .values(status=FAILED, finished_at=utcnow(),
                              error={"kind": "attempts",
                                     "message": f"gave up after {ctx.settings.max_attempts} attempts"})
                      .execution_options(synchronize_session=False))
        return r.rowcount == 1


def _attempt(ctx: ServiceContext, run_id: int) -> int:
    with ctx.db.session() as s:
        return int(s.scalar(select(StageRun.attempt).where(StageRun.id == run_id)))


def _record(ctx: ServiceContext, run_id: int, token: int, **values) -> bool:
    """Fenced update of a run this worker leases; False when the lease was lost."""
    with ctx.db.session() as s:
        r = s.execute(update(StageRun)
                      .where(StageRun.id == run_id, StageRun.lease_token == token, StageRun.status == RUNNING)
                      .values(**values).execution_options(synchronize_session=False))
        return r.rowcount == 1


def fetch_cached(ctx: ServiceContext, key: str, sha256: str, suffix: str) -> Path:
    """An object (the recording, an uploaded input) as a local file, from the worker's cache
    (by content hash) or the store."""
    cache = Path(ctx.settings.work_dir) / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{sha256}{suffix}"
    size = ctx.store.size(key)
    if size is None:
        raise InputError(f"the object {key} is missing from the store", topic=key)
    if path.exists() and path.stat().st_size == size:
        os.utime(path)
        return path
    ctx.store.get_file(key, path)
    prune_cache(cache, ctx.settings.cache_max_bytes, keep=path)
    return path


def _input_hashes(ctx: ServiceContext, spec: StageSpec, uploaded: dict) -> dict[str, str]:
    """Content hashes of the user inputs ``spec`` declares that this episode or worker has."""
    out = {}
    for name in spec.input_names:
        if name in uploaded:
            out[name] = uploaded[name]["sha256"]
        elif name in ctx.plugins:
            out[name] = ctx.plugins[name].sha256
    return out


def _input_paths(ctx: ServiceContext, spec: StageSpec, uploaded: dict) -> dict[str, Path]:
    out = {}
    for name in spec.input_names:
        if name in uploaded:
            out[name] = fetch_cached(ctx, uploaded[name]["key"], uploaded[name]["sha256"], f".{name}")
        elif name in ctx.plugins:
            out[name] = ctx.plugins[name].path
    return out


def prune_cache(folder: Path, max_bytes: int, keep: Path) -> None:
    """Remove the least recently used files until ``folder`` holds at most ``max_bytes``."""
    try:
        files = sorted((p for p in folder.iterdir() if p.is_file() and p != keep), key=lambda p: p.stat().st_atime)
        total = sum(p.stat().st_size for p in files) + keep.stat().st_size
        for p in files:
            if total <= max_bytes:
                break
            total -= p.stat().st_size
            p.unlink(missing_ok=True)
    except OSError:  # a concurrent process pruned first
        pass


def _backoff(ctx: ServiceContext, attempt: int) -> float:
    return min(600.0, ctx.settings.retry_backoff_s * 2.0 ** max(0, attempt - 1))


def execute_stage(ctx: ServiceContext, episode_id: str, stage: str, owner: str | None = None,
                  runner: StageRunner = run_stage) -> ExecResult:
    """Run ``stage`` of ``episode_id`` if it is its turn (see the module docstring).

    ``runner`` runs the stage: :func:`~megovista_core.stage.run_stage` in this thread, or embedded
    mode's :func:`~megovista_core.scheduler.run_stage_isolated` (a process of its own)."""
    owner = owner or ctx.owner
    if stage not in ctx.plan.stages:
        return ExecResult(Outcome.NOOP, detail=f"stage {stage} is not in this worker's plan")
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        runs = orchestrator.runs_of(s, episode_id)
        run = runs.get(stage)
        if ep is None or run is None or run.status in RUN_TERMINAL:
            return ExecResult(Outcome.NOOP)
        if not orchestrator.drives(ctx, ep):  # another deployment's episode
            return ExecResult(Outcome.NOOP, detail=f"episode plan {ep.plan} is not this worker's")
        if ep.state not in ACTIVE_STATES:
            if run.status == QUEUED:
                run.status, run.message = CANCELED, f"episode {ep.state}"
            return ExecResult(Outcome.NOOP, detail=f"episode {ep.state}")
        deps = {d: runs.get(d) for d in ctx.plan.deps(stage)}
        if not all(r is not None and r.status == SUCCEEDED for r in deps.values()):
            return ExecResult(Outcome.WAITING)
        dep_hashes = {d: r.input_hash for d, r in deps.items()}
        dep_keys = {d: r.artifact_key for d, r in deps.items()}
        run_id, recording_key, sha = run.id, ep.recording_key, ep.sha256
        stage_params = (ep.params or {}).get(stage)
        uploaded = dict(ep.inputs or {})
    token = _lease(ctx, run_id, owner)
    if token is None:
        if _give_up(ctx, run_id):
            orchestrator.fail(ctx, episode_id, stage, "attempts",
                              f"stage {stage} gave up after {ctx.settings.max_attempts} attempts "
                              "(workers lost or retries spent)")
            return ExecResult(Outcome.FAILED, detail="attempts")
        return ExecResult(Outcome.LEASED)
    attempt = _attempt(ctx, run_id)
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        if ep.state == QUEUED:
            orchestrator.set_state(s, ep, RUNNING, (QUEUED,), started_at=ep.started_at or utcnow())
    t0 = time.perf_counter()
    scratch = None
    try:
        spec = ctx.plan.specs[stage]
        params = ctx.plan.params(stage, stage_params)
        hashes = _input_hashes(ctx, spec, uploaded)
        key = ctx.plan.key(stage, params, sha, dep_hashes, hashes)
        prefix = keys.artifact_prefix(episode_id, stage, key)
        _record(ctx, run_id, token, input_hash=key, artifact_key=prefix)
        if ctx.store.exists(keys.manifest_key(prefix)):
            manifest = json.loads(ctx.store.get_bytes(keys.manifest_key(prefix)))
            ok = _record(ctx, run_id, token, status=SUCCEEDED, finished_at=utcnow(), progress=100.0,
                         message="reused", reused=True, wall_time_s=round(time.perf_counter() - t0, 3),
                         peak_rss_bytes=manifest.get("peak_rss_bytes"), summary=manifest.get("summary"))
            return _after_success(ctx, episode_id, stage, ok, Outcome.REUSED)
        scratch = orchestrator.scratch_dir(ctx, f"runs/{episode_id}-{stage}-{token}")
        with Heartbeat(ctx, run_id, token, episode_id) as hb:
            hb.progress(0.0, "fetching inputs")
            recording = fetch_cached(ctx, recording_key, sha, ".mcap")
            user = _input_paths(ctx, spec, uploaded)
            dep_folders = {}
            for d, dkey in dep_keys.items():
                dep_folders[d] = scratch / "deps" / d
                ctx.store.download_folder(dkey, dep_folders[d])
            folder = scratch / "out" / key
            result = runner(spec, params,
                            StageInputs(recording, dep_folders, user, {"recording": sha, **hashes}),
                            folder, key, hb.progress)
            hb.beat()
            if hb.abort == "lost":
                raise StageAborted("lost")
            ctx.store.upload_folder(folder, prefix)  # finished work is kept, even if canceled
            if hb.abort:
                raise StageAborted(hb.abort)
        m = result.manifest
        ok = _record(ctx, run_id, token, status=SUCCEEDED, finished_at=utcnow(), progress=100.0,
                     message="done", wall_time_s=m.get("wall_time_s"), peak_rss_bytes=m.get("peak_rss_bytes"),
                     summary=m.get("summary"))
        return _after_success(ctx, episode_id, stage, ok, Outcome.SUCCEEDED)
    except StageAborted as e:
        if e.reason == "canceled":
            _record(ctx, run_id, token, status=CANCELED, finished_at=utcnow(), message="canceled")
            return ExecResult(Outcome.CANCELED)
        return ExecResult(Outcome.LOST)
    except (InputError, QualityError) as e:
        kind = "input" if isinstance(e, InputError) else "quality"
        return _failed(ctx, episode_id, stage, run_id, token, kind, str(e), _where(e))
    except (TransientError, OSError, OperationalError, ObjectNotFound) as e:
        what = public_reason(e)
        if attempt >= ctx.settings.max_attempts:
            return _failed(ctx, episode_id, stage, run_id, token, "transient",
                           f"{what} (after {attempt} attempts)", {})
        delay = _backoff(ctx, attempt)
        retry_at = utcnow() + timedelta(seconds=delay)
        _record(ctx, run_id, token, status=QUEUED, dispatched_at=retry_at, lease_expires_at=None,
                message=f"retrying in {delay:.0f} s: {what}"[:500],
                error={"kind": "transient", "message": what})
        _event(ctx, episode_id, "stage:retry", stage, {"attempt": attempt, "retry_in_s": delay, "reason": what})
        log.warning("stage %s of %s: transient %s, retry in %.0f s", stage, episode_id, e, delay)
        return ExecResult(Outcome.RETRY, retry_in_s=delay, detail=str(e))
    except Exception as e:  # a bug: fail visibly, never retry forever
        # the traceback stays on the server: its log and an events row, never the API
        log.exception("stage %s of %s crashed", stage, episode_id)
        _event(ctx, episode_id, "stage:crashed", stage,
               {"exception": type(e).__name__, "traceback": traceback.format_exc(limit=12)[-8000:]})
        return _failed(ctx, episode_id, stage, run_id, token, "internal",
                       f"internal error in stage {stage} ({type(e).__name__}); the server log has the details",
                       {})
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def public_reason(e: BaseException) -> str:
    """What a transient error says to a client: its type and reason, no local paths (an
    ``OSError`` shows its errno and strerror, not the file name)."""
    if isinstance(e, OSError) and e.strerror:
        return f"{type(e).__name__}: [Errno {e.errno}] {e.strerror}"
    if isinstance(e, OperationalError):
        return f"{type(e).__name__}: the database did not answer"
    return redact(f"{type(e).__name__}: {e}")


def _event(ctx: ServiceContext, episode_id: str, kind: str, stage: str, detail: dict) -> None:
    try:
        with ctx.db.session() as s:
            ep = s.get(Episode, episode_id)
            if ep is not None:
                orchestrator.record_event(s, ep, kind, stage=stage, detail=detail)
    except Exception:  # the database is what failed: the log has it
        log.warning("could not record %s of %s/%s", kind, episode_id, stage, exc_info=True)


def _where(e: InputError | QualityError) -> dict:
    return {k: getattr(e, k) for k in ("topic", "field", "rule") if getattr(e, k, None)}


def _failed(ctx: ServiceContext, episode_id: str, stage: str, run_id: int, token: int, kind: str,
            message: str, detail: dict) -> ExecResult:
    if _record(ctx, run_id, token, status=FAILED, finished_at=utcnow(), message=message[:500],
               error={"kind": kind, "message": message, **detail}):
        orchestrator.fail(ctx, episode_id, stage, kind, message,
                          {k: v for k, v in detail.items() if k != "traceback"})
        return ExecResult(Outcome.FAILED, detail=message)
    return ExecResult(Outcome.LOST)


def _after_success(ctx: ServiceContext, episode_id: str, stage: str, recorded: bool,
                   outcome: Outcome) -> ExecResult:
    if not recorded:
        return ExecResult(Outcome.LOST)
    with ctx.db.session() as s:
        ep = s.get(Episode, episode_id)
        orchestrator.record_event(s, ep, f"stage:{outcome.value}", stage=stage)
    orchestrator.advance(ctx, episode_id)
    return ExecResult(outcome)
