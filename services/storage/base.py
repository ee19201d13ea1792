"""The object-store interface shared by the S3 and local-folder backends."""

from __future__ import annotations

import abc
import os
from pathlib import Path
from typing import BinaryIO, Iterable

from megovista_core.errors import MegovistaError
from megovista_core.stage import MANIFEST


class ObjectNotFound(MegovistaError, KeyError):
    """No object under that key."""


class ObjectStore(abc.ABC):
    """Flat key -> bytes storage with prefix listing.

    Backends raise :class:`ObjectNotFound` for a missing key and
    :class:`~megovista_core.errors.TransientError` for trouble worth retrying.
    """

    url: str

    @abc.abstractmethod
    def put_file(self, key: str, path: Path) -> None:
        """Store the file at ``path`` under ``key`` (replacing any object there)."""

    @abc.abstractmethod
    def put_stream(self, key: str, stream: BinaryIO) -> None:
        """Store everything ``stream`` yields under ``key``."""

    @abc.abstractmethod
    def get_file(self, key: str, path: Path) -> None:
        """Write the object to ``path`` (atomically: a partial file never appears)."""

    @abc.abstractmethod
    def open(self, key: str) -> BinaryIO:
        """A binary stream of the object (close it)."""

    @abc.abstractmethod
    def size(self, key: str) -> int | None:
        """The object's size in bytes, ``None`` when there is none."""

    @abc.abstractmethod
    def list(self, prefix: str) -> list[str]:
        """Every key that starts with ``prefix``, sorted."""

    @abc.abstractmethod
    def delete(self, key: str) -> None:
        """Remove one object (no error when missing)."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Raise when the store does not answer."""

    # Conveniences built on the primitives.
    def exists(self, key: str) -> bool:
        return self.size(key) is not None

    def put_bytes(self, key: str, data: bytes) -> None:
        import io

        self.put_stream(key, io.BytesIO(data))

    def get_bytes(self, key: str) -> bytes:
        with self.open(key) as f:
            return f.read()

    def delete_prefix(self, prefix: str) -> int:
        """Remove every object under ``prefix``; returns how many."""
        keys = self.list(prefix)
        for k in keys:
            self.delete(k)
        return len(keys)

    def upload_folder(self, folder: Path, prefix: str, last: Iterable[str] = (MANIFEST,)) -> list[str]:
        """Store every file of ``folder`` under ``prefix``, the names in ``last`` after the rest.

        Returns:
            The keys written, in order.
        """
        folder = Path(folder)
        last = set(last)
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        rel = [p.relative_to(folder).as_posix() for p in files]
        order = [r for r in rel if r not in last] + [r for r in rel if r in last]
        keys = []
        for r in order:
            self.put_file(prefix + r, folder / r)
            keys.append(prefix + r)
        return keys

    def replace_folder(self, folder: Path, prefix: str) -> list[str]:
        """Make ``prefix`` hold exactly the files of ``folder``: overwrite, then drop the stale keys.

        A key that is in both the old and the new folder is never absent, so a reader listing
        the prefix while another writer replaces it with the same files never meets a gap.
        """
        old = set(self.list(prefix))
        written = self.upload_folder(folder, prefix)
        for k in sorted(old - set(written)):
            self.delete(k)
        return written

    def download_folder(self, prefix: str, folder: Path) -> list[Path]:
        """Write every object under ``prefix`` into ``folder`` (relative paths kept)."""
        folder = Path(folder)
        out = []
        for key in self.list(prefix):
            dst = folder / key[len(prefix):]
            dst.parent.mkdir(parents=True, exist_ok=True)
            self.get_file(key, dst)
            out.append(dst)
        return out


def atomic_target(path: Path) -> Path:
    """A temporary sibling of ``path`` to write before renaming into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.part-{os.getpid()}-{id(path):x}")
