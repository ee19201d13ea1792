"""``.npz`` files that are byte-for-byte reproducible (label files, DESIGN 4.4).

:func:`numpy.savez` stamps each member with the time of writing, so the same arrays written twice
differ; these members carry a fixed timestamp, in the order given, so identical labels from
``megovista process``, embedded serve and the fleet are identical files. :func:`numpy.load`
reads them as usual.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_npz(path: str | Path, compressed: bool = False, **arrays: np.ndarray) -> None:
    """Write ``arrays`` (name -> array, no pickles) to ``path`` as an ``.npz``.

    Args:
        path: the file to write.
        compressed: deflate the members (like :func:`numpy.savez_compressed`).
        **arrays: the arrays, stored as ``{name}.npy`` in the given order.
    """
    method = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method, allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
