"""A simulated inspection campaign: one launcher's runs at several shot counts, written to disk.

The one simulate loop (``bore simulate``, ``bore demo``, ``bore bench ingest`` and the tests call it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Literal

import numpy as np

from analytics.errors import ConfigError
from analytics.profile import BoreProfile

from .runformat import default_profile_path, load_profile, run_id_for
from .simulator import LauncherModel, ScanConfig, default_foreign_body, save_run, simulate_run

ForeignBodyAt = Literal["none", "last", "all"]


def simulate_campaign(out: str | Path, launcher_id: str = "L01", shots: Iterable[int] = (0, 300, 600),
                      repeats: int = 1, scan: ScanConfig = ScanConfig(), profile: BoreProfile | None = None,
                      seed: int = 0, foreign_body: ForeignBodyAt = "none",
                      progress: Callable[[Path, int, int], None] | None = None, **launcher_overrides) -> list[Path]:
    """Simulate ``repeats`` inspections of launcher ``launcher_id`` at each shot count and write them
    as ``bore-run/1`` folders ``OUT/<run_id>`` (with their truth under ``truth/``), replacing runs of
    the same name. The bore's features come from ``seed`` and the launcher id; each run's noise from
    ``np.random.default_rng([seed, shot_count, repeat])``. ``foreign_body``: a 5 mm body on the left
    insulator in no run, the last shot count's runs, or every run. ``progress(path, i, n)`` after each
    run. Returns the run folders in order."""
    shot_list = [int(s) for s in shots]
    if not shot_list or min(shot_list) < 0:
        raise ConfigError(f"expected non-negative shot counts, got {shot_list}", field="shots")
    if not 1 <= repeats <= 26:
        raise ConfigError(f"expected 1..26 inspections per shot count (run ids -a..-z), got {repeats}",
                          field="repeats")
    if foreign_body not in ("none", "last", "all"):
        raise ConfigError(f"expected none, last or all, got {foreign_body!r}", field="foreign_body")
    prof = profile if profile is not None else load_profile(default_profile_path())
    model = LauncherModel.build(launcher_id, prof, seed=seed, **launcher_overrides)
    fb = default_foreign_body(model, scan)
    out = Path(out)
    paths: list[Path] = []
    n = len(shot_list) * repeats
    for sh in shot_list:
        with_fb = foreign_body == "all" or (foreign_body == "last" and sh == shot_list[-1])
        for r in range(repeats):
            sim = simulate_run(model, sh, np.random.default_rng([seed, sh, r]), scan, repeat=r,
                               foreign_body=fb if with_fb else None)
            paths.append(save_run(sim, out / run_id_for(launcher_id, sh, r)))
            if progress is not None:
                progress(paths[-1], len(paths), n)
    return paths

