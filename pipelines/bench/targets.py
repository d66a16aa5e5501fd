"""The two sets of numbers the benchmarks and tests hold the service to, kept apart by name.

``BENCH_TARGETS``: speed and memory targets the benchmarks (``bore bench ...``) print beside what
they measure. Missing one is a regression to look into, not a wrong answer.

``ACCEPTANCE``: the accuracy limits of the foundation issue (issue 2) and of the trolley side
(issue 6), against the simulator's truth. The tests assert them (``tests/``) and ``bore bench
accuracy`` / ``bore bench trolley`` print the worst measured value beside each.

Neither is a maintenance limit (``analytics.limits.MaintenanceLimits``, the TOML file) nor a run
check threshold (``pipelines.checks.CheckThresholds``).
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType


@dataclass(frozen=True)
class Target:
    """One benchmark figure's target: ``value op limit`` must hold (``op`` is "<=" or ">=")."""

    figure: str
    op: str
    limit: float
    unit: str

    def met(self, value: float) -> bool:
        if value != value:  # NaN: not measured
            return False
        return value <= self.limit if self.op == "<=" else value >= self.limit

    def text(self) -> str:
        return f"{self.op} {self.limit:g} {self.unit}".rstrip()


def _targets(*items: Target):
    return MappingProxyType({t.figure: t for t in items})


#: speed and memory targets printed by the benchmarks (issues 3, 4, 6, 7)
BENCH_TARGETS = _targets(
    # bore bench registration (issue 3)
    Target("registration_s", "<=", 0.25, "s"),                  # 833 frames x 2,000 points, LS coarse + p2l
    Target("speedup_over_open3d_x", ">=", 50.0, "x"),           # Open3D alone, its total / ours
    Target("live_frames_per_s", ">=", 600.0, "frames/s"),       # register_stream, chunk of 1
    # issue 18: the default as configured (grid refinement included) over the plain p2l fit, same run
    Target("default_over_plain_x", "<=", 1.5, "x"),
    # bore bench ingest (issue 4): whole `bore ingest` processes, start-up and refresh included
    Target("ingest_833_wall_s", "<=", 2.0, "s"),                # one 833-frame x 2,000-point run
    Target("batch_s_per_run_after_first", "<=", 0.6, "s"),      # a batch of 6 such runs, (total - single) / 5
    Target("query_one_row_wall_s", "<=", 0.5, "s"),             # bore query "SELECT count(*) ... FROM runs"
    Target("ingest_833_peak_rss_mb", "<=", 1024.0, "MB"),
    Target("ingest_5000_peak_rss_mb", "<=", 2048.0, "MB"),
    # bore bench ingest (issue 21): ratios to a reference timed in the same bench run
    Target("ingest_speedup_over_open3d_x", ">=", 15.0, "x"),   # the Open3D peer's wall / our bore ingest's
    Target("batch_over_compute_x", "<=", 1.3, "x"),            # a batch's s per run after the first / its compute
    Target("query_over_duckdb_x", "<=", 2.0, "x"),             # bore query / a bare DuckDB process, medians
    Target("version_wall_s", "<=", 0.3, "s"),                  # bore --version
    Target("help_wall_s", "<=", 0.3, "s"),                     # bore --help
    # bore bench extraction (issue 6)
    Target("extraction_frames_per_s", ">=", 60.0, "frames/s"),
    # bore bench fleet (issue 7): best of the repeats over a 100 M-cell fleet
    Target("fleet_launcher_trend_s", "<=", 0.2, "s"),
    Target("fleet_worst_locations_s", "<=", 3.0, "s"),
    Target("fleet_run_map_s", "<=", 0.5, "s"),
    # bore bench campaign / live (issue 22): ratios to a reference timed in the same sitting
    Target("celery_worker_s_over_plain_x", "<=", 1.3, "x"),          # worker s per run / a plain `bore ingest`
    Target("celery_store_write_over_in_process_x", "<=", 1.5, "x"),  # stored_run step / service.store_run in-process
    Target("live_done_to_queryable_over_plain_x", "<=", 1.3, "x"),   # after the inbox sensor's interval is taken off
    Target("dagster_dev_idle_cpu_pct", "<=", 5.0, "% of a core"),    # dagster dev left alone, 60 s
)


@dataclass(frozen=True)
class Acceptance:
    """Accuracy limits against the simulator's truth (tests and ``bore bench accuracy``/``trolley``)."""

    # issue 2: registration, deviation grid, straightness (simulated point runs)
    pose_p99_um: float = 10.0            # offset error + 40 mm x roll error, 99th percentile
    roll_p99_mrad: float = 0.25
    grid_p99_um: float = 20.0            # every trusted cell (bins laid per segment: junction bins included,
    #                                      issue 12), off foreign-body edges
    junction_margin_mm: float = 3.0      # the rendered trolley's grid figure (issue 6) still leaves these out
    foreign_body_tol_um: float = 25.0    # a 5 mm foreign body reads -5000 um within this
    foreign_body_um: float = -5000.0
    straightness_rms_um: float = 10.0    # side and arch straightness against the truth
    size_p99_um: float = 20.0            # issue 18: bore height and width error p99 (analytics/boresize.py)
    tricp_fb_offset_um: float = 10.0     # TrICP's offset error on foreign-body frames stays below
    icp_fb_offset_um: float = 100.0      # plain ICP's exceeds
    # issue 6: the trolley side (rendered 1280 x 1024 frames over a ~100 mm field)
    cal_focal_rel_tol: float = 0.002     # calibrated focal length within 0.2 %
    cal_rms_px: float = 0.1              # reprojection rms of the checkerboard views
    rendered_grid_p99_um: float = 30.0   # deviation grid error p99 from rendered frames, after registration
    spot_err_um: float = 10.0            # dot-laser spot centre error


ACCEPTANCE = Acceptance()


@dataclass(frozen=True)
class FamilyAcceptance:
    """Issue 18 item 4: the targets on every member of the damage family (``sensors.family``), both
    splits, 0-3,000 shots, against the truth (``bore bench accuracy --family`` lists the exceeded ones
    in its ``fails`` column)."""

    # on every member
    tx_p99_um: float = 10.0              # horizontal offset error
    roll_p99_mrad: float = 0.25
    ty_hf_p99_um: float = 10.0           # frame-to-frame part of the vertical offset error (minus its
    ty_hf_window_frames: int = 11        # ... running median over this many frames)
    side_rms_um: float = 10.0            # side straightness against the truth
    insulator_p99_um: float = 20.0       # deviation of the trusted insulator cells
    size_p99_um: float = 20.0            # bore height (rail to rail) and width (insulator to insulator)
    # on members with surface left unworn to fix the vertical offset (sensors.family.has_unworn_reference)
    pose_p99_um: float = 10.0            # offset + 40 mm x roll
    grid_p99_um: float = 20.0            # every trusted cell, off foreign-body edges
    arch_rms_um: float = 10.0
    # elsewhere: the true error within the stated 95 % uncertainty in at least this fraction
    min_coverage: float = 0.90
    # the 5 mm foreign body
    foreign_body_um: float = -5000.0
    foreign_body_tol_um: float = 25.0


FAMILY_ACCEPTANCE = FamilyAcceptance()
