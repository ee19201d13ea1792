"""``megovista upload`` and ``megovista download``: the API client on the command line.

They join ``megovista`` through the ``megovista.commands`` entry-point group (the pure library
imports none of this). The server comes from ``--server`` or ``MEGOVISTA_SERVER``, the key from
``--key`` or ``MEGOVISTA_API_KEY``. Progress bars go to stderr (one redrawn line on a terminal,
a line per step elsewhere); results to stdout (``--json`` for a machine-readable summary).

Exit codes: 0 success (with ``--wait``: published); 2 a bad input (a missing file, a recording
or detections the server refused, naming topic, field and rule); 1 otherwise (QC failed, a
stage failed, not published yet, the server refused or did not answer).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from megovista_core.cli import input_arg, params_arg
from megovista_core.errors import InputError
from services.client import (DEFAULT_PART_BYTES, DONE_STATES, KEY_ENV, SERVER_ENV, ServiceClient,
                             UploadEvents, download_export, download_labels, upload_recording,
                             wait_for_episode)

_UNITS = {"": 1, "k": 1024, "m": 1024 ** 2, "g": 1024 ** 3}


def _bytes(text: str) -> int:
    """``16M``, ``512k``, ``1048576`` -> bytes."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmMgG]?)(?:i?[bB])?\s*", text)
    if not m or float(m.group(1)) <= 0:
        raise argparse.ArgumentTypeError(f"expected a size like 16M, 512k or 1048576, got {text!r}")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def _mib(n: float) -> str:
    return f"{n / 1024 ** 2:.1f} MiB"


