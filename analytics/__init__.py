"""Pure numeric core of the bore health-monitoring service.

Arrays in, frozen dataclasses out: nothing here reads files, databases or orchestration context.
Modules: :mod:`profile` (design profile geometry), :mod:`registration` (coarse + trimmed ICP over a
run; settings and results in :mod:`registration_types`, the stages in :mod:`coarse` and
:mod:`fine`), :mod:`deviation` (deviation grid, region summaries), :mod:`straightness` (eq. 4 and
eq. 8), :mod:`attitude` (eq. 14-15 accuracy budget), :mod:`wear` (trends and forecasts),
:mod:`zgrid` (runs on a common z grid, change detection), :mod:`limits` (alert levels),
:mod:`repeatability` (ICC), :mod:`metrics` (pose errors against a known truth), :mod:`errors` (the
error hierarchy), :mod:`tolerances` (every numerical tolerance). The compiled kernels are in
:mod:`_kernels`, one module per subject, each with a NumPy reference in the public module.
"""
