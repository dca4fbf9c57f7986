"""One BLAS thread for the filter's own linear algebra.

The filter's matrices are small (``P`` is 100–600 square; its products with ``Hᵀ`` are a few
million multiply-adds), so a second OpenBLAS thread saves little wall time, and it costs CPU time:
OpenBLAS wakes its worker for every product above ~0.26 M multiply-adds and the worker spins
between them, which counts in the process's CPU time and takes a core from the vision steps on a
2-core machine (measured on the ``gcs bench slam`` replay at 31 features in view: 7–10 ms of CPU
per frame with one thread, 24–47 ms with numpy's default of one per core, on a loaded machine).
numpy and scipy bring one OpenBLAS each; both are limited, only while the filter runs, and put
back afterwards so that the rest of the process keeps its setting.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS, so that the controller sees it)
from threadpoolctl import ThreadpoolController

_blas: list | None = None  # the BLAS libraries' controllers, found once (a scan of the loaded libraries, ~2 ms)


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block (or, as a decorator, the function) with one thread in every loaded BLAS.

    A library already at one thread (``OPENBLAS_NUM_THREADS=1``) is left alone, which makes the
    limit free in a worker process started that way.
    """
    global _blas
    if _blas is None:
        _blas = ThreadpoolController().select(user_api="blas").lib_controllers
    previous = [(lib, n) for lib in _blas if (n := lib.get_num_threads()) != 1]
    for lib, _ in previous:
        lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in previous:
            lib.set_num_threads(n)
