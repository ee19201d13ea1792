"""API keys: random secrets stored only as SHA-256, with scopes and one project.

A key reads ``mgv_<prefix>_<secret>``: the prefix (public, shown in listings) names the key,
the secret (32 random bytes, URL-safe) is never stored. Keys carry scopes — ``upload``,
``read``, ``review``, ``admin`` (``admin`` implies the others) — and a project; a key never sees
another project's episodes, labels or QC.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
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


def authenticate(db: Database, key: str | None) -> Principal | None:
    """The principal of a presented key, or ``None`` when unknown or revoked."""
    if not key or not key.startswith(KEY_PREFIX + "_"):
        return None
    digest = hash_key(key)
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
        return r.rowcount == 1
