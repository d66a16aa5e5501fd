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
from .tolerances import REGRID_SLIDE_UM

__all__ = ["register_bore", "apply_correction", "correct_grid", "correction_slide_um", "grid_at_refined_poses",
           "repair_mode_jumps", "JUMP_ROLL_RAD", "JUMP_OFFSET_MM"]

#: a frame whose fine pose is this far from the running median of its neighbours' (11 frames) is
#: registered again from that median: the trolley's roll jitters by ~0.2 mrad and its offset by
#: ~10 um from frame to frame, a fit caught in another mode (a rail's wear taken for an offset, a
#: profile turned upside down) is off by 0.3 mm to pi
JUMP_ROLL_RAD = 0.01
JUMP_OFFSET_MM = 0.25
JUMP_WINDOW = 11


def repair_mode_jumps(frames, profile: BoreProfile, reg: RegistrationResult, config: RegistrationConfig,
                      order: np.ndarray | None = None) -> tuple[RegistrationResult, np.ndarray]:
    """Frames whose pose jumps away from their neighbours' (``JUMP_*``) are registered again by the
    fine stage from the running median of the neighbours' poses; the new pose is kept when it stays
    with the neighbours and its trimmed RMS is at most twice the old (or 20 um more). Returns the
    result and the frames that jumped (bool (F,))."""
    from .fine import fine_register
    from .running import running_median

    ok = reg.registered
    if ok.sum() < 3:
        return reg, np.zeros(reg.n_frames, dtype=bool)
    # roll about the run's median, in (-pi, pi] (no unwrapping: a frame off by pi is an outlier of
    # the median, not a step of the run)
    r0 = float(np.median(reg.roll_rad[ok]))
    roll_u = r0 + np.angle(np.exp(1j * (np.where(ok, reg.roll_rad, r0) - r0)))
    med = running_median(np.c_[roll_u, reg.tx_mm, reg.ty_mm], JUMP_WINDOW, order, ok)
    jump = ok & np.isfinite(med).all(1) & (
        (np.abs(np.angle(np.exp(1j * (reg.roll_rad - med[:, 0])))) > JUMP_ROLL_RAD)
        | (np.hypot(reg.tx_mm - med[:, 1], reg.ty_mm - med[:, 2]) > JUMP_OFFSET_MM))
    idx = np.flatnonzero(jump)
    if idx.size == 0:
        return reg, jump
    roll, t, rms, it, conv = fine_register(frames.subset(idx), profile, med[idx, 0], med[idx, 1:3], config)
    # the new pose is taken when it stays with the neighbours and fits about as well: the RMS cannot
    # tell the modes apart (a profile turned upside down fits a symmetric design as well as the right
    # way up), the neighbours can
    stays = (np.abs(np.angle(np.exp(1j * (roll - med[idx, 0])))) <= JUMP_ROLL_RAD) & (
        np.hypot(t[:, 0] - med[idx, 1], t[:, 1] - med[idx, 2]) <= JUMP_OFFSET_MM)
    better = np.isfinite(rms) & stays & (rms <= np.maximum(2.0 * reg.rms_um[idx], reg.rms_um[idx] + 20.0))
    pick = idx[better]
    new = {k: getattr(reg, k).copy() for k in ("roll_rad", "tx_mm", "ty_mm", "rms_um", "iterations", "converged")}
    new["roll_rad"][pick], new["tx_mm"][pick], new["ty_mm"][pick] = roll[better], t[better, 0], t[better, 1]
    new["rms_um"][pick], new["iterations"][pick], new["converged"][pick] = rms[better], it[better], conv[better]
    return replace(reg, **new), jump


