"""Registration of a whole run: coarse + fine per frame (:func:`analytics.registration.register_frames`),
then, for ``refine = "grid"``, the whole-run refinement on the deviation grid (:mod:`analytics.gridrefine`).

The grid refinement needs the run (wear changes slowly along it), so it is not part of live
registration (:func:`analytics.registration.register_stream`, coarse + fine only)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .deviation import DeviationConfig, deviation_grid
from .frames import PaddedFrames, RaggedFrames
from .gridrefine import GridRefinement, grid_refine
from .profile import BoreProfile
from .registration import register_frames
from .registration_types import RegistrationConfig, RegistrationResult

__all__ = ["register_bore", "apply_correction", "correct_grid"]


def correct_grid(grid, corr: GridRefinement):
    """The deviation grid at the fine poses moved to the refined poses: each cell's deviation plus the
    normal component of the rigid correction at the bin's design point (eq. G1's pose columns),
    ``d' = d + r dθ + nx dtx + ny dty``. Exact to first order in the correction (a few um and tens of
    urad: the points' tangential slide and the change of the normal across a bin are below 0.1 um),
    so the grid is computed once per run."""
    from dataclasses import replace as _replace

    p, n = grid.bins.point_mm[grid.bin], grid.bins.normal[grid.bin]
    f = grid.frame_pos
    th_mrad = 1e3 * np.nan_to_num(corr.d_roll_rad)[f]
    dx_um, dy_um = 1e3 * np.nan_to_num(corr.d_tx_mm)[f], 1e3 * np.nan_to_num(corr.d_ty_mm)[f]
    shift = (p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]) * th_mrad + n[:, 0] * dx_um + n[:, 1] * dy_um
    return _replace(grid, deviation_um=grid.deviation_um + shift)


def apply_correction(reg: RegistrationResult, corr: GridRefinement) -> RegistrationResult:
    """The poses of ``reg`` moved by the rigid corrections of ``corr`` (``p' = R(d) (R p + t) + d_t``),
    with ``corr``'s uncertainties."""
    th = np.nan_to_num(corr.d_roll_rad)
    c, s = np.cos(th), np.sin(th)
    tx, ty = reg.tx_mm, reg.ty_mm
    ntx = c * tx - s * ty + np.nan_to_num(corr.d_tx_mm)
    nty = s * tx + c * ty + np.nan_to_num(corr.d_ty_mm)
    ok = reg.registered & corr.fitted
    nan = np.full(reg.n_frames, np.nan)
    return replace(reg, roll_rad=np.where(ok, reg.roll_rad + th, reg.roll_rad), tx_mm=np.where(ok, ntx, tx),
                   ty_mm=np.where(ok, nty, ty),
                   roll_u95_rad=np.where(ok, corr.roll_u95_rad, nan), tx_u95_um=np.where(ok, corr.tx_u95_um, nan),
                   ty_u95_um=np.where(ok, corr.ty_u95_um, nan),
                   ty_split_bound_um=np.where(ok, corr.ty_split_bound_um, nan))


def register_bore(frames: PaddedFrames | RaggedFrames, profile: BoreProfile,
                  config: RegistrationConfig = RegistrationConfig(),
                  deviation: DeviationConfig = DeviationConfig(), z_mm: np.ndarray | None = None,
                  rng: np.random.Generator | None = None) -> RegistrationResult:
    """Register every frame of a run; with ``config.refine = "grid"`` refine the poses over the run.

    ``z_mm`` (F,) orders the frames along the bore for the running medians (default: frame order);
    ``deviation`` is the grid the refinement works on (the run's own deviation settings); the grid,
    moved to the refined poses (:func:`correct_grid`), is returned with the result (``grid``) so that
    the deviation stage does not compute it again."""
    reg = register_frames(frames, profile, config, rng)
    if not config.grid_refined or reg.n_frames == 0:
        return reg
    grid = deviation_grid(frames, reg, profile, deviation)
    order = None if z_mm is None else np.argsort(np.asarray(z_mm, float), kind="stable")
    corr = grid_refine(grid, profile, rail_terms=config.grid_wear_terms, insulator_terms=config.grid_insulator_terms,
                       smooth_frames=config.grid_smooth_frames, tukey_k=config.grid_tukey_k,
                       min_scale_um=config.grid_min_scale_um, hold_drop_cells=config.grid_hold_drop_cells,
                       rail_tilt=config.grid_rail_tilt,
                       order=order)
    return replace(apply_correction(reg, corr), grid=correct_grid(grid, corr), grid_config=deviation)
