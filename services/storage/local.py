"""The local-folder object store (embedded mode): one file per key under a root folder."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import BinaryIO

from services.storage.base import ObjectNotFound, ObjectStore, atomic_target
from services.storage.keys import check_key


class LocalStore(ObjectStore):
    """Objects as files: ``{root}/{key}``; writes land atomically (temporary file, rename).

    Args:
        root: the folder (created when missing).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.url = self.root.as_uri()

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def put_file(self, key: str, path: Path) -> None:
        dst = self._path(key)
        tmp = atomic_target(dst)
        shutil.copyfile(path, tmp)
        os.replace(tmp, dst)

    def put_stream(self, key: str, stream: BinaryIO) -> None:
        dst = self._path(key)
        tmp = atomic_target(dst)
        with open(tmp, "wb") as f:
            shutil.copyfileobj(stream, f, 1 << 20)
        os.replace(tmp, dst)

    def get_file(self, key: str, path: Path) -> None:
        src = self._path(key)
        if not src.is_file():
            raise ObjectNotFound(key)
        path = Path(path)
        tmp = atomic_target(path)
        shutil.copyfile(src, tmp)
        os.replace(tmp, path)

    def open(self, key: str) -> BinaryIO:
        try:
            return open(self._path(key), "rb")
        except FileNotFoundError:
            raise ObjectNotFound(key) from None

    def size(self, key: str) -> int | None:
        p = self._path(key)
        return p.stat().st_size if p.is_file() else None

    def list(self, prefix: str) -> list[str]:
        # Walk only the deepest folder the prefix names.
        base = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        top = self.root / base if base else self.root
        if not top.is_dir():
            return []
        out = []
        for dirpath, _dirs, files in os.walk(top):
            for name in files:
                if name.startswith(".") and ".part-" in name:
                    continue
                key = Path(dirpath, name).relative_to(self.root).as_posix()
                if key.startswith(prefix):
                    out.append(key)
        return sorted(out)

    def delete(self, key: str) -> None:
        try:
            self._path(key).unlink()
        except FileNotFoundError:
            pass

    def ping(self) -> None:
        if not self.root.is_dir():
            raise OSError(f"store folder {self.root} is missing")
