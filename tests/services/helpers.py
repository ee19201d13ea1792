"""Client-side helpers of the service tests: upload in parts, wait for a state."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any, Callable, Sequence


def split(data: bytes, n: int) -> list[bytes]:
    """``data`` in ``n`` nearly equal parts."""
    step = -(-len(data) // n)
    return [data[i:i + step] for i in range(0, len(data), step)]


def upload(client: Any, key: str, path: Path, parts: int = 3, order: Sequence[int] | None = None,
           resend: Sequence[int] = (), name: str = "test", commit: bool = True,
           inputs: dict[str, Path] | None = None, **init: Any) -> tuple[str, Any]:
    """Upload ``path`` in ``parts`` (1-based ``order``, ``resend`` parts sent twice, the first
    time corrupted so only the re-sent copy is right) and the user ``inputs`` (name -> file);
    returns (episode id, commit response)."""
    data = Path(path).read_bytes()
    h = {"Authorization": f"Bearer {key}"}
    body = {"name": name, "sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data), **init}
    r = client.post("/v1/episodes", json=body, headers=h)
    assert r.status_code in (200, 201), r.text
    eid = r.json()["id"]
    chunks = split(data, parts)
    for n in (order or range(1, len(chunks) + 1)):
        if n in resend:  # first a damaged copy, then the right one overwrites it
            bad = bytes([chunks[n - 1][0] ^ 0xFF]) + chunks[n - 1][1:]
            r = client.put(f"/v1/episodes/{eid}/parts/{n}", content=bad, headers=h)
            assert r.status_code == 200, r.text
        r = client.put(f"/v1/episodes/{eid}/parts/{n}", content=chunks[n - 1],
                       headers={**h, "X-Part-Sha256": hashlib.sha256(chunks[n - 1]).hexdigest()})
        assert r.status_code == 200, r.text
    for input_name, input_path in (inputs or {}).items():
        body_bytes = Path(input_path).read_bytes()
        r = client.put(f"/v1/episodes/{eid}/inputs/{input_name}", content=body_bytes,
                       headers={**h, "X-Sha256": hashlib.sha256(body_bytes).hexdigest()})
        assert r.status_code == 200, r.text
    if not commit:
        return eid, None
    return eid, client.post(f"/v1/episodes/{eid}/commit", json={}, headers=h)


def wait_for(fetch: Callable[[], dict], done: Callable[[dict], bool], timeout_s: float = 60.0,
             interval_s: float = 0.1) -> dict:
    """Poll ``fetch`` until ``done``; the last value, or AssertionError with it."""
    deadline = time.monotonic() + timeout_s
    last: dict = {}
    while time.monotonic() < deadline:
        last = fetch()
        if done(last):
            return last
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s; last: {last}")


def episode(client: Any, key: str, eid: str) -> dict:
    r = client.get(f"/v1/episodes/{eid}", headers={"Authorization": f"Bearer {key}"})
    assert r.status_code == 200, r.text
    return r.json()


def wait_state(client: Any, key: str, eid: str, states: Sequence[str], timeout_s: float = 60.0) -> dict:
    return wait_for(lambda: episode(client, key, eid), lambda e: e["state"] in states, timeout_s)
