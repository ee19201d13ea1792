"""A Python client of the MEgoVista API (DESIGN 7): resumable uploads, waiting, downloads.

:func:`upload_recording` does what ``megovista upload`` does: hash the file (the whole file and
each part in one pass), open the upload with an idempotency key derived from the file's
sha256, its stage parameters and its user inputs — so a re-run of an interrupted upload finds
the same episode — ask which parts arrived (``GET .../parts``) and send only those missing or
different, put the user inputs (external detections) that are not there yet, and commit.
:func:`wait_for_episode` polls until the episode is done; :func:`download_labels` and
:func:`download_export` fetch published labels.

Transient trouble (connection errors, 429, 502/503/504) is retried with back-off; a bad input
(400/422: the server names topic, field and rule) raises :class:`InputError`; anything else
:class:`ApiError`.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import httpx

from megovista_core.errors import InputError, MegovistaError

KEY_ENV = "MEGOVISTA_API_KEY"
SERVER_ENV = "MEGOVISTA_SERVER"
DEFAULT_PART_BYTES = 16 * 1024 * 1024
BLOCK_BYTES = 256 * 1024
DONE_STATES = ("published", "failed", "qc_failed", "canceled")
RETRY_STATUS = (429, 502, 503, 504)

Bytes = Callable[[int], None]  # progress: bytes just done


class ApiError(MegovistaError):
    """An API answer that is not a bad input: 401, 403, 404, 409, 5xx after retries.

    Attributes:
        status: the HTTP status. detail: the answer's ``detail``.
    """

    def __init__(self, message: str, status: int, detail: Any = None) -> None:
        super().__init__(message)
        self.status, self.detail = status, detail


def _detail(r: httpx.Response) -> Any:
    try:
        return r.json().get("detail")
    except (ValueError, AttributeError):
        return r.text[:500]


def _raise_for(r: httpx.Response, what: str) -> None:
    if r.status_code < 400:
        return
    d = _detail(r)
    if r.status_code in (400, 422):
        if isinstance(d, dict):
            raise InputError(f"{what}: {d.get('message', d)}", topic=d.get("topic"),
                             field=d.get("field"), rule=d.get("rule"))
        raise InputError(f"{what}: {d}")
    message = d.get("message") if isinstance(d, dict) else d
    raise ApiError(f"{what}: HTTP {r.status_code}: {message}", r.status_code, d)


class ServiceClient:
    """The API over HTTP.

    Args:
        server: the base URL (``http://host:8000``); ignored when ``http`` is given.
        key: the API key (``Authorization: Bearer``).
        http: an ``httpx.Client`` to use instead (e.g. FastAPI's ``TestClient``); the
            caller closes it.
        timeout_s: per request.
        retries: attempts for transient trouble. backoff_s: the first wait, doubling.
    """

    def __init__(self, server: str | None = None, key: str | None = None, *,
                 http: httpx.Client | None = None, timeout_s: float = 120.0, retries: int = 6,
                 backoff_s: float = 0.5) -> None:
        self._owns = http is None
        if http is None:
            if not server:
                raise InputError("no server: give --server URL or set MEGOVISTA_SERVER",
                                 field="--server")
            http = httpx.Client(base_url=server.rstrip("/"), timeout=timeout_s)
        self.http = http
        self.server = str(http.base_url).rstrip("/")
        self.headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.retries, self.backoff_s = max(1, retries), backoff_s

    def close(self) -> None:
        """Close the connection pool (not an ``http`` client given by the caller)."""
        if self._owns:
            self.http.close()

    def __enter__(self) -> "ServiceClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, path: str, what: str, *,
                body: Callable[[], Any] | None = None, **kw: Any) -> httpx.Response:
        """One call, retried on transient trouble; ``body()`` makes a fresh request body per
        attempt (a generator cannot be sent twice)."""
        wait = self.backoff_s
        headers = {**self.headers, **kw.pop("headers", {})}
        for attempt in range(1, self.retries + 1):
            extra = {"content": body()} if body is not None else {}
            try:
                r = self.http.request(method, path, headers=headers, **kw, **extra)
            except httpx.TransportError as e:
                if attempt == self.retries:
                    raise ApiError(f"{what}: {self.server} does not answer ({e})", 0) from None
                time.sleep(wait)
                wait *= 2
                continue
            if r.status_code in RETRY_STATUS and attempt < self.retries:
                after = r.headers.get("Retry-After")
                time.sleep(float(after) if after and after.replace(".", "", 1).isdigit() else wait)
                wait *= 2
                continue
            _raise_for(r, what)
            return r
        raise AssertionError("unreachable")  # pragma: no cover

    # ---------------------------------------------------------------------- the API's calls
    def create_episode(self, body: Mapping[str, Any]) -> tuple[dict, bool]:
        """``POST /v1/episodes``; (episode, created) — False: the idempotency key's episode."""
        r = self.request("POST", "/v1/episodes", "opening the upload", json=dict(body))
        return r.json(), r.status_code == 201

    def parts(self, episode_id: str) -> dict[int, dict]:
        r = self.request("GET", f"/v1/episodes/{episode_id}/parts", "listing the parts")
        return {int(p["n"]): p for p in r.json()}

    def put_part(self, episode_id: str, n: int, data: bytes, *, on_bytes: Bytes | None = None,
                 max_rate: float | None = None) -> dict:
        sha = hashlib.sha256(data).hexdigest()
        r = self.request("PUT", f"/v1/episodes/{episode_id}/parts/{n}", f"part {n}",
                         body=lambda: _blocks(data, on_bytes, max_rate),
                         headers={"X-Part-Sha256": sha, "Content-Length": str(len(data)),
                                  "Content-Type": "application/octet-stream"})
        return r.json()

    def put_input(self, episode_id: str, name: str, data: bytes) -> dict:
        r = self.request("PUT", f"/v1/episodes/{episode_id}/inputs/{name}", f"input {name}",
                         content=data, headers={"X-Sha256": hashlib.sha256(data).hexdigest()})
        return r.json()

    def commit(self, episode_id: str, size_bytes: int, sha256: str, parts: int) -> dict:
        r = self.request("POST", f"/v1/episodes/{episode_id}/commit", "commit",
                         json={"size_bytes": size_bytes, "sha256": sha256, "parts": parts})
        return r.json()

    def episode(self, episode_id: str) -> dict:
        return self.request("GET", f"/v1/episodes/{episode_id}", "episode").json()

    def stream_to(self, path: str, what: str, dest: Path, on_bytes: Bytes | None = None) -> int:
        """GET ``path`` into the file ``dest`` (written whole or not at all); its size."""
        tmp = dest.with_name(dest.name + ".part")
        wait = self.backoff_s
        for attempt in range(1, self.retries + 1):
            try:
                with self.http.stream("GET", path, headers=self.headers) as r:
                    if r.status_code in RETRY_STATUS and attempt < self.retries:
                        time.sleep(wait)
                        wait *= 2
                        continue
                    if r.status_code >= 400:
                        r.read()
                        _raise_for(r, what)
                    size = 0
                    with open(tmp, "wb") as f:
                        for b in r.iter_bytes(1 << 20):
                            f.write(b)
                            size += len(b)
                            if on_bytes:
                                on_bytes(len(b))
                os.replace(tmp, dest)
                return size
            except httpx.TransportError as e:
                if attempt == self.retries:
                    raise ApiError(f"{what}: {self.server} does not answer ({e})", 0) from None
                time.sleep(wait)
                wait *= 2
        raise AssertionError("unreachable")  # pragma: no cover


def _blocks(data: bytes, on_bytes: Bytes | None, max_rate: float | None) -> Iterator[bytes]:
    """``data`` in blocks, reporting progress, at most ``max_rate`` bytes/s when given."""
    t0 = time.monotonic()
    sent = 0
    for i in range(0, len(data), BLOCK_BYTES):
        block = data[i:i + BLOCK_BYTES]
        if max_rate:
            ahead = (sent + len(block)) / max_rate - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(ahead)
        yield block
        sent += len(block)
        if on_bytes:
            on_bytes(len(block))


# -------------------------------------------------------------------------------- uploading
@dataclass(frozen=True)
class FileDigest:
    """A file's size and sha256, and each part's sha256 for one part size."""

    path: Path
    size: int
    sha256: str
    part_size: int
    part_sha256: tuple[str, ...]

    @property
    def parts(self) -> int:
        return len(self.part_sha256)

    def read_part(self, n: int) -> bytes:
        with open(self.path, "rb") as f:
            f.seek((n - 1) * self.part_size)
            return f.read(self.part_size)


def digest_file(path: Path, part_size: int, on_bytes: Bytes | None = None,
                whole: bool = True) -> FileDigest:
    """Hash ``path`` and its parts of ``part_size`` bytes in one pass.

    Raises:
        InputError: the file is missing or empty.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p} is not a file", topic=str(p), rule="RECORDING must be a file")
    size = p.stat().st_size
    if size == 0:
        raise InputError(f"{p} is empty", topic=str(p), rule="a recording is a non-empty MCAP")
    h = hashlib.sha256()
    parts = []
    with open(p, "rb") as f:
        while True:
            ph = hashlib.sha256()
            left = part_size
            while left > 0:
                b = f.read(min(left, 4 << 20))
                if not b:
                    break
                left -= len(b)
                ph.update(b)
                if whole:
                    h.update(b)
                if on_bytes:
                    on_bytes(len(b))
            if left == part_size:
                break
            parts.append(ph.hexdigest())
    return FileDigest(p, size, h.hexdigest() if whole else "", part_size, tuple(parts))


def idempotency_key(file_sha256: str, params: Mapping[str, Any] | None,
                    inputs: Mapping[str, str]) -> str:
    """The upload's key: the same file, stage parameters and user inputs give the same key."""
    extra = hashlib.sha256(json.dumps({"params": params or {}, "inputs": dict(sorted(inputs.items()))},
                                      sort_keys=True).encode()).hexdigest()
    return f"megovista-upload:{file_sha256}:{extra[:16]}"


@dataclass
class UploadResult:
    """What :func:`upload_recording` did.

    Attributes:
        episode_id: the episode. resumed: an earlier upload of the same file was continued.
        parts: the file's number of parts. parts_sent / parts_skipped: part numbers sent now /
            found on the server already (with the same sha256).
        inputs_sent / inputs_skipped: user input names.
        committed: this call committed the upload (False: it had been committed before).
        deduplicated: the server found the same work done before (``duplicate_of``).
        episode: the episode as the server last answered.
    """

    episode_id: str
    resumed: bool
    parts: int
    part_size: int
    parts_sent: list[int] = field(default_factory=list)
    parts_skipped: list[int] = field(default_factory=list)
    inputs_sent: list[str] = field(default_factory=list)
    inputs_skipped: list[str] = field(default_factory=list)
    committed: bool = False
    deduplicated: bool = False
    duplicate_of: str | None = None
    bytes_sent: int = 0
    episode: dict = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "episode"} | {
            "state": self.episode.get("state")}


@dataclass
class UploadEvents:
    """Callbacks of an upload (all optional): hashing and sending progress, messages."""

    hashing: Callable[[int, int], None] | None = None      # (done, total) bytes
    sending: Callable[[int, int, int, int], None] | None = None  # (done, total bytes, part, parts)
    note: Callable[[str], None] | None = None


def upload_recording(client: ServiceClient, path: Path, *, name: str | None = None,
                     params: Mapping[str, Any] | None = None,
                     inputs: Mapping[str, Path] | None = None, part_size: int = DEFAULT_PART_BYTES,
                     key: str | None = None, metadata: Mapping[str, Any] | None = None,
                     max_rate: float | None = None, stop_after_parts: int | None = None,
                     events: UploadEvents | None = None) -> UploadResult:
    """Upload ``path`` (resuming an earlier, interrupted upload of the same work) and commit.

    Args:
        client: the API.
        path: the recording.
        name: the episode's name (default: the file's stem).
        params: stage parameters ``{stage: {field: value}}``.
        inputs: user inputs by name (``detections`` -> a DESIGN 4.2 JSON Lines file).
        part_size: bytes per part for a new upload (an upload being resumed keeps its own).
        key: the idempotency key (default: :func:`idempotency_key`).
        metadata: free-form episode metadata.
        max_rate: at most this many bytes/s.
        stop_after_parts: send at most this many parts, then stop without committing.
        events: progress callbacks.

    Raises:
        InputError: a missing file, or the server refused an input (422 naming the field).
        ApiError: any other refusal.
    """
    ev = events or UploadEvents()
    note = ev.note or (lambda _m: None)
    path = Path(path)
    if part_size < 1:
        raise InputError("part size must be positive", field="--part-size")
    total = path.stat().st_size if path.is_file() else 0
    done = [0]

    def hashed(n: int) -> None:
        done[0] += n
        if ev.hashing:
            ev.hashing(done[0], total)

    dig = digest_file(path, part_size, hashed)
    input_data: dict[str, bytes] = {}
    for iname, ipath in (inputs or {}).items():
        try:
            input_data[iname] = Path(ipath).read_bytes()
        except OSError as e:
            raise InputError(f"cannot read input {iname} {ipath}: {e}", topic=str(ipath),
                             field=iname) from None
    input_sha = {k: hashlib.sha256(v).hexdigest() for k, v in input_data.items()}
    body = {"name": name or path.stem, "sha256": dig.sha256, "size_bytes": dig.size,
            "params": dict(params or {}), "idempotency_key": key or idempotency_key(dig.sha256, params, input_sha),
            "metadata": {**(metadata or {}), "client": "megovista upload", "part_size_bytes": dig.part_size,
                         "file_name": path.name}}
    ep, created = client.create_episode(body)
    eid = ep["id"]
    res = UploadResult(eid, resumed=not created, parts=dig.parts, part_size=dig.part_size, episode=ep)
    if ep["state"] != "uploading":
        note(f"episode {eid} was committed before ({ep['state']}); nothing to upload")
        return res
    # an upload being resumed keeps its part size; the server's limit caps a new one
    agreed = int((ep.get("metadata") or {}).get("part_size_bytes") or dig.part_size)
    limit = int((ep.get("upload") or {}).get("max_part_bytes") or agreed)
    if min(agreed, limit) != dig.part_size:
        dig = FileDigest(dig.path, dig.size, dig.sha256, min(agreed, limit),
                         digest_file(path, min(agreed, limit), whole=False).part_sha256)
        res.parts, res.part_size = dig.parts, dig.part_size
    have = client.parts(eid)
    res.parts_skipped = [n for n in range(1, dig.parts + 1)
                         if n in have and have[n]["sha256"] == dig.part_sha256[n - 1]]
    todo = [n for n in range(1, dig.parts + 1) if n not in res.parts_skipped]
    if res.parts_skipped:
        note(f"resuming episode {eid}: {len(res.parts_skipped)} of {dig.parts} parts are there")
    sent_bytes = [sum(min(dig.part_size, dig.size - (n - 1) * dig.part_size) for n in res.parts_skipped)]

    def sending(n_part: int) -> Bytes:
        def on(nbytes: int) -> None:
            sent_bytes[0] += nbytes
            if ev.sending:
                ev.sending(sent_bytes[0], dig.size, n_part, dig.parts)
        return on

    if ev.sending:
        ev.sending(sent_bytes[0], dig.size, 0, dig.parts)
    for n in todo:
        if stop_after_parts is not None and len(res.parts_sent) >= stop_after_parts:
            note(f"stopped after {len(res.parts_sent)} part(s), as asked")
            return res
        data = dig.read_part(n)
        client.put_part(eid, n, data, on_bytes=sending(n), max_rate=max_rate)
        res.parts_sent.append(n)
        res.bytes_sent += len(data)
    ep = client.episode(eid)
    there = {k: v.get("sha256") for k, v in (ep.get("inputs") or {}).items()}
    for iname, data in input_data.items():
        if there.get(iname) == input_sha[iname]:
            res.inputs_skipped.append(iname)
            continue
        client.put_input(eid, iname, data)
        res.inputs_sent.append(iname)
    out = client.commit(eid, dig.size, dig.sha256, dig.parts)
    res.committed = True
    res.deduplicated = bool(out.get("deduplicated"))
    res.duplicate_of = out.get("duplicate_of")
    res.episode = out
    return res


# ----------------------------------------------------------------------- waiting, downloads
def wait_for_episode(client: ServiceClient, episode_id: str, *, interval_s: float = 1.0,
                     timeout_s: float | None = None,
                     on_update: Callable[[dict], None] | None = None) -> dict:
    """Poll until the episode is done (published, failed, qc_failed, canceled); the last view.

    Raises:
        ApiError: past ``timeout_s`` (status 0), or the server refuses.
    """
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        ep = client.episode(episode_id)
        if on_update:
            on_update(ep)
        if ep["state"] in DONE_STATES:
            return ep
        if deadline is not None and time.monotonic() > deadline:
            raise ApiError(f"episode {episode_id} is still {ep['state']} after {timeout_s:g} s", 0, ep)
        time.sleep(interval_s)


def _safe_extract(zip_path: Path, out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    root = out.resolve()
    names = []
    with zipfile.ZipFile(zip_path) as z:
        for info in z.infolist():
            target = (out / info.filename).resolve()
            if root != target and root not in target.parents:
                raise ApiError(f"the labels zip holds a path outside the folder: {info.filename}", 0)
            if info.is_dir():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with z.open(info) as src, open(target, "wb") as dst:
                while b := src.read(1 << 20):
                    dst.write(b)
            names.append(info.filename)
    return sorted(names)


def download_labels(client: ServiceClient, episode_id: str, out: Path,
                    on_bytes: Bytes | None = None) -> list[str]:
    """Fetch the published label folder into ``out``; the files written (relative paths).

    Raises:
        ApiError: not published (409 with the state), unknown episode (404), …
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    zip_path = out / f".{episode_id}-labels.zip"
    try:
        client.stream_to(f"/v1/episodes/{episode_id}/labels", "labels", zip_path, on_bytes)
        return _safe_extract(zip_path, out)
    finally:
        zip_path.unlink(missing_ok=True)


def download_export(client: ServiceClient, episode_id: str, fmt: str, out: Path,
                    on_bytes: Bytes | None = None) -> list[str]:
    """Fetch an export of the published labels (``GET .../exports/{fmt}``) to ``out``: the file,
    or for ``lerobot`` the dataset folder (unzipped)."""
    out = Path(out)
    if fmt == "lerobot":
        out.mkdir(parents=True, exist_ok=True)
        zip_path = out / f".{episode_id}-{fmt}.zip"
        try:
            client.stream_to(f"/v1/episodes/{episode_id}/exports/{fmt}", f"export {fmt}", zip_path,
                             on_bytes)
            return _safe_extract(zip_path, out)
        finally:
            zip_path.unlink(missing_ok=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    client.stream_to(f"/v1/episodes/{episode_id}/exports/{fmt}", f"export {fmt}", out, on_bytes)
    return [out.name]
