"""One BLAS/OpenMP thread for the per-frame solve, whatever the environment says.

The per-frame matrices are tiny (tens of rows): OpenBLAS's thread pool turns a 1 us
Cholesky into 10-900 us on a busy machine (its threads spin up and wait for cores). The
limit holds only inside ``single_thread()``; the process's own setting is restored after.
The libraries' own get/set calls are used directly (threadpoolctl's controllers, found
once): about a microsecond a frame, where threadpoolctl's ``limit()`` context costs tens.
"""

from __future__ import annotations

import threading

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


class _SingleThread:
    """The context manager of ``single_thread`` (a class: a generator's frames cost more per use)."""

    __slots__ = ("saved",)

    def __enter__(self) -> None:
        depth = getattr(_depth, "n", 0)
        _depth.n = depth + 1
        if depth:
            self.saved = None
            return
        saved = []
        for lib, get, put in _calls():
            n = get()
            if n != 1:
                put(lib, 1)
                saved.append((lib, put, n))
        self.saved = saved

    def __exit__(self, *exc: object) -> None:
        _depth.n -= 1
        if self.saved:
            for lib, put, n in self.saved:
                put(lib, n)


_call_cache: list | None = None

_RAW = {"openblas": ("openblas_get_num_threads", "openblas_set_num_threads"),
        "blis": ("bli_thread_get_num_threads", "bli_thread_set_num_threads")}


def _calls() -> list:
    """(library controller, thread-count getter, setter) per library: the library's own calls
    where threadpoolctl exposes them (microseconds less per frame than its wrappers), else the
    wrappers. A raw setter is used only while this thread controls the library's shared pool
    (threadpoolctl's rule for OpenBLAS and BLIS: one Python thread sets it at a time)."""
    global _call_cache
    if _call_cache is None:
        found = []
        for lib in controller().lib_controllers:
            names = _RAW.get(getattr(lib, "internal_api", ""))
            get_symbol = getattr(lib, "_get_symbol", None)
            raw_get = raw_set = None
            if names is not None and get_symbol is not None and getattr(lib, "threading_layer", "") != "openmp":
                raw_get, raw_set = get_symbol(names[0]), get_symbol(names[1])
            if raw_get is None or raw_set is None or getattr(lib, "_SHARED_STATE", None) is None:
                found.append((lib, lib.get_num_threads, _wrapped_set))
            else:
                found.append((lib, raw_get, _raw_setter(raw_set)))
        _call_cache = found
    return _call_cache


def _wrapped_set(lib: object, n: int) -> None:
    lib.set_num_threads(n)  # type: ignore[attr-defined]


def _raw_setter(raw: object):  # noqa: ANN202
    def put(lib: object, n: int) -> None:
        if lib._SHARED_STATE.controlling_thread is threading.current_thread():  # type: ignore[attr-defined]
            raw(n)  # type: ignore[operator]
        else:
            lib.set_num_threads(n)  # type: ignore[attr-defined]  (takes control, or leaves it to its owner)

    return put


def single_thread() -> _SingleThread:
    """BLAS and OpenMP pools limited to one thread within; nested uses cost nothing."""
    return _SingleThread()
