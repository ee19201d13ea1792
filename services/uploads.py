"""Uploads like NodeODM and Aria MPS do them: init -> parts (any order, re-sent parts
overwrite) -> optional user inputs (external detections, ``PUT .../inputs/{name}``) -> commit
(size and sha256 verified, the MCAP validated, then each user input against it, the stage
parameters checked — all before queueing; duplicates not processed twice).

A retried init with the same idempotency key returns the same episode. A commit with a
missing part or a size/hash mismatch leaves the upload open (re-send the part, commit again);
a file that is not a valid recording fails the episode at commit with the validator's message
(topic, field, rule); a user input that does not fit the recording (detections of other frames,
a garbage line) is refused at commit with the upload left open, so a corrected input can be sent.
A committed file whose sha256, stage parameters, user inputs and plan equal those of an episode
of the same project that has not failed or been canceled is not processed again: the new
episode becomes a pointer (``duplicate_of``) to the first. The plan compared is the one the
committing process runs, and the plan fixes the gate policy (a plan with ``qc`` publishes only
on its verdict), so an upload to the QC-gated plan never points at an episode published under
an ungated one. (Across projects nothing is shared,
so a key cannot learn what another project uploaded.)
"""

from __future__ import annotations

import hashlib
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError

from megovista_core.errors import InputError
from megovista_core.recording.validate import validate_recording
from services import limits, orchestrator
from services.context import ServiceContext
from services.models import (CANCELED, FAILED, QUEUED, UPLOADING, Episode, UploadPart, utcnow)
from services.orchestrator import Conflict, record_event, set_state
from services.storage import keys

SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
MAX_PARTS = 10000


@dataclass
class NewEpisode:
    """What ``POST /v1/episodes`` accepts (validated by :func:`create_episode`)."""

    name: str = ""
    metadata: dict[str, Any] | None = None
    idempotency_key: str | None = None
    sha256: str | None = None
    size_bytes: int | None = None
    params: dict[str, Any] | None = None
    webhook_url: str | None = None
    webhook_secret: str | None = None


def _check_sha(value: str | None, field: str) -> str | None:
    if value is None:
        return None
    v = value.strip().lower()
    if not SHA256_RE.match(v):
        raise InputError(f"{field} must be 64 hex digits", field=field)
    return v


def create_episode(ctx: ServiceContext, project: str, key_id: str | None, req: NewEpisode) -> tuple[Episode, bool]:
    """Open an upload; returns the episode and whether it was created (False: idempotent retry)."""
    sha = _check_sha(req.sha256, "sha256")
    if req.size_bytes is not None and not (0 < req.size_bytes <= ctx.settings.max_upload_bytes):
        raise InputError(f"size_bytes must be in 1..{ctx.settings.max_upload_bytes}", field="size_bytes")
    if req.webhook_url is not None and not re.match(r"^https?://", req.webhook_url):
        raise InputError("webhook_url must be an http(s) URL", field="webhook_url")
    ctx.plan.check_params(req.params or {})  # 422 naming the field, before anything is stored
    if req.idempotency_key:
        with ctx.db.session() as s:
            ep = s.scalar(select(Episode).where(Episode.project == project,
                                                Episode.idempotency_key == req.idempotency_key))
        if ep is not None:
            if (sha and ep.expected_sha256 and sha != ep.expected_sha256) or \
                    (req.size_bytes and ep.expected_size and req.size_bytes != ep.expected_size):
                raise Conflict("idempotency_key was used for a different file", field="idempotency_key")
            return ep, False
    limits.check_new_upload(ctx, project, req.size_bytes)  # 429 beyond the project's quota
    ep = Episode(project=project, name=req.name[:300], meta=dict(req.metadata or {}), state=UPLOADING,
                 idempotency_key=req.idempotency_key, expected_size=req.size_bytes, expected_sha256=sha,
                 params=dict(req.params or {}), plan=list(ctx.plan.stages), webhook_url=req.webhook_url,
                 webhook_secret=req.webhook_secret, created_by=key_id)
    try:
        with ctx.db.session() as s:
            s.add(ep)
            s.flush()
            record_event(s, ep, "state:uploading")
    except IntegrityError:  # a concurrent init with the same key won
        with ctx.db.session() as s:
            ep = s.scalar(select(Episode).where(Episode.project == project,
                                                Episode.idempotency_key == req.idempotency_key))
        if ep is None:
            raise
        return ep, False
    return ep, True


def _touch(s, episode_id: str) -> None:
    """Mark an upload active (its idle time, for the expiry of abandoned uploads, restarts)."""
    s.execute(update(Episode).where(Episode.id == episode_id).values(updated_at=utcnow())
              .execution_options(synchronize_session=False))


def _require_uploading(ep: Episode) -> None:
    if ep.state != UPLOADING:
        raise Conflict(f"episode {ep.id} is {ep.state}; parts are accepted only while uploading",
                       field="state")


