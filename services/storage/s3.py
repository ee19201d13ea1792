"""The S3 object store (boto3): AWS, MinIO, SeaweedFS or any S3-compatible server."""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError, ConnectionError as BotoConnectionError

from megovista_core.errors import TransientError
from services.storage.base import ObjectNotFound, ObjectStore, atomic_target
from services.storage.keys import check_key

_NOT_FOUND = {"404", "NoSuchKey", "NotFound", "NoSuchBucket"}
_TRANSFER = TransferConfig(multipart_threshold=64 * 1024 * 1024, multipart_chunksize=64 * 1024 * 1024)


class S3Store(ObjectStore):
    """Objects in one bucket, under an optional key prefix.

    Args:
        bucket: bucket name.
        prefix: prepended to every key (a deployment's folder inside a shared bucket).
        endpoint_url: the server (``None``: AWS).
        region, access_key, secret_key: connection; keys ``None`` use boto3's default chain.
    """

    def __init__(self, bucket: str, *, prefix: str = "", endpoint_url: str | None = None,
                 region: str = "us-east-1", access_key: str | None = None,
                 secret_key: str | None = None) -> None:
        self.bucket = bucket
        self.prefix = (prefix.strip("/") + "/") if prefix.strip("/") else ""
        self.url = f"s3://{bucket}/{self.prefix}"
        self.client = boto3.session.Session().client(
            "s3", endpoint_url=endpoint_url, region_name=region, aws_access_key_id=access_key,
            aws_secret_access_key=secret_key,
            config=Config(retries={"max_attempts": 5, "mode": "standard"}, connect_timeout=5,
                          read_timeout=60, s3={"addressing_style": "path"}))

    def _k(self, key: str) -> str:
        return self.prefix + check_key(key)

    def _call(self, fn, *args, key: str = "", **kwargs):
        try:
            return fn(*args, **kwargs)
        except ClientError as e:
            code = str(e.response.get("Error", {}).get("Code", ""))
            if code in _NOT_FOUND:
                raise ObjectNotFound(key) from None
            status = int(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
            if status >= 500 or code in ("SlowDown", "RequestTimeout", "InternalError"):
                raise TransientError(f"object store: {code} on {key!r}") from e
            raise
        except (BotoConnectionError, BotoCoreError) as e:
            raise TransientError(f"object store unreachable: {e}") from e

    def ensure_bucket(self) -> None:
        """Create the bucket when it does not exist."""
        try:
            self._call(self.client.head_bucket, Bucket=self.bucket, key=self.bucket)
        except ObjectNotFound:
            self._call(self.client.create_bucket, Bucket=self.bucket, key=self.bucket)

    def put_file(self, key: str, path: Path) -> None:
        self._call(self.client.upload_file, str(path), self.bucket, self._k(key), Config=_TRANSFER,
                   key=key)

    def put_stream(self, key: str, stream: BinaryIO) -> None:
        self._call(self.client.upload_fileobj, stream, self.bucket, self._k(key), Config=_TRANSFER,
                   key=key)

    def get_file(self, key: str, path: Path) -> None:
        path = Path(path)
        tmp = atomic_target(path)
        try:
            self._call(self.client.download_file, self.bucket, self._k(key), str(tmp),
                       Config=_TRANSFER, key=key)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()

    def open(self, key: str) -> BinaryIO:
        r = self._call(self.client.get_object, Bucket=self.bucket, Key=self._k(key), key=key)
        return r["Body"]

    def size(self, key: str) -> int | None:
        try:
            r = self._call(self.client.head_object, Bucket=self.bucket, Key=self._k(key), key=key)
        except ObjectNotFound:
            return None
        return int(r["ContentLength"])

    def list(self, prefix: str) -> list[str]:
        out: list[str] = []
        token = None
        while True:
            kw = {"Bucket": self.bucket, "Prefix": self.prefix + prefix}
            if token:
                kw["ContinuationToken"] = token
            r = self._call(self.client.list_objects_v2, key=prefix, **kw)
            out.extend(o["Key"][len(self.prefix):] for o in r.get("Contents", []))
            if not r.get("IsTruncated"):
                break
            token = r.get("NextContinuationToken")
        return sorted(out)

    def delete(self, key: str) -> None:
        try:
            self._call(self.client.delete_object, Bucket=self.bucket, Key=self._k(key), key=key)
        except ObjectNotFound:
            pass

    def delete_prefix(self, prefix: str) -> int:
        keys = self.list(prefix)
        for i in range(0, len(keys), 1000):
            batch = [{"Key": self.prefix + k} for k in keys[i:i + 1000]]
            self._call(self.client.delete_objects, Bucket=self.bucket,
                       Delete={"Objects": batch, "Quiet": True}, key=prefix)
        return len(keys)

    def ping(self) -> None:
        self._call(self.client.head_bucket, Bucket=self.bucket, key=self.bucket)
