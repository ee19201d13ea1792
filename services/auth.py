"""API keys: random secrets stored only as SHA-256, with scopes and one project.

A key reads ``mgv_<prefix>_<secret>``: the prefix (public, shown in listings) names the key,
the secret (32 random bytes, URL-safe) is never stored. Keys carry scopes — ``upload``,
``read``, ``review``, ``admin`` (``admin`` implies the others) — and a project; a key never sees
another project's episodes, labels or QC.

An API process remembers a verified key's principal for ``auth_cache_s`` (5 s), by the key's
SHA-256, so a poll does not look its key up every time; the comparison stays constant-time and
only the hash is held.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass

from sqlalchemy import select, update

from megovista_core.errors import InputError
from services.db import Database
from services.models import ApiKey, utcnow

SCOPES = ("upload", "read", "review", "admin")
KEY_PREFIX = "mgv"


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's id, project and scopes."""

    key_id: str
    project: str
    scopes: frozenset[str]

    def has(self, scope: str) -> bool:
        return scope in self.scopes or "admin" in self.scopes


def hash_key(key: str) -> str:
    """SHA-256 (hex) of a full key string."""
    return hashlib.sha256(key.encode()).hexdigest()


def parse_scopes(text: str | list[str] | tuple[str, ...]) -> list[str]:
    """Scopes from ``"upload,read"`` or a list; refuses unknown ones."""
    items = text.split(",") if isinstance(text, str) else list(text)
    scopes = sorted({s.strip() for s in items if s.strip()})
    bad = [s for s in scopes if s not in SCOPES]
    if bad or not scopes:
        raise InputError(f"scopes must be some of {', '.join(SCOPES)}, got {', '.join(bad) or 'none'}",
                         field="scopes")
    return scopes


def create_api_key(db: Database, project: str, scopes: str | list[str], name: str = "") -> tuple[str, ApiKey]:
    """Create a key; returns the full key (shown once) and its row."""
    if not project or len(project) > 100 or not all(c.isalnum() or c in "-_." for c in project):
        raise InputError("project must be 1-100 characters of letters, digits, '-', '_' or '.'",
                         field="project")
    scope_list = parse_scopes(scopes)
    prefix = secrets.token_hex(6)
    key = f"{KEY_PREFIX}_{prefix}_{secrets.token_urlsafe(32)}"
    row = ApiKey(prefix=prefix, key_sha256=hash_key(key), name=name, project=project,
                 scopes=",".join(scope_list))
    with db.session() as s:
        s.add(row)
    return key, row


class _VerifiedKeys:
    """Principals of keys verified in the last ``ttl`` seconds, by the key's SHA-256 (the key
    itself is never held). Only keys the database accepted enter; an entry is re-checked
    against the database once its time is up, and :func:`revoke_api_key` empties it."""

    MAX = 10_000

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries: dict[tuple[str, str], tuple[str, Principal, float]] = {}

    def get(self, url: str, digest: str) -> Principal | None:
        with self._lock:
            hit = self._entries.get((url, digest))
        if hit is None or hit[2] < time.monotonic():
            return None
        stored, principal, _ = hit
        return principal if hmac.compare_digest(stored, digest) else None

    def put(self, url: str, digest: str, principal: Principal, ttl: float) -> None:
        with self._lock:
            if len(self._entries) >= self.MAX:
                self._entries.clear()
            self._entries[(url, digest)] = (digest, principal, time.monotonic() + ttl)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


VERIFIED = _VerifiedKeys()


def authenticate(db: Database, key: str | None, cache_s: float = 0.0) -> Principal | None:
    """The principal of a presented key, or ``None`` when unknown or revoked.

    Args:
        db: the database holding the keys (SHA-256 of each).
        key: the presented key.
        cache_s: trust a verification of this key made less than this long ago in this
            process (the API's ``auth_cache_s``); 0 always asks the database.
    """
    if not key or not key.startswith(KEY_PREFIX + "_"):
        return None
    digest = hash_key(key)
    if cache_s > 0:
        hit = VERIFIED.get(db.url, digest)
        if hit is not None:
            return hit
    p = _lookup(db, digest)
    if p is not None and cache_s > 0:
        VERIFIED.put(db.url, digest, p, cache_s)
    return p


def recently_verified(db: Database, key: str | None) -> Principal | None:
    """The principal of ``key`` when this process verified it within its cache time (no
    database access: the API's event loop asks this before a lookup on a worker thread)."""
    if not key or not key.startswith(KEY_PREFIX + "_"):
        return None
    return VERIFIED.get(db.url, hash_key(key))


def _lookup(db: Database, digest: str) -> Principal | None:
    with db.session() as s:
        row = s.scalar(select(ApiKey).where(ApiKey.key_sha256 == digest))
        if row is None or row.revoked_at is not None or not hmac.compare_digest(row.key_sha256, digest):
            return None
        now = utcnow()
        if row.last_used_at is None or (now - row.last_used_at).total_seconds() > 60:
            s.execute(update(ApiKey).where(ApiKey.id == row.id).values(last_used_at=now))
        return Principal(row.id, row.project, frozenset(row.scopes.split(",")))


def revoke_api_key(db: Database, prefix: str) -> bool:
    """Revoke the key with that public prefix; True when one was revoked."""
    with db.session() as s:
        r = s.execute(update(ApiKey).where(ApiKey.prefix == prefix, ApiKey.revoked_at.is_(None))
                      .values(revoked_at=utcnow()))
    VERIFIED.clear()  # this process stops accepting it at once; others within auth_cache_s
    return r.rowcount == 1