def _store(ctx: ServiceContext, key: str, chunks: Iterable[bytes], limit: int,
           too_large: Callable[[], InputError], want: str | None, what: str, field: str,
           sha_field: str, sha_rule: str) -> tuple[int, str]:
    """Spool ``chunks`` (at most ``limit`` bytes, not empty), check their sha256 against ``want``
    and store them at ``key``; their size and sha256."""
    h = hashlib.sha256()
    size = 0
    with tempfile.SpooledTemporaryFile(max_size=16 << 20, dir=_tmp(ctx)) as f:
        for chunk in chunks:
            size += len(chunk)
            if size > limit:
                raise too_large()
            h.update(chunk)
            f.write(chunk)
        if size == 0:
            raise InputError(f"empty {what}", field=field)
        digest = h.hexdigest()
        if want and want != digest:
            raise InputError(f"{what} arrived with sha256 {digest}, the client sent {want}",
                             field=sha_field, rule=sha_rule)
        f.seek(0)
        ctx.store.put_stream(key, f)  # type: ignore[arg-type]
    return size, digest


def put_part(ctx: ServiceContext, ep: Episode, number: int, chunks: Iterable[bytes],
             sha256: str | None = None) -> UploadPart:
    """Store part ``number`` (1-based) from ``chunks``; a re-sent part replaces the old one.

    Raises:
        InputError: bad number, too large, or its sha256 differs from ``sha256``.
    """
    _require_uploading(ep)
    if not 1 <= number <= MAX_PARTS:
        raise InputError(f"part number must be in 1..{MAX_PARTS}", field="n")
    want = _check_sha(sha256, "X-Part-Sha256")
    budget, rule = limits.part_budget(ctx, ep, number)

    def too_large() -> InputError:
        if rule == "project_max_upload_bytes":
            return limits.QuotaExceeded(f"part {number} exceeds the project's quota of bytes in "
                                        "open uploads", field="n", rule=rule)
        return InputError(f"part {number} is larger than the {budget} bytes left under {rule}",
                          field="n", rule=rule)

    key = keys.part_key(ep.id, number)
    size, digest = _store(ctx, key, chunks, budget, too_large, want, f"part {number}", "n",
                          "X-Part-Sha256", "part hash must match")
    with ctx.db.session() as s:
        part = s.merge(UploadPart(episode_id=ep.id, number=number, size_bytes=size, sha256=digest,
                                  key=key, received_at=utcnow()))
        _touch(s, ep.id)
    return part


def put_input(ctx: ServiceContext, ep: Episode, name: str, chunks: Iterable[bytes],
              sha256: str | None = None) -> dict[str, Any]:
    """Store the user input ``name`` (a re-sent input replaces the old one); it is checked
    against the recording at commit.

    Raises:
        InputError: no stage of the plan reads an uploaded input of that name, too large, empty,
            or its sha256 differs from ``sha256``.
    """
    _require_uploading(ep)
    known = ctx.plan.user_inputs(source="upload")
    if name not in known:
        raise InputError(f"no stage of the plan reads an uploaded input {name!r}; inputs: "
                         f"{', '.join(known) or 'none'}", field="name")
    want = _check_sha(sha256, "X-Sha256")
    limit = ctx.settings.max_part_bytes
    key = keys.input_key(ep.id, name)
    size, digest = _store(ctx, key, chunks, limit,
                          lambda: InputError(f"input larger than {limit} bytes", field=name,
                                             rule="max_part_bytes"),
                          want, f"input {name}", name, "X-Sha256", "hash must match")
    entry = {"key": key, "sha256": digest, "size_bytes": size}
    with ctx.db.session() as s:
        e = s.get(Episode, ep.id)
        e.inputs = {**(e.inputs or {}), name: entry}
        e.updated_at = utcnow()
        record_event(s, e, "input", detail={"name": name, "sha256": digest, "size_bytes": size})
    return {"name": name, **entry}


def _check_inputs(ctx: ServiceContext, ep: Episode, recording: Path, tmp: Path) -> None:
    """Each uploaded input against the recording (its declared check), and the parameters."""
    known = ctx.plan.user_inputs(source="upload")
    for name, entry in (ep.inputs or {}).items():
        path = tmp / f"input-{name}"
        ctx.store.get_file(entry["key"], path)
        known[name].validate(path, recording)
    ctx.plan.check_params(ep.params or {})


def _input_digests(ep: Episode) -> dict[str, str]:
    return {k: v.get("sha256") for k, v in (ep.inputs or {}).items()}


def _same_work(a: Episode, b: Episode) -> bool:
    """Would ``a`` and ``b`` (same file) compute the same labels under the same gate: equal
    parameters, user inputs and plan?"""
    return ((a.params or {}) == (b.params or {}) and _input_digests(a) == _input_digests(b)
            and set(a.plan or []) == set(b.plan or []))


def list_parts(ctx: ServiceContext, episode_id: str) -> list[UploadPart]:
    with ctx.db.session() as s:
        return list(s.scalars(select(UploadPart).where(UploadPart.episode_id == episode_id)
                              .order_by(UploadPart.number)))


