"""One object-store interface, two backends: S3 (any S3-compatible server) and a local folder.

Keys are ``/``-separated relative paths (:mod:`services.storage.keys` builds them, DESIGN 3).
:func:`open_store` picks the backend from the settings' ``store_url``.
"""

from __future__ import annotations

from services.storage.base import ObjectNotFound, ObjectStore
from services.storage.local import LocalStore

__all__ = ["ObjectNotFound", "ObjectStore", "LocalStore", "open_store"]


def open_store(url: str, *, endpoint_url: str | None = None, region: str = "us-east-1",
               access_key: str | None = None, secret_key: str | None = None,
               create_bucket: bool = False) -> ObjectStore:
    """The store named by ``url``.

    Args:
        url: ``file:///folder`` (or a plain path) for the local-folder store, ``s3://bucket[/prefix]``.
        endpoint_url, region, access_key, secret_key: S3 connection (ignored for folders).
        create_bucket: create the S3 bucket when missing (development and tests).
    """
    if url.startswith("s3://"):
        from services.storage.s3 import S3Store

        rest = url[len("s3://"):]
        bucket, _, prefix = rest.partition("/")
        store = S3Store(bucket, prefix=prefix, endpoint_url=endpoint_url, region=region,
                        access_key=access_key, secret_key=secret_key)
        if create_bucket:
            store.ensure_bucket()
        return store
    from urllib.parse import unquote, urlparse

    if url.startswith("file://"):
        return LocalStore(unquote(urlparse(url).path))
    return LocalStore(url)
