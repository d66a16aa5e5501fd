"""Compile options of the kernels, and the serial/parallel twins built from one Python definition."""
from __future__ import annotations

import types

import numba as nb

__all__ = ["FASTMATH", "parallel_and_serial"]

#: fast-math flags that keep inf/NaN semantics (the ICP stopping rule compares with inf)
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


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
    opts = dict(cache=True, nogil=True, **options)
    return nb.njit(parallel=True, **opts)(py_func), nb.njit(**opts)(twin)