class Bar:
    """One progress line: redrawn on a terminal, a line every ``step`` percent elsewhere."""

    def __init__(self, label: str, stream: TextIO | None = None, step: int = 10) -> None:
        self.label, self.out, self.step = label, stream or sys.stderr, step
        self.tty = self.out.isatty()
        self.last: tuple | None = None
        self.t0 = time.monotonic()

    def show(self, fraction: float, text: str = "", key: Any = None) -> None:
        pct = max(0.0, min(1.0, fraction)) * 100
        if self.tty:
            n = int(pct // 4)
            self.out.write(f"\r{self.label:>8} [{'#' * n}{'-' * (25 - n)}] {pct:5.1f}% {text[:60]:<60}")
            self.out.flush()
            return
        k = (int(pct) // self.step, key)
        if k != self.last:
            self.out.write(f"{self.label}: {pct:.0f}% {text}\n")
            self.out.flush()
            self.last = k

    def line(self, text: str) -> None:
        """A permanent line (ends the redrawn one on a terminal)."""
        if self.tty:
            self.out.write("\r" + " " * 110 + "\r")
        self.out.write(text + "\n")
        self.out.flush()

    def done(self) -> None:
        if self.tty:
            self.out.write("\n")
            self.out.flush()


class StageDisplay:
    """The episode's stages while waiting: one bar (overall progress and the running stages),
    and a line as each stage finishes."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.bar = Bar("stages", stream)
        self.seen: dict[str, str] = {}

    def __call__(self, ep: dict) -> None:
        for s in ep.get("stages") or []:
            if s["status"] in ("succeeded", "failed", "canceled") and self.seen.get(s["name"]) != s["status"]:
                took = f" {s['wall_time_s']:.1f} s" if s.get("wall_time_s") is not None else ""
                reused = " (reused)" if s.get("reused") else ""
                self.bar.line(f"  {s['name']:<10} {s['status']}{took}{reused}")
            self.seen[s["name"]] = s["status"]
        running = [s for s in ep.get("stages") or [] if s["status"] == "running"]
        text = ep["state"] + ("  " + ", ".join(f"{s['name']} {s['progress']:.0f}%" for s in running)
                              if running else "")
        self.bar.show((ep.get("progress") or 0.0) / 100.0, text,
                      key=(ep["state"], tuple(s["name"] for s in running)))


def _client(a: argparse.Namespace) -> ServiceClient:
    server = a.server or os.environ.get(SERVER_ENV)
    key = a.key or os.environ.get(KEY_ENV)
    if not server:
        raise InputError("no server: give --server URL or set MEGOVISTA_SERVER", field="--server")
    if not key:
        raise InputError("no API key: give --key KEY or set MEGOVISTA_API_KEY", field="--key")
    return ServiceClient(server, key, timeout_s=a.http_timeout)


def _verdict(ep: dict) -> tuple[str, int]:
    """A human summary of a finished episode and the exit code."""
    state = ep["state"]
    qc = ep.get("qc") or {}
    lines = [f"episode {ep['id']}: {state}"]
    if qc:
        lines.append(f"  QC verdict: {qc.get('verdict')}" + (
            f" (failing: {', '.join(qc.get('failing_gates') or [])})" if qc.get("failing_gates") else ""))
        for g in qc.get("gates") or []:
            mark = "pass" if g.get("passed") else "FAIL"
            lines.append(f"    {mark} {g.get('name')}: {g.get('value')} (threshold {g.get('threshold')})")
    err = ep.get("last_error")
    if err:
        lines.append(f"  error in {err.get('stage')}: {err.get('message')}")
    if state == "published":
        return "\n".join(lines), 0
    if state == "failed" and (err or {}).get("kind") == "input":
        return "\n".join(lines), 2
    return "\n".join(lines), 1


def cmd_upload(a: argparse.Namespace) -> int:
    inputs = dict(a.input or [])
    if a.detections:
        inputs["detections"] = a.detections
    path = Path(a.recording)
    if not path.is_file():
        raise InputError(f"{path} is not a file", topic=str(path), rule="RECORDING must be a file")
    hashing, sending = Bar("hash"), Bar("upload")
    t_send = [0.0]

    def on_send(done: int, total: int, part: int, parts: int) -> None:
        if not t_send[0]:
            t_send[0] = time.monotonic()
        rate = done / max(1e-3, time.monotonic() - t_send[0])
        sending.show(done / total, f"{_mib(done)} / {_mib(total)}, part {part}/{parts}, "
                                   f"{_mib(rate)}/s", key=part)

    events = UploadEvents(hashing=lambda d, t: hashing.show(d / t, f"{_mib(d)} / {_mib(t)}"),
                          sending=on_send, note=sending.line)
    with _client(a) as client:
        res = upload_recording(client, path, name=a.name, params=a.params, inputs=inputs,
                               part_size=a.part_size, key=a.idempotency_key,
                               max_rate=a.max_rate, events=events)
        sending.done()
        ep = res.episode
        eid = res.episode_id
        if not a.json:
            how = ("committed before" if not res.committed else ("resumed: " if res.resumed else "")
                   + f"{len(res.parts_sent)} part(s) sent, {len(res.parts_skipped)} already there")
            print(f"episode {eid}: {ep.get('state')} ({how})")
            if res.deduplicated:
                print(f"  the same work was done before: duplicate of {res.duplicate_of}")
        code = 0
        if a.wait and ep.get("state") not in DONE_STATES:
            ep = wait_for_episode(client, eid, interval_s=a.poll, timeout_s=a.timeout,
                                  on_update=StageDisplay())
        if ep.get("state") in DONE_STATES:  # also an upload committed (and finished) before
            text, code = _verdict(ep)
            if not a.json:
                print(text)
        labels = f"{client.server}/v1/episodes/{eid}/labels"
        out_files: list[str] = []
        if ep.get("state") == "published":
            if a.out:
                out_files = download_labels(client, eid, Path(a.out))
            if not a.json:
                print(f"labels: {labels}" + (f"\n  downloaded to {a.out} ({len(out_files)} files)"
                                             if a.out else f"\n  megovista download {eid} OUT --server {client.server}"))
        elif not a.json and ep.get("state") not in DONE_STATES:
            print(f"follow it: GET {client.server}/v1/episodes/{eid}; labels once published: {labels}")
    if a.json:
        print(json.dumps({**res.to_dict(), "state": ep.get("state"), "qc": ep.get("qc"),
                          "last_error": ep.get("last_error"), "labels_url": labels,
                          "downloaded": out_files}, indent=2))
    return code


def cmd_download(a: argparse.Namespace) -> int:
    bar = Bar("download")
    got = [0]

    def on(n: int) -> None:
        got[0] += n
        bar.show(0.0, _mib(got[0]))  # the total is not known ahead (a zip built on the fly)

    with _client(a) as client:
        if a.format:
            files = download_export(client, a.episode, a.format, Path(a.out), on)
        else:
            files = download_labels(client, a.episode, Path(a.out), on)
    bar.done()
    if a.json:
        print(json.dumps({"episode": a.episode, "out": a.out, "format": a.format or "labels",
                          "files": files, "bytes": got[0]}, indent=2))
    else:
        print(f"{a.format or 'labels'} of {a.episode} -> {a.out} ({len(files)} files, {_mib(got[0])})")
    return 0


def add_client_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``upload`` and ``download`` to the ``megovista`` parser."""

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--server", help=f"the API's base URL (default: ${SERVER_ENV})")
        p.add_argument("--key", help=f"API key (default: ${KEY_ENV})")
        p.add_argument("--http-timeout", type=float, default=120.0, help="seconds per request")
        p.add_argument("--json", action="store_true", help="print a JSON summary")

    u = sub.add_parser("upload", help="upload a recording (resumable), optionally wait for its labels")
    u.add_argument("recording")
    common(u)
    u.add_argument("--detections", help="external detections (DESIGN 4.2 JSON Lines)")
    u.add_argument("--input", action="append", type=input_arg, metavar="NAME=PATH",
                   help="another user input a stage of the server's plan reads")
    u.add_argument("--params", type=params_arg, default=None,
                   help='stage parameters, nested JSON or @FILE: \'{"qc": {"gates": {"max_scale_error": 0.03}}}\'')
    u.add_argument("--name", help="the episode's name (default: the file's stem)")
    u.add_argument("--part-size", type=_bytes, default=DEFAULT_PART_BYTES,
                   help="bytes per part of a new upload (default 16M; a resumed upload keeps its own)")
    u.add_argument("--max-rate", type=_bytes, default=None, help="upload at most this many bytes/s (e.g. 2M)")
    u.add_argument("--idempotency-key",
                   help="the upload's key (default: from the file's sha256, params and inputs)")
    u.add_argument("--wait", action="store_true", help="wait for the stages; print the verdict")
    u.add_argument("--poll", type=float, default=1.0, help="seconds between status polls (--wait)")
    u.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    u.add_argument("--out", help="once published, download the labels into this folder")
    u.set_defaults(func=cmd_upload)

    d = sub.add_parser("download", help="download an episode's published labels")
    d.add_argument("episode")
    d.add_argument("out", help="the folder for the labels (a file or folder for --format)")
    common(d)
    d.add_argument("--format", choices=["lerobot", "egodex-hdf5", "foxglove-mcap", "rerun"],
                   help="an export of the labels built by the server instead of the label folder")
    d.set_defaults(func=cmd_download)
