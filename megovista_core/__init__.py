"""MEgoVista core library: pure geometry, camera models, recordings, stages and metrics.

Nothing in this package imports a web framework, a task queue, a database or an object store.

Reproducible labels: numpy's AVX-512 ufunc loops (its SVML ``arctan2``, ``exp``, ``log``, ...)
round differently from the scalar loops that handle an array's unaligned head and tail, and
which elements take which path depends on the array's address — so the same input gives
results that differ in the last bit from one process to the next, and the hand fits and
optimisers (accept/reject steps) amplify that into different labels. Unless the user chose
otherwise, numpy is told here, before it is first imported, to leave its AVX-512 loops out; the
same recording then gives byte-identical labels from ``megovista process``, embedded serve and
every fleet worker. A process that imported numpy before ``megovista_core`` keeps numpy's
choice (and is warned when that choice includes AVX-512).
"""

import os
import sys
import warnings

__version__ = "0.1.0"

_AVX512 = "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"

if "numpy" not in sys.modules:
    os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", _AVX512)
else:  # pragma: no cover - depends on the host process
    from numpy.core._multiarray_umath import __cpu_features__ as _features

    if _features.get("AVX512F") and "AVX512F" not in os.environ.get("NPY_DISABLE_CPU_FEATURES", ""):
        warnings.warn("numpy was imported before megovista_core with its AVX-512 loops on: labels may "
                      "differ in the last bits from run to run (set NPY_DISABLE_CPU_FEATURES="
                      f"'{_AVX512}' before importing numpy)", RuntimeWarning, stacklevel=2)
