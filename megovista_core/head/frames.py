"""Grayscale frames of a recording, decoded on demand (luma only), with bounded caches.

Encoded images are read in batches with one streaming pass over the MCAP chunks around the
requested frame (random access per frame would decompress the same chunk again and again);
decoding is lazy and parallel across cameras. Memory stays bounded whatever the length.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

import cv2
from numpy.typing import NDArray

from megovista_core.recording.reader import Recording, decode_image


class GrayFrames:
    """``frames(i) -> {camera: (H, W) uint8}``; safe to call from several threads.

    Args:
        recording: an open recording.
        cameras: which cameras to decode.
        cache_size: decoded frames kept.
        batch: frames read per streaming pass (also the size of the encoded cache / 2).
        threads: decoding threads.
    """

    def __init__(self, recording: Recording, cameras: list[str], cache_size: int = 48, batch: int = 48,
                 threads: int = 2) -> None:
        self.rec = recording
        self.cameras = cameras
        self.cache: OrderedDict[int, dict[str, NDArray]] = OrderedDict()
        self.encoded: OrderedDict[int, dict[str, bytes]] = OrderedDict()
        self.cache_size = cache_size
        self.batch = batch
        self.pool = ThreadPoolExecutor(max(1, threads))
        self.decoded = 0
        self._lock = threading.Lock()

    def _encoded(self, index: int) -> dict[str, bytes]:
        with self._lock:  # the recording's file handle is not thread-safe
            if index not in self.encoded:
                lo = max(0, index - self.batch // 4)
                hi = min(self.rec.num_frames, lo + self.batch)
                for f in self.rec.iter_frames(lo, hi, self.cameras):
                    self.encoded[f.sequence] = {c: f.encoded(c) for c in self.cameras}
                    self.encoded.move_to_end(f.sequence)
                while len(self.encoded) > 2 * self.batch:
                    self.encoded.popitem(last=False)
            self.encoded.move_to_end(index)
            return self.encoded[index]

    def __call__(self, index: int, cameras: list[str] | None = None) -> dict[str, NDArray]:
        cams = cameras or self.cameras
        with self._lock:
            hit = self.cache.get(index)
            if hit is not None and all(c in hit for c in cams):
                self.cache.move_to_end(index)
                return hit
        enc = self._encoded(index)
        need = [c for c in cams if hit is None or c not in hit]
        imgs = list(self.pool.map(lambda c: decode_image(enc[c], cv2.IMREAD_GRAYSCALE), need))
        out = dict(hit or {})
        out.update(zip(need, imgs))
        with self._lock:
            self.decoded += len(imgs)
            self.cache[index] = out
            self.cache.move_to_end(index)
            while len(self.cache) > self.cache_size:
                self.cache.popitem(last=False)
        return out

    def close(self) -> None:
        self.pool.shutdown()