def _tmp(ctx: ServiceContext) -> Path:
    p = Path(ctx.settings.work_dir) / "uploads"
    p.mkdir(parents=True, exist_ok=True)
    return p


def commit(ctx: ServiceContext, ep: Episode, size_bytes: int | None = None,
           sha256: str | None = None, parts: int | None = None) -> tuple[Episode, Episode | None]:
    """Verify, validate and queue an upload.

    Returns:
        The episode and, when the file was already processed in this project, the original
        episode (the new one then points at it and nothing is queued).

    Raises:
        InputError: missing parts, size or hash mismatch, a user input that does not fit the
            recording, bad parameters (the upload stays open), or an invalid recording (the
            episode fails, ``last_error`` names the rule).
        Conflict: the episode is not uploading.
    """
    if ep.state != UPLOADING:
        if ep.committed_at is not None and ep.state != FAILED:
            return ep, None  # a retried commit
        _require_uploading(ep)
    want_sha = _check_sha(sha256, "sha256") or ep.expected_sha256
    want_size = size_bytes or ep.expected_size
    have = list_parts(ctx, ep.id)
    numbers = [p.number for p in have]
    if not numbers:
        raise InputError("no parts uploaded", field="parts")
    expected = list(range(1, (parts or max(numbers)) + 1))
    missing = sorted(set(expected) - set(numbers))
    if missing:
        raise InputError(f"missing part(s) {', '.join(map(str, missing[:20]))}", field="parts",
                         rule="parts 1..N, all present")
    extra = sorted(set(numbers) - set(expected))
    if extra:
        raise InputError(f"parts beyond {len(expected)}: {', '.join(map(str, extra[:20]))}", field="parts")
    total = sum(p.size_bytes for p in have)
    if want_size is not None and total != want_size:
        raise InputError(f"the parts add up to {total} bytes, the client announced {want_size}",
                         field="size_bytes", rule="size must match")
    with tempfile.TemporaryDirectory(prefix="commit-", dir=_tmp(ctx)) as tmp:
        path = Path(tmp) / "recording.mcap"
        digest = _assemble(ctx, have, path)
        if want_sha is not None and digest != want_sha:
            raise InputError(f"the file's sha256 is {digest}, the client announced {want_sha}",
                             field="sha256", rule="hash must match")
        try:
            summary = validate_recording(path, decode=ctx.settings.validate_decode)
        except InputError as e:
            with ctx.db.session() as s:
                e_ep = s.get(Episode, ep.id)
                e_ep.size_bytes, e_ep.sha256 = total, digest
                set_state(s, e_ep, FAILED, (UPLOADING,), finished_at=utcnow(), last_error={
                    "stage": "upload", "kind": "input", "message": str(e),
                    **{k: getattr(e, k) for k in ("topic", "field", "rule") if getattr(e, k, None)}})
            ctx.store.delete_prefix(keys.parts_prefix(ep.id))
            raise
        _check_inputs(ctx, ep, path, Path(tmp))  # a bad input leaves the upload open
        ep.plan = list(ctx.plan.stages)  # the plan it will run under (the gate policy with it)
        with ctx.db.session() as s:
            candidates = s.scalars(select(Episode).where(
                Episode.project == ep.project, Episode.sha256 == digest, Episode.id != ep.id,
                Episode.duplicate_of.is_(None), Episode.state.notin_((FAILED, CANCELED, UPLOADING)))
                .order_by(Episode.created_at))
            original = next((c for c in candidates if _same_work(c, ep)), None)
        if original is None:
            ctx.store.put_file(keys.recording_key(ep.id), path)
    now = utcnow()
    with ctx.db.session() as s:
        e = s.get(Episode, ep.id)
        e.size_bytes, e.sha256, e.committed_at = total, digest, now
        e.plan = list(ctx.plan.stages)
        e.recording_summary = {**summary.to_dict(), "path": keys.recording_key(ep.id)}
        if original is not None:
            e.duplicate_of = original.id
            record_event(s, e, "deduplicated", detail={"duplicate_of": original.id})
            moved = set_state(s, e, original.state, (UPLOADING,), finished_at=now)
        else:
            e.recording_key = keys.recording_key(ep.id)
            moved = set_state(s, e, QUEUED, (UPLOADING,))
        if not moved:
            raise Conflict(f"episode {ep.id} changed state during its commit", field="state")
    ctx.store.delete_prefix(keys.parts_prefix(ep.id))
    if original is None:
        orchestrator.start_episode(ctx, ep.id)
    with ctx.db.session() as s:
        return s.get(Episode, ep.id), original


def _assemble(ctx: ServiceContext, parts: list[UploadPart], path: Path) -> str:
    """Concatenate the parts in order into ``path``; returns the file's sha256."""
    h = hashlib.sha256()
    with open(path, "wb") as out:
        for p in parts:
            with ctx.store.open(p.key) as src:
                while True:
                    b = src.read(1 << 20)
                    if not b:
                        break
                    h.update(b)
                    out.write(b)
    return h.hexdigest()

