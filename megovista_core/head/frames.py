"""Grayscale frames of a recording, decoded on demand (luma only) with a small cache."""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
from numpy.typing import NDArray

from megovista_core.recording.reader import Recording


class GrayFrames:
    """``frames[i] -> {camera: (H, W) uint8}``; cameras are decoded in parallel threads.

    Args:
        recording: an open recording.
        cameras: which cameras to decode.
        cache_size: frames kept (memory stays bounded whatever the episode length).
        threads: decoding threads.
    """

    def __init__(self, recording: Recording, cameras: list[str], cache_size: int = 48, threads: int = 2) -> None:
        self.rec = recording
        self.cameras = cameras
        self.cache: OrderedDict[int, dict[str, NDArray]] = OrderedDict()
        self.cache_size = cache_size
        self.pool = ThreadPoolExecutor(max(1, threads))
        self.decoded = 0
        self._lock = threading.Lock()

    def __call__(self, index: int, cameras: list[str] | None = None) -> dict[str, NDArray]:
        cams = cameras or self.cameras
        with self._lock:
            hit = self.cache.get(index)
            if hit is not None and all(c in hit for c in cams):
                self.cache.move_to_end(index)
                return hit
        with self._lock:  # the recording's file handle is not thread-safe
            frame = self.rec.frame(index, cams)
            bufs = [np.frombuffer(frame.encoded(c), np.uint8) for c in cams]
        imgs = list(self.pool.map(lambda b: cv2.imdecode(b, cv2.IMREAD_GRAYSCALE), bufs))
        self.decoded += len(imgs)
        out = dict(hit or {})
        out.update(zip(cams, imgs))
        with self._lock:
            self.cache[index] = out
            self.cache.move_to_end(index)
            while len(self.cache) > self.cache_size:
                self.cache.popitem(last=False)
        return out

    def close(self) -> None:
        self.pool.shutdown()
