"""What the API may say about an error: no tracebacks, no local file paths, no secrets.

Tracebacks and full exception texts stay on the server (its log, and an ``events`` row for a
crashed stage); what reaches a client goes through :func:`public_error` (known keys only) and
:func:`redact` (local paths of this machine — the scratch and temporary folders, the install
and the checkout, the home folder — replaced by ``<path>``; presigned-URL query strings cut).
MCAP topic names such as ``/cam/mid`` are not local paths and are kept.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

_PUBLIC_KEYS = ("stage", "kind", "message", "topic", "field", "rule")
_REPO = Path(__file__).resolve().parent.parent


def _roots(extra: tuple[str, ...] = ()) -> list[str]:
    roots = {str(_REPO), sys.prefix, sys.base_prefix, sys.exec_prefix, tempfile.gettempdir(),
             os.path.realpath(tempfile.gettempdir()), str(Path.home()), "/tmp", "/var/tmp", "/usr/lib",
             "/usr/local/lib", "/opt", "/home", "/root", "/srv", "/app", "/work", "/data", "/mnt", *extra}
    return sorted((r.rstrip("/") for r in roots if r and r not in ("/",)), key=len, reverse=True)


_ROOTS = _roots()
_PATH_RE = re.compile("(?:" + "|".join(re.escape(r) for r in _ROOTS) + r")(?=[/\s'\",:;)\]]|$)(?:/[^\s'\",:;)\]]*)?")
_TRACE_RE = re.compile(r"Traceback \(most recent call last\):.*", re.S)
_FILE_LINE_RE = re.compile(r'File "[^"]*", line \d+')
_SIGNED_RE = re.compile(r"(https?://[^\s'\"?]+)\?[^\s'\"]*(?:X-Amz-|Signature=|AWSAccessKeyId=)[^\s'\"]*")
_KEY_RE = re.compile(r"mgv_[0-9a-f]{6,}_[A-Za-z0-9_\-]{8,}")


def redact(text: str) -> str:
    """``text`` without tracebacks, local paths, presigned URLs' signatures or API keys."""
    if not text:
        return text
    text = _TRACE_RE.sub("(traceback in the server log)", text)
    text = _FILE_LINE_RE.sub("<frame>", text)
    text = _SIGNED_RE.sub(r"\1?<signature>", text)
    text = _KEY_RE.sub("mgv_<key>", text)
    return _PATH_RE.sub("<path>", text)


def public_error(err: dict[str, Any] | None) -> dict[str, Any] | None:
    """An error dict as the API shows it: known keys only, strings redacted."""
    if not err:
        return err
    out = {}
    for k in _PUBLIC_KEYS:
        if k in err and err[k] is not None:
            v = err[k]
            out[k] = redact(v) if isinstance(v, str) else v
    return out
