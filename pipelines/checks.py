"""The run-quality checks: one list, applied the same way by every front end.

Each check belongs to a stage (the Dagster asset it checks) and returns a :class:`CheckResult` with a
verdict: ``pass``, ``warn`` (failed, not blocking) or ``fail`` (failed and blocking: the run is
refused, nothing of it is stored). Dagster shows them as asset checks (a blocking check stops the
run's downstream assets); ``bore ingest`` prints warnings and refuses on a failure; both record the
verdicts in the catalog.

**Registration quality** is judged on figures that wear does not move (:mod:`analytics.quality`),
not on the trimmed RMS residual ``rms_um``: that is the distance to the *design* profile, so it grows
with wear (5 um new, ~25 um at 1,800 shots, ~40 um at 3,000) and refused exactly the worn inspections
that matter most (it is still stored in ``poses``, for information). Instead, at the deviation grid:

* ``pose_consistency`` (warning): each frame's pose against its neighbours along the bore
  (``pose_jump_um``, offset + 40 mm x roll of the rigid motion between the frame's cells and its
  neighbours'); frames beyond ``max_pose_jump_um`` are named. Measured on simulated runs of 300
  frames: p99 3.7 um new, 8.1 um at 1,500 shots, 16.6 um at 3,000 (max 17.2); frames perturbed by
  50 um / 1 mrad read 50-97 um (30 of 30 found, none falsely).
* ``registration_consistent`` (blocking): at most ``max_inconsistent_fraction`` of the frames beyond
  it. A run registered against the wrong design profile lands its frames in different compromise
  poses: insulators 1 mm off (w48/w52 for a w50 bore): 88-96 % of frames; a convex R80 profile: 28 %;
  R65 rails for R60: 8 % (then a warning).
* ``registration_noise`` (warning): the median per-frame spread of the points about their own
  cell's level (7.5 um new, 8.3 um at 3,000 shots).

``pose_determined`` (warning, at the poses): the registration's stated 95 % uncertainty of the
vertical offset and the roll (``analytics.registration_types``: ``ty_u95_um``, which includes the
part not separable from uneven rail wear, and ``roll_u95_rad``) has a p95 over the frames within
``max_ty_u95_p95_um`` and ``max_roll_u95_p95_rad`` (the issue 18 targets: 20 um, 0.25 mrad). A run
whose registration states no uncertainty passes, and says so.

``contour_distance`` is blocking: after registration, the median distance of each frame's points to
the design contour is at most ``InputBounds.max_frame_median_distance_mm`` (3 mm, six times the example
wear limit). Flipped bits, another launcher's profile or points of no bore read tens of mm to 1e20 mm;
the frames beyond the bound are named.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from analytics.errors import BoreError
from analytics.frames import sample_points
from analytics.plausibility import DEFAULT_BOUNDS, InputBounds, frame_median_distance_mm
from analytics.quality import registration_quality

from .processing import frame_z_mm

Verdict = Literal["pass", "warn", "fail"]
STAGES = ("validated_run", "registered_poses", "deviation_grid", "straightness")


@dataclass(frozen=True)
class CheckThresholds:
    """Thresholds of the run-quality checks (not the maintenance limits, which are a TOML file)."""

    max_skipped_fraction: float = 0.10     # run reader: frames skipped (too few points, bad range)
    max_pose_jump_um: float = 30.0         # registration quality: a frame's pose against its neighbours'
    max_inconsistent_warn: float = 0.0     # ... fraction of frames beyond it that passes without a warning
    max_inconsistent_fraction: float = 0.20  # ... beyond which the run is refused
    max_noise_median_um: float = 20.0      # registration quality: median spread about the cells' levels (warning)
    min_converged_fraction: float = 0.95   # registration: frames that converged
    max_ty_u95_p95_um: float = 20.0        # registration: p95 over frames of ty's stated 95 % uncertainty (warning)
    max_roll_u95_p95_rad: float = 0.25e-3  # ... and of roll's
    min_coverage_median: float = 0.30      # deviation grid: median fraction of contour bins filled per frame
    #                                        (600 points a frame fill ~0.49, 2000 fill more; a half-blind laser less)
    min_spot_fraction: float = 0.90        # straightness: frames with a visible spot (warning)
    bounds: InputBounds = DEFAULT_BOUNDS   # plausibility at the door (contour_distance uses one of them)


@dataclass(frozen=True)
class CheckSpec:
    """A check's name, its stage (the asset it checks), whether a failure refuses the run, and what it
    asks (``template`` fills in the thresholds)."""

    name: str
    stage: str
    blocking: bool
    template: Callable[[CheckThresholds], str]

    @property
    def description(self) -> str:
        """What the check asks, with the default thresholds."""
        return self.template(CheckThresholds())

    def describe(self, thresholds: CheckThresholds) -> str:
        return self.template(thresholds)


@dataclass(frozen=True)
class CheckResult:
    name: str
    stage: str
    verdict: Verdict
    blocking: bool
    description: str
    metadata: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def as_dict(self) -> dict:
        """JSON-safe form (what the catalog stores): non-finite numbers become None."""
        def clean(v):
            if isinstance(v, (float, np.floating)):
                return float(v) if math.isfinite(v) else None
            if isinstance(v, (np.integer, np.bool_)):
                return v.item()
            return v
        return {"name": self.name, "stage": self.stage, "verdict": self.verdict, "blocking": self.blocking,
                "description": self.description, "metadata": {k: clean(v) for k, v in self.metadata.items()}}


CHECKS: tuple[CheckSpec, ...] = (
    CheckSpec("z_strictly_increasing", "validated_run", True, lambda t: "axial position z_mm increases frame to frame"),
    CheckSpec("frames_skipped", "validated_run", True,
              lambda t: f"at most {t.max_skipped_fraction:.0%} of frames skipped"),
    CheckSpec("registration_converged", "registered_poses", True,
              lambda t: f"at least {t.min_converged_fraction:.0%} of frames converged"),
    CheckSpec("pose_determined", "registered_poses", False,
              lambda t: f"p95 over the frames of the pose's stated 95 % uncertainty <= {t.max_ty_u95_p95_um:g} um "
                        f"(vertical offset) and <= {t.max_roll_u95_p95_rad * 1e3:g} mrad (roll)"),
    CheckSpec("contour_distance", "registered_poses", True,
              lambda t: f"every registered frame's points lie within a median "
                        f"{t.bounds.max_frame_median_distance_mm:g} mm of the design contour"),
    CheckSpec("contour_coverage", "deviation_grid", True,
              lambda t: f"median per-frame coverage of the contour >= {t.min_coverage_median:.0%}"),
    CheckSpec("pose_consistency", "deviation_grid", False,
              lambda t: f"no frame's pose is more than {t.max_pose_jump_um:g} um off its neighbours' along the bore"),
    CheckSpec("registration_consistent", "deviation_grid", True,
              lambda t: f"at most {t.max_inconsistent_fraction:.0%} of frames more than {t.max_pose_jump_um:g} um "
                        "off their neighbours' (misregistered run, wrong design profile)"),
    CheckSpec("registration_noise", "deviation_grid", False,
              lambda t: f"median spread of the points about their cell's level <= {t.max_noise_median_um:g} um"),
    CheckSpec("spot_visibility", "straightness", False,
              lambda t: f"the muzzle laser spot is seen on >= {t.min_spot_fraction:.0%} of frames"),
)
_BY_NAME = {c.name: c for c in CHECKS}


def specs_for(stage: str) -> tuple[CheckSpec, ...]:
    if stage not in STAGES:
        raise ValueError(f"expected a stage in {STAGES}, got {stage!r}")
    return tuple(c for c in CHECKS if c.stage == stage)


def _f(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else float("nan")


def _result(name: str, ok: bool, description: str, metadata: dict) -> CheckResult:
    spec = _BY_NAME[name]
    verdict: Verdict = "pass" if ok else ("fail" if spec.blocking else "warn")
    return CheckResult(name, spec.stage, verdict, spec.blocking, description, metadata)


def check_validated_run(run, t: CheckThresholds) -> list[CheckResult]:
    dz = np.diff(frame_z_mm(run))
    n_bad = int((dz <= 0).sum())
    skipped = len(run.skipped) / max(run.n_frames_total, 1)
    return [
        _result("z_strictly_increasing", n_bad == 0, f"{n_bad} step(s) where z_mm does not increase",
                {"min_step_mm": _f(dz.min()) if dz.size else 0.0, "non_increasing_steps": n_bad}),
        _result("frames_skipped", skipped <= t.max_skipped_fraction,
                f"{len(run.skipped)} of {run.n_frames_total} frames skipped ({skipped:.1%}, "
                f"limit {t.max_skipped_fraction:.0%})", {"frames_skipped": len(run.skipped), "fraction": _f(skipped)}),
    ]


def _p95(v) -> float:
    v = np.asarray(v, float)
    return _f(np.nanpercentile(v, 95)) if np.isfinite(v).any() else float("nan")


def check_pose_determined(reg, t: CheckThresholds) -> CheckResult:
    """Warns when the vertical offset or the roll is poorly determined (module docstring)."""
    if not getattr(reg, "uncertainty_stated", False):
        return _result("pose_determined", True, "the registration states no pose uncertainty",
                       {"stated": False, "ty_u95_p95_um": float("nan"), "roll_u95_p95_rad": float("nan")})
    ty, roll = _p95(reg.ty_u95_um), _p95(reg.roll_u95_rad)
    split = _p95(reg.ty_split_bound_um) if reg.ty_split_bound_um is not None else 0.0
    bad = [f"vertical offset {ty:.1f} um (limit {t.max_ty_u95_p95_um:g})"] if not ty <= t.max_ty_u95_p95_um else []
    if not roll <= t.max_roll_u95_p95_rad:
        bad.append(f"roll {roll * 1e3:.3f} mrad (limit {t.max_roll_u95_p95_rad * 1e3:g})")
    text = (f"poorly determined, p95 of the stated 95 % uncertainty: {'; '.join(bad)}" if bad else
            f"p95 of the stated 95 % uncertainty: vertical offset {ty:.1f} um, roll {roll * 1e3:.3f} mrad")
    if split > 0:
        text += f" (of the offset, up to {split:.1f} um not separable from uneven rail wear)"
    return _result("pose_determined", not bad, text,
                   {"stated": True, "ty_u95_p95_um": ty, "roll_u95_p95_rad": roll, "ty_split_bound_p95_um": split})


def check_registered_poses(reg, t: CheckThresholds) -> list[CheckResult]:
    conv = float(reg.converged.mean()) if reg.n_frames else 0.0
    return [
        _result("registration_converged", conv >= t.min_converged_fraction,
                f"{conv:.1%} of frames converged (limit {t.min_converged_fraction:.0%})", {"converged_fraction": conv}),
        check_pose_determined(reg, t),
    ]


#: points per frame the contour_distance check measures (evenly spread). Real frames read <= 0.05 mm
#: against the 3 mm bound and broken ones tens of mm or more, so the median of 8 decides as the median
#: of all would unless more than ~40 % of a frame is off; their distances come from the NumPy
#: reference (~6 ms for 833 frames; 16 points took ~13 ms, 3 % of a warm ingest): the compiled
#: contour kernel is not otherwise loaded by an ingest, and loading it costs 0.3-0.5 s a process.
DISTANCE_SAMPLE_POINTS = 8


def frame_distances_mm(run, reg) -> np.ndarray:
    """Median distance (mm) of each kept frame's points to the design contour under its pose (F,),
    from at most ``DISTANCE_SAMPLE_POINTS`` evenly spread points a frame; NaN without a pose."""
    xy, fpos = sample_points(run.points, DISTANCE_SAMPLE_POINTS)
    return frame_median_distance_mm(xy, fpos, run.n_frames, reg.roll_rad, reg.t_mm,
                                    lambda p: run.profile.closest_reference(p).distance_mm)


def check_contour_distance(run, reg, t: CheckThresholds) -> CheckResult:
    d = frame_distances_mm(run, reg)
    bound = t.bounds.max_frame_median_distance_mm
    with np.errstate(invalid="ignore"):
        far = np.flatnonzero(d > bound)
    worst = _f(np.nanmax(d)) if np.isfinite(d).any() else float("nan")
    if far.size:
        frames = ", ".join(str(int(f)) for f in run.frame[far[:5]]) + (", ..." if far.size > 5 else "")
        text = (f"{far.size} of {d.size} frames lie farther than a median {bound:g} mm from the design contour "
                f"'{run.profile.name}' (frames {frames}; up to {worst:.4g} mm): not this profile's bore")
    else:
        text = f"median distance to the design contour at most {worst:.3g} mm a frame (limit {bound:g} mm)"
    return _result("contour_distance", far.size == 0, text,
                   {"max_frame_median_distance_mm": worst, "frames_beyond": int(far.size)})


def _frames_text(frames: np.ndarray, most: int = 12) -> str:
    shown = ", ".join(str(int(f)) for f in frames[:most])
    return shown + (f" and {frames.size - most} more" if frames.size > most else "")


def check_deviation_grid(grid, t: CheckThresholds, frame_numbers=None) -> list[CheckResult]:
    """Coverage and registration quality. ``frame_numbers`` (F,) names the frames (the run's frame
    numbers; positions when not given)."""
    coverage = grid.coverage()
    cov = _f(np.median(coverage)) if coverage.size else 0.0
    q = registration_quality(grid)
    bad = q.inconsistent(t.max_pose_jump_um)
    names = np.asarray(frame_numbers if frame_numbers is not None else np.arange(grid.n_frames))[bad]
    fraction = bad.size / max(grid.n_frames, 1)
    p99 = _f(np.nanpercentile(q.pose_jump_um, 99)) if np.isfinite(q.pose_jump_um).any() else float("nan")
    noise = _f(np.nanmedian(q.noise_um)) if np.isfinite(q.noise_um).any() else float("nan")
    which = f": frame(s) {_frames_text(names)}" if bad.size else ""
    meta = {"pose_jump_p99_um": p99, "inconsistent_frames": int(bad.size), "inconsistent_fraction": _f(fraction),
            "frames": _frames_text(names, 50)}
    return [_result("contour_coverage", cov >= t.min_coverage_median,
                    f"median coverage {cov:.1%} (limit {t.min_coverage_median:.0%})", {"coverage_median": cov}),
            _result("pose_consistency", fraction <= t.max_inconsistent_warn,
                    f"{bad.size} of {grid.n_frames} frames more than {t.max_pose_jump_um:g} um off their neighbours' "
                    f"pose (p99 {p99:.1f} um){which}", meta),
            _result("registration_consistent", fraction <= t.max_inconsistent_fraction,
                    f"{fraction:.1%} of frames more than {t.max_pose_jump_um:g} um off their neighbours' pose "
                    f"(limit {t.max_inconsistent_fraction:.0%}){which}", meta),
            _result("registration_noise", math.isfinite(noise) and noise <= t.max_noise_median_um,
                    f"median noise {noise:.1f} um (limit {t.max_noise_median_um:g})", {"noise_median_um": noise})]


def check_straightness(run, t: CheckThresholds) -> list[CheckResult]:
    seen = float(np.isfinite(run.spot_xy_mm).all(axis=1).mean()) if run.n_frames else 0.0
    return [_result("spot_visibility", seen >= t.min_spot_fraction,
                    f"spot seen on {seen:.1%} of frames (limit {t.min_spot_fraction:.0%})", {"spot_fraction": seen})]


def run_checks(stage: str, *, run=None, registration=None, grid=None,
               thresholds: CheckThresholds = CheckThresholds()) -> list[CheckResult]:
    """The checks of ``stage``: ``validated_run`` and ``straightness`` need the run, ``registered_poses``
    the registration (and the run, for ``contour_distance``), ``deviation_grid`` the grid."""
    specs_for(stage)  # validates the name
    if stage == "validated_run":
        return check_validated_run(run, thresholds)
    if stage == "registered_poses":
        out = check_registered_poses(registration, thresholds)
        return out if run is None else out + [check_contour_distance(run, registration, thresholds)]
    if stage == "deviation_grid":
        return check_deviation_grid(grid, thresholds, None if run is None else run.frame)
    return check_straightness(run, thresholds)


def blocking_failure(results) -> CheckResult | None:
    """The first failed blocking check, or None."""
    return next((r for r in results if r.verdict == "fail"), None)


def refusal_reason(result: CheckResult) -> str:
    return f"check {result.stage}.{result.name} failed: {result.description}"


class RunRefused(BoreError):
    """A run failed a blocking run-quality check: nothing of it is stored."""

    def __init__(self, result: CheckResult):
        super().__init__(refusal_reason(result))
        self.result = result
