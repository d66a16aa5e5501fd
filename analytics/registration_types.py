"""The registration's settings and results (shared by :mod:`analytics.coarse`, :mod:`analytics.fine`
and :mod:`analytics.registration`, which re-exports them; kept apart so that none of them imports
another's kernels, and :mod:`analytics.deviation` can name a result without loading any)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ._kernels import ENGINES
from ._kernels.layout import COARSE_MODES
from .errors import ConfigError

__all__ = ["METHODS", "REFINES", "COARSE_METHODS", "STATUS_OK", "STATUS_NOT_CONVERGED", "RegistrationConfig",
           "CoarseResult",
           "RegistrationResult"]

STATUS_OK = "ok"
STATUS_NOT_CONVERGED = "not_converged"

METHODS = ("p2l", "tricp", "icp")
#: refinement stages after the fine stage (:mod:`analytics.refine`)
REFINES = ("grid", "wear", "robust", "none")
#: coarse method names and the kernels' mode codes (the method's Table 2)
COARSE_METHODS = COARSE_MODES


@dataclass(frozen=True)
class RegistrationConfig:
    """Registration settings; defaults are the method's, except the fine-stage solver.

    ``method`` (fine stage, all trimmed at ``overlap`` except ``icp``):

    * ``"p2l"`` (default): trimmed point-to-line ICP, Gauss-Newton on the residuals along the design
      normal, ``r_i = (R p_i + t - q_i) . n_i``. Same trimming and stopping rule as TrICP; it converges
      in 2-4 iterations instead of 20-30, at equal or better accuracy (``bore bench registration``).
    * ``"tricp"``: the method's trimmed point-to-point ICP (eq. 22-28).
    * ``"icp"``: plain point-to-point ICP, nothing trimmed (for comparison).

    ``coarse``: ``"ls"`` (LS circle roll + LS parabola offset, the method's choice), ``"none"`` (start
    from the identity pose), or the other rows of the method's Table 2: ``"ls-circle"`` (roll and
    offset from LS circles), ``"ransac-circle"``, ``"ransac-circle+ls-parabola"``,
    ``"ransac-circle+ransac-parabola"`` (compiled engine only; RANSAC draws from the ``rng`` passed to
    :func:`register_frames`).

    ``refine`` (after the fine stage; :mod:`analytics.refine` documents the method and its figures):

    * ``"grid"`` (default): after coarse and fine, the whole run is refined on its deviation grid
      (:mod:`analytics.gridrefine`): per frame the pose together with a wear model that is the same
      on both rails at their edges (what a profile cannot tell from an offset), then the pose alone
      with the wear held at its running median over ``grid_smooth_frames`` frames; each pose gets its
      95 % uncertainty, including the bound of what the data cannot separate. ``grid_wear_terms``
      (K, shape terms per rail), ``grid_difference_terms`` (default 7: terms per rail of the difference
      between the two rails' shapes that a run holds where K terms misfit, eq. G2b; 0 or at most K:
      always pass 1's own K), ``grid_insulator_terms``,
      ``grid_tukey_k`` (biweight constant over the frame's robust scale, at least
      ``grid_min_scale_um``), ``grid_hold_drop_cells``. Chosen on the tuning split of
      :mod:`sensors.family` (docs/accuracy.md).
    * ``"wear"``: a robust point-to-line fit (Tukey biweight of scale ``refine_scale_um``,
      default 40 um, four times the point noise) of the pose together with each rail's wear,
      ``(1 - u^2)`` times a polynomial of ``wear_terms`` (default 3) terms across the rail, so that the
      offset rests on the rail edges and not on the worn middle; a frame whose wear terms are not
      significant (``chi^2 < wear_chi2``, default 50 for 6 degrees of freedom, p ~ 1e-8) is refitted
      with the pose alone. ``refine_iterations`` closest-point passes (default 1: from the fine pose
      2-4 passes give the same p99 to 0.3 um at 0-3,000 shots and cost 1.5x), fewer when a step
      moves no contour point by more than ``refine_step_tol_um`` (default 1 um).
    * ``"robust"``: the same robust fit, pose only (no wear terms).
    * ``"none"``: the fine stage's pose as it is (before issue 12: pose p99 up to 54 um at 3,000 shots).

    ``method = "icp"`` (plain ICP, for comparison) is never refined.
    """

    method: str = "p2l"
    coarse: str = "ls"
    arc_window_mm: float = 20.0
    coarse_band_mm: float = 5.0
    refine_band_mm: float = 1.0
    overlap: float = 0.75
    tol_um: float = 0.1
    step_rule: str = "auto"
    step_tol_um: float = 0.1
    max_iterations: int = 100
    chunk_frames: int = 1024
    engine: str = "numba"
    ransac_iterations: int = 100
    ransac_threshold_mm: float = 0.05
    refine: str = "grid"
    refine_scale_um: float = 40.0
    refine_iterations: int = 1
    refine_step_tol_um: float = 1.0
    wear_terms: int = 3
    wear_chi2: float = 50.0
    grid_wear_terms: int = 5
    grid_insulator_terms: int = 4
    grid_smooth_frames: int = 11
    grid_difference_terms: int = 7
    grid_tukey_k: float = 4.685
    grid_min_scale_um: float = 2.0
    grid_hold_drop_cells: int = 16
    grid_rail_tilt: str = "common"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"expected one of {', '.join(METHODS)}, got {self.method!r}", field="registration.method")
        if self.coarse not in COARSE_METHODS:
            raise ConfigError(f"expected one of {', '.join(COARSE_METHODS)}, got {self.coarse!r}",
                              field="registration.coarse")
        if self.refine not in REFINES:
            raise ConfigError(f"expected one of {', '.join(REFINES)}, got {self.refine!r}", field="registration.refine")
        if not 1 <= self.wear_terms <= 6:
            raise ConfigError(f"expected 1 <= wear_terms <= 6, got {self.wear_terms}", field="registration.wear_terms")
        if not 1 <= self.grid_wear_terms <= 8 or not 1 <= self.grid_insulator_terms <= 8:
            raise ConfigError(f"expected 1 <= grid_wear_terms, grid_insulator_terms <= 8, got "
                              f"{self.grid_wear_terms}, {self.grid_insulator_terms}", field="registration.grid_wear_terms")
        if not 0 <= self.grid_difference_terms <= 10:
            raise ConfigError(f"expected 0 <= grid_difference_terms <= 10, got {self.grid_difference_terms}",
                              field="registration.grid_difference_terms")
        if self.grid_smooth_frames < 1 or self.grid_hold_drop_cells < 0:
            raise ConfigError(f"expected grid_smooth_frames >= 1 and grid_hold_drop_cells >= 0, got "
                              f"{self.grid_smooth_frames}, {self.grid_hold_drop_cells}",
                              field="registration.grid_smooth_frames")
        if not (self.grid_tukey_k > 0 and self.grid_min_scale_um > 0):
            raise ConfigError(f"expected positive grid_tukey_k and grid_min_scale_um, got {self.grid_tukey_k}, "
                              f"{self.grid_min_scale_um}", field="registration.grid_tukey_k")
        if self.grid_rail_tilt not in ("common", "per_rail"):
            raise ConfigError(f"expected 'common' or 'per_rail', got {self.grid_rail_tilt!r}",
                              field="registration.grid_rail_tilt")
        if self.refine_iterations < 1:
            raise ConfigError(f"expected refine_iterations >= 1, got {self.refine_iterations}",
                              field="registration.refine_iterations")
        if not self.wear_chi2 >= 0:
            raise ConfigError(f"expected wear_chi2 >= 0, got {self.wear_chi2}", field="registration.wear_chi2")
        if self.step_rule not in ("auto", "on", "off"):
            raise ConfigError(f"expected 'auto', 'on' or 'off', got {self.step_rule!r}", field="registration.step_rule")
        if self.engine == "numpy" and self.coarse not in ("ls", "none"):
            raise ConfigError("the numpy reference implements coarse 'ls' and 'none' only", field="registration.coarse")
        if not 0.1 <= self.overlap <= 1.0:
            raise ConfigError(f"expected 0.1 <= overlap <= 1, got {self.overlap}", field="registration.overlap")
        for name in ("arc_window_mm", "coarse_band_mm", "refine_band_mm", "tol_um", "step_tol_um", "refine_scale_um",
                     "refine_step_tol_um",
                     "ransac_threshold_mm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"expected a positive value, got {getattr(self, name)}",
                                  field=f"registration.{name}")
        if self.engine not in ENGINES:
            raise ConfigError(f"expected 'numba' or 'numpy', got {self.engine!r}", field="registration.engine")
        if self.max_iterations < 1 or self.chunk_frames < 1:
            raise ConfigError("expected max_iterations >= 1 and chunk_frames >= 1", field="registration")

    @property
    def effective_step_tol_um(self) -> float:
        """The step rule's threshold in force (inf when the rule is off)."""
        on = self.step_rule == "on" or (self.step_rule == "auto" and self.method != "p2l")
        return self.step_tol_um if on else float("inf")

    @property
    def refined(self) -> bool:
        """Whether the per-frame refinement stage runs (``refine`` ``"wear"`` or ``"robust"``, ``method``
        not ``"icp"``)."""
        return self.refine in ("wear", "robust") and self.method != "icp"

    @property
    def grid_refined(self) -> bool:
        """Whether the whole-run grid refinement runs (``refine = "grid"``, ``method`` not ``"icp"``):
        :func:`analytics.bore_registration.register_bore`."""
        return self.refine == "grid" and self.method != "icp"

    @property
    def effective_wear_terms(self) -> int:
        """Wear terms per rail in the refinement's fit (0 for ``refine = "robust"``)."""
        return self.wear_terms if self.refine == "wear" else 0

    def as_dict(self) -> dict:
        d = asdict(self)
        d["step_rule_effective"] = "on" if np.isfinite(self.effective_step_tol_um) else "off"
        return d


@dataclass(frozen=True)
class CoarseResult:
    """Coarse poses of F frames: ``roll_rad``, ``tx_mm``, ``ty_mm`` (F,), ``ok`` (F,) bool and a
    ``status`` string per frame (``"ok"`` or why the fit was degenerate)."""

    roll_rad: np.ndarray
    tx_mm: np.ndarray
    ty_mm: np.ndarray
    ok: np.ndarray
    status: np.ndarray


@dataclass(frozen=True)
class RegistrationResult:
    """Per-frame registration of F frames (all arrays shape (F,)).

    ``roll_rad``, ``tx_mm``, ``ty_mm``: final pose; ``rms_um``: trimmed RMS residual J at the final
    pose; ``iterations``: fine iterations applied; ``converged``: J stopped decreasing by ``tol_um``
    within ``max_iterations``; ``coarse_*``: the coarse pose the fine stage started from;
    ``coarse_ok``: the coarse fits were well-conditioned (else the fine stage started from the
    identity pose); ``status``: ``"ok"``, ``"not_converged"`` or the reason the frame could not be registered
    (its pose is then NaN).

    The pose's 95 % uncertainty (optional; ``None`` when the registration does not state it, and then
    nothing downstream states an uncertainty, :mod:`analytics.uncertainty`): ``tx_u95_um``,
    ``ty_u95_um``, ``roll_u95_rad`` (F,), and ``ty_split_bound_um`` (F,), the part of ``ty_u95_um``
    that the data cannot separate from uneven rail wear (systematic: fully correlated along z); the
    rest of ``ty_u95_um`` is random from frame to frame.
    """

    roll_rad: np.ndarray
    tx_mm: np.ndarray
    ty_mm: np.ndarray
    rms_um: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    coarse_roll_rad: np.ndarray
    coarse_tx_mm: np.ndarray
    coarse_ty_mm: np.ndarray
    coarse_ok: np.ndarray
    status: np.ndarray
    tx_u95_um: np.ndarray | None = None
    ty_u95_um: np.ndarray | None = None
    roll_u95_rad: np.ndarray | None = None
    ty_split_bound_um: np.ndarray | None = None
    #: the deviation grid at these poses when the registration computed it (``refine = "grid"``:
    #: :func:`analytics.bore_registration.register_bore`), with the settings it was computed with
    grid: object = None
    grid_config: object = None

    @property
    def n_frames(self) -> int:
        return int(self.roll_rad.size)

    @property
    def uncertainty_stated(self) -> bool:
        """Whether the registration states the pose's uncertainty (``tx_u95_um``, ``ty_u95_um`` and
        ``roll_u95_rad`` all given; ``ty_split_bound_um`` is then taken as 0 when absent)."""
        return all(getattr(self, n) is not None for n in ("tx_u95_um", "ty_u95_um", "roll_u95_rad"))

    @property
    def t_mm(self) -> np.ndarray:
        """Offsets as (F, 2)."""
        return np.stack([self.tx_mm, self.ty_mm], axis=1)

    @property
    def registered(self) -> np.ndarray:
        """Frames with a finite pose (F,) bool."""
        return np.isfinite(self.roll_rad)
