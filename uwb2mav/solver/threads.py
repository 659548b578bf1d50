"""One BLAS/OpenMP thread for the per-frame solve, whatever the environment says.

The per-frame matrices are tiny (tens of rows): OpenBLAS's thread pool turns a 1 us
Cholesky into 10-900 us on a busy machine (its threads spin up and wait for cores). The
limit holds only inside ``single_thread()``; the process's own setting is restored after.
The libraries' own get/set calls are used directly (threadpoolctl's controllers, found
once): about a microsecond a frame, where threadpoolctl's ``limit()`` context costs tens.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from threadpoolctl import ThreadpoolController

_controller: ThreadpoolController | None = None
_depth = threading.local()


def controller() -> ThreadpoolController:
    """The process's thread-pool controller, made once (finding the libraries takes ms)."""
    global _controller
    if _controller is None:
        import numpy  # noqa: F401  (load the BLAS libraries before looking for them)
        import scipy.linalg  # noqa: F401

        _controller = ThreadpoolController()
    return _controller


@contextmanager
def single_thread() -> Iterator[None]:
    """BLAS and OpenMP pools limited to one thread within; nested uses cost nothing."""
    if getattr(_depth, "n", 0):
        _depth.n += 1
        try:
            yield
        finally:
            _depth.n -= 1
        return
    libs = controller().lib_controllers
    saved = []
    for lib in libs:
        n = lib.get_num_threads()
        if n != 1:
            lib.set_num_threads(1)
            saved.append((lib, n))
    _depth.n = 1
    try:
        yield
    finally:
        _depth.n = 0
        for lib, n in saved:
            lib.set_num_threads(n)
