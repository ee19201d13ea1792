"""The API's verified-key cache (``auth_cache_s``): a poll skips the key lookup, only the key's
SHA-256 is held, a revoke in this process takes effect at once and one made elsewhere within
the cache time."""

from __future__ import annotations

import time
from pathlib import Path

from sqlalchemy import update

from services import auth
from services.auth import authenticate, create_api_key, hash_key, recently_verified, revoke_api_key
from services.db import Database, upgrade
from services.models import ApiKey, utcnow


def test_verified_keys_are_cached_by_hash_and_revocation_is_bounded(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'keys.db'}"
    upgrade(url)
    db = Database(url)
    try:
        key, row = create_api_key(db, "p", "read")
        assert recently_verified(db, key) is None
        p = authenticate(db, key, cache_s=0.5)
        assert p is not None and p.project == "p" and recently_verified(db, key) == p
        held = [k for k in auth.VERIFIED._entries if k[0] == url]
        assert held == [(url, hash_key(key))] and all(key not in str(v) for v in auth.VERIFIED._entries.values())
        assert recently_verified(db, key[:-1] + ("A" if key[-1] != "A" else "B")) is None  # another key
        # revoked by another process (its own cache): this one accepts it until the time is up
        with db.session() as s:
            s.execute(update(ApiKey).where(ApiKey.id == row.id).values(revoked_at=utcnow()))
        assert authenticate(db, key, cache_s=0.5) == p
        assert authenticate(db, key) is None  # no cache: the database says no at once
        time.sleep(0.6)
        assert recently_verified(db, key) is None and authenticate(db, key, cache_s=0.5) is None
        # revoked in this process: at once
        key2, row2 = create_api_key(db, "p", "read")
        assert authenticate(db, key2, cache_s=60) is not None
        assert revoke_api_key(db, row2.prefix)
        assert recently_verified(db, key2) is None and authenticate(db, key2, cache_s=60) is None
    finally:
        auth.VERIFIED.clear()
        db.dispose()