def correct_grid(grid, corr: GridRefinement):
    """The deviation grid at the fine poses moved to the refined poses: each cell's deviation plus the
    normal component of the rigid correction at the bin's design point (eq. G1's pose columns),
    ``d' = d + r dθ + nx dtx + ny dty``. Exact to first order in the correction (a few um and tens of
    urad: the points' tangential slide and the change of the normal across a bin are below 0.1 um),
    so the grid is computed once per run. Not for corrections that slide a point by more than
    ``REGRID_SLIDE_UM`` (:func:`register_bore` computes the grid again then): the slide along the
    contour times a steep deviation gradient is left out."""
    from dataclasses import replace as _replace

    from .uncertainty import pose_sensitivity

    g = pose_sensitivity(grid.bins.point_mm, grid.bins.normal)[grid.bin]        # um per um, um, rad
    f = grid.frame_pos
    step = np.stack([1e3 * np.nan_to_num(corr.d_tx_mm), 1e3 * np.nan_to_num(corr.d_ty_mm),
                     np.nan_to_num(corr.d_roll_rad)], axis=1)[f]
    shift = np.einsum("kc,kc->k", g, step)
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


def grid_settings(config: RegistrationConfig) -> dict:
    """The keyword arguments of :func:`analytics.gridrefine.grid_refine` from ``config``."""
    return dict(rail_terms=config.grid_wear_terms, smooth_frames=config.grid_smooth_frames,
              insulator_terms=config.grid_insulator_terms, tukey_k=config.grid_tukey_k,
              min_scale_um=config.grid_min_scale_um, hold_drop_cells=config.grid_hold_drop_cells,
              rail_tilt=config.grid_rail_tilt, difference_terms=config.grid_difference_terms)


def register_bore(frames: PaddedFrames | RaggedFrames, profile: BoreProfile,
                  config: RegistrationConfig = RegistrationConfig(),
                  deviation: DeviationConfig = DeviationConfig(), z_mm: np.ndarray | None = None,
                  rng: np.random.Generator | None = None) -> RegistrationResult:
    """Register every frame of a run; with ``config.refine = "grid"`` refine the poses over the run.

    ``z_mm`` (F,) orders the frames along the bore for the running medians (default: frame order);
    ``deviation`` is the grid the refinement works on (the run's own deviation settings); the grid at
    the refined poses (moved to them by :func:`correct_grid`, or computed again when the correction
    slides a point by more than ``REGRID_SLIDE_UM``) is returned with the result (``grid``) so that the
    deviation stage does not compute it again."""
    reg = register_frames(frames, profile, config, rng)
    if not config.grid_refined or reg.n_frames == 0:
        return reg
    order = None if z_mm is None else np.argsort(np.asarray(z_mm, float), kind="stable")
    reg, _ = repair_mode_jumps(frames, profile, reg, config, order)
    grid = deviation_grid(frames, reg, profile, deviation)
    corr = grid_refine(grid, profile, **grid_settings(config), order=order)
    refined = apply_correction(reg, corr)
    moved, _ = grid_at_refined_poses(frames, profile, grid, corr, refined, deviation)
    return replace(refined, grid=moved, grid_config=deviation)


def grid_at_refined_poses(frames, profile: BoreProfile, grid, corr: GridRefinement, refined: RegistrationResult,
                          deviation: DeviationConfig):
    """The deviation grid ``grid`` (at the fine poses) at the refined poses ``refined``, and whether it
    was computed again: moved to first order (:func:`correct_grid`) unless the correction slides a
    contour point by more than ``REGRID_SLIDE_UM``. A fine pose that took a rail's wear for an offset
    is corrected by hundreds of um: the points slide along the insulators by as much, and the
    first-order move would leave the junction bins' erosion gradient times that slide in their values
    (measured: a worn-to-the-edge bore at 3,000 shots, insulator p99 36.2 -> 10.1 um when computed
    again)."""
    if correction_slide_um(corr, profile) > REGRID_SLIDE_UM:
        return deviation_grid(frames, refined, profile, deviation), True
    return correct_grid(grid, corr), False


def correction_slide_um(corr: GridRefinement, profile: BoreProfile) -> float:
    """The largest displacement (um) that the rigid corrections ``corr`` give any contour point of any
    frame: ``|d_t| + |d_roll| r_max``, r_max the contour's farthest point from the origin."""
    from .fine import r_max_mm

    if corr.d_tx_mm.size == 0:
        return 0.0
    disp = 1e3 * (np.hypot(np.nan_to_num(corr.d_tx_mm), np.nan_to_num(corr.d_ty_mm))
                  + np.abs(np.nan_to_num(corr.d_roll_rad)) * r_max_mm(profile))
    return float(np.max(disp))
