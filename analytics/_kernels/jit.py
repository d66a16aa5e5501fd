"""Compile options of the kernels, and the serial/parallel twins built from one Python definition.

**No fast-math, no parallel reduction.** A measuring instrument must give the same bits whichever
process compiled its kernels, with however many threads. So:

* no kernel is compiled with ``fastmath`` (it was, for the ICP and refinement solvers: with
  ``reassoc``/``contract`` LLVM may reassociate sums and fuse multiply-adds differently in each
  compilation context, and a kernel compiled in the process ran 1-ulp-different code from the same
  kernel loaded from numba's on-disk cache; a 1-ulp pose can move a point across a trimming threshold
  or a bin edge, and so a stored cell);
* every ``prange`` loop is over frames and writes only that frame's outputs (no ``+=`` across
  iterations, which numba would turn into a per-thread partial sum whose order depends on the thread
  count); a total over frames is taken afterwards, in frame order, on one thread.

``tests/test_same_answer.py`` checks both (the source has neither, and a run ingested under two hash
seeds and one or two numba threads gives identical datasets)."""
from __future__ import annotations

import types

import numba as nb

__all__ = ["parallel_and_serial"]


def parallel_and_serial(py_func, **options):
    """Compile ``py_func`` (whose frame loop is ``nb.prange``) twice: with ``parallel=True``, and on
    the calling thread (``prange`` is then ``range``). Returns (parallel, serial).

    The serial twin is compiled from a copy of the function named ``<name>_serial``: numba's cache
    files are named after the function and its index does not record ``parallel``, so two
    dispatchers of one function object would overwrite each other's cached code."""
    twin = types.FunctionType(py_func.__code__, py_func.__globals__, f"{py_func.__name__}_serial",
                              py_func.__defaults__, py_func.__closure__)
    twin.__qualname__ = f"{py_func.__qualname__}_serial"
    twin.__doc__ = f"``{py_func.__name__}`` on the calling thread (for a few frames: no thread-pool wake-up)."
    if "fastmath" in options:
        raise ValueError("kernels are compiled without fast-math (module docstring)")
    opts = dict(cache=True, nogil=True, **options)
    return nb.njit(parallel=True, **opts)(py_func), nb.njit(**opts)(twin)
