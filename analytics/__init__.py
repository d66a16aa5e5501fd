"""Pure numeric core of the bore health-monitoring service.

Arrays in, frozen dataclasses out: nothing here reads files, databases or orchestration context.
Modules: :mod:`profile` (design profile geometry), :mod:`registration` (coarse + trimmed ICP),
:mod:`deviation` (deviation grid, region summaries), :mod:`straightness` (eq. 4 and eq. 8),
:mod:`attitude` (eq. 14-15 accuracy budget), :mod:`errors` (the error hierarchy).
"""
