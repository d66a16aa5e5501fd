"""Compiled (numba) kernels of the hot loops, one module per subject; no numba is imported here.

* :mod:`.layout`  the kernels' interface: named columns of the segment and rail tables, mode codes
  (plain NumPy, so a profile can build its table without loading numba);
* :mod:`.contour` the closest point on the design contour (one definition, inlined everywhere);
* :mod:`.coarse`  circle and parabola fits (LS and RANSAC), the coarse pass and its batch;
* :mod:`.fine`    the trimmed ICP solvers (point-to-point, point-to-line) and their batch;
* :mod:`.grid`    the deviation-grid kernel;
* :mod:`.linalg`  the 3x3 solver the fits share; :mod:`.jit` the compile options.

**One rule for kernel/reference pairs.** A public function ``f`` (``coarse_register``,
``fine_register``, ``deviation_grid``, ``BoreProfile.closest``) has two implementations with the
same signature and the same result type: ``f_compiled`` (calls a kernel of this package) and
``f_reference`` (NumPy, the one the tests compare the kernel with, to 0.1 um). ``f`` picks one with
:func:`by_engine` from its config's ``engine`` (``"numba"`` or ``"numpy"``). ``f_compiled`` gets its
kernels through :func:`load`, so a process that never registers never imports numba (0.15 s) nor
loads a cached kernel (measured: the first load in a process costs 0.2-0.4 s, numba's registries
and its BLAS check, which imports ``scipy.linalg``; each further kernel 10-70 ms).

Caching: kernels are compiled on first call and cached beside these sources (``cache=True``).
Numba invalidates a cached kernel when *its own* file changes, not when a module it calls into
does: after editing :mod:`.contour`, :mod:`.linalg` or :mod:`.layout`, delete ``__pycache__``.
"""
from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import ConfigError

__all__ = ["ENGINES", "PARALLEL_MIN_FRAMES", "load", "batch_kernel", "by_engine"]

ENGINES = ("numba", "numpy")
#: Below this many frames the batch kernels run on the calling thread (waking the pool costs more).
PARALLEL_MIN_FRAMES = 64


def load(subject: str) -> ModuleType:
    """The kernels of one subject (``"contour"``, ``"coarse"``, ``"fine"``, ``"grid"``), imported on
    first use: numba is a heavy dependency that the NumPy engine and most commands never need."""
    return importlib.import_module(f"{__name__}.{subject}")


def batch_kernel(subject: str, name: str, n_frames: int):
    """The parallel kernel ``name`` of ``subject``, or its serial twin ``name + "_serial"`` for fewer
    than :data:`PARALLEL_MIN_FRAMES` frames (both are compiled from one Python definition)."""
    return getattr(load(subject), name if n_frames >= PARALLEL_MIN_FRAMES else f"{name}_serial")


def by_engine(engine: str, compiled, reference, field: str = "engine"):
    """``compiled`` for ``engine="numba"``, ``reference`` for ``"numpy"`` (same signature, same result)."""
    if engine == "numba":
        return compiled
    if engine == "numpy":
        return reference
    raise ConfigError(f"expected one of {', '.join(ENGINES)}, got {engine!r}", field=field)
