"""One BLAS/OpenMP thread for the per-frame solve, whatever the environment says.

The per-frame matrices are tiny (tens of rows): OpenBLAS's thread pool turns a 1 us
Cholesky into 10-900 us on a busy machine (its threads spin up and wait for cores). The
limit holds only inside ``single_thread()``; the process's own setting is restored after.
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
        _controller = ThreadpoolController()
    return _controller


@contextmanager
def single_thread() -> Iterator[None]:
    """BLAS and OpenMP pools limited to one thread within; nested uses cost nothing."""
    depth = getattr(_depth, "n", 0)
    if depth:
        _depth.n = depth + 1
        try:
            yield
        finally:
            _depth.n = depth
        return
    _depth.n = 1
    try:
        with controller().limit(limits=1):
            yield
    finally:
        _depth.n = 0
