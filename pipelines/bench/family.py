"""``bore bench accuracy --family``: the damage family (``sensors.family``) through the ingest path,
scored against its truth (issue 18 items 2 and 4).

For every member x shots x seed of a split: simulate the run, write it as ``bore-run/1`` with its
truth (``save_run``), then run exactly what ``bore ingest`` runs on it, in this process
(``pipelines.service.validate``, the run-quality checks of ``pipelines.checks`` at each stage,
``pipelines.processing.process_run``, ``storage.tables.results_to_tables``), but store nothing:
a blocking check that fails is recorded (the run would be refused) and the run is still scored.
The figures (``family_score.score_run``) are taken from the tables a store would hold. The targets
are ``pipelines.bench.targets.FAMILY_ACCEPTANCE``.

The held-out split (``sensors.family.HELD_OUT``) is for the final figures only: never tune on it.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from sensors.family import MEMBERS, SPLITS, Member, has_unworn_reference, simulate_member, split_of
from sensors.simulator import save_run

from .family_score import fails_of, score_run
from .targets import FAMILY_ACCEPTANCE

__all__ = ["DEFAULT_SHOTS", "ingest_in_process", "family_run", "family_rows", "member_table", "worst_of_split",
           "select_members"]

DEFAULT_SHOTS = (0, 600, 1500, 3000)

#: figure -> (worse is "max" or "min"), in the order they are printed
FIGURES = {"pose_p99_um": "max", "pose_max_um": "max", "tx_p99_um": "max", "roll_p99_mrad": "max", "ty_hf_p99_um": "max",
           "ty_p99_um": "max", "grid_p99_um": "max", "insulator_p99_um": "max", "side_rms_um": "max",
           "arch_rms_um": "max", "size_p99_um": "max", "ty_coverage": "min", "cell_coverage": "min",
           "arch_coverage": "min"}


def ingest_in_process(run_dir: Path, config=None, thresholds=None):
    """``bore ingest``'s path for one run folder, without a store or a catalog: (run, results,
    tables, checks). Every check is run; none refuses (the blocking failures are in ``checks``)."""
    from pipelines import processing, service
    from pipelines.checks import CheckThresholds, run_checks
    from pipelines.config import PipelineConfig
    from storage.tables import results_to_tables

    config = config or PipelineConfig()
    thresholds = thresholds or CheckThresholds()
    checks = []

    def gate(stages, **outputs):
        checks.extend(r for stage in stages for r in run_checks(stage, thresholds=thresholds, **outputs))

    run = service.validate(run_dir, config)
    gate(("validated_run",), run=run)
    results = processing.process_run(run, config, gate=gate)
    return run, results, results_to_tables(results, str(run_dir)), checks


def family_run(member: Member, shots: int, seed: int, n_frames: int, config=None, points_per_frame: int = 2000,
               unworn: bool | None = None, keep_dir: Path | None = None) -> dict:
    """One member x shots x seed: simulated, written, ingested in process, scored (a dict)."""
    sim = simulate_member(member, shots, seed, n_frames, points_per_frame)
    tmp = Path(tempfile.mkdtemp(prefix="bore-family-"))
    try:
        run_dir = (keep_dir or tmp) / f"{member.name}-{shots:06d}-s{seed}"
        save_run(sim, run_dir)
        _, results, tables, checks = ingest_in_process(run_dir, config)
        unworn = has_unworn_reference(member) if unworn is None else unworn
        row = {"split": split_of(member), "member": member.name, "design": member.design, "shots": int(shots),
               "seed": int(seed), "n_frames": int(n_frames)}
        row.update(score_run(sim, results, tables, checks, unworn))
        return row
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def select_members(split: str = "tuning", names: Iterable[str] | None = None) -> list[tuple[Member, tuple[int, ...]]]:
    """(member, its split's seeds) for ``split`` ("tuning", "held-out" or "both"), or the named members."""
    if names:
        unknown = [n for n in names if n not in MEMBERS]
        if unknown:
            raise ValueError(f"unknown member(s) {unknown}; the members are {sorted(MEMBERS)}")
        return [(MEMBERS[n], SPLITS[split_of(n)][1]) for n in names]
    if split not in ("tuning", "held-out", "both"):
        raise ValueError(f"expected a split tuning, held-out or both, got {split!r}")
    keys = ("tuning", "held-out") if split == "both" else (split,)
    return [(m, SPLITS[k][1]) for k in keys for m in SPLITS[k][0]]


def family_rows(selection, shots: Iterable[int] = DEFAULT_SHOTS, n_frames: int = 200, config=None,
                points_per_frame: int = 2000, seeds: tuple[int, ...] | None = None,
                progress: Callable[[str], None] | None = None) -> list[dict]:
    """Every (member, seeds) of ``selection`` x ``shots`` x seed (``seeds`` overrides the split's)."""
    rows = []
    for member, split_seeds in selection:
        unworn = has_unworn_reference(member)
        for sh in shots:
            for seed in seeds or split_seeds:
                rows.append(family_run(member, sh, seed, n_frames, config, points_per_frame, unworn))
                if progress is not None:
                    progress(f"  {member.name}, {sh} shots, seed {seed}: {rows[-1]['fails'] or 'ok'}")
    return rows


def _worst(values: list[float], how: str) -> float:
    v = [x for x in values if x == x]
    return (max(v) if how == "max" else min(v)) if v else float("nan")


def member_table(rows: list[dict]) -> list[dict]:
    """One row per member and shot count: the worst over its seeds of each figure, whether every
    seed's blocking checks passed, and the targets exceeded."""
    out = []
    keys = list(dict.fromkeys((r["member"], r["shots"]) for r in rows))
    for member, shots in keys:
        rs = [r for r in rows if r["member"] == member and r["shots"] == shots]
        agg = {"split": rs[0]["split"], "member": member, "shots": shots, "seeds": len(rs),
               "unworn": rs[0]["unworn"]}
        agg.update({f: _worst([r[f] for r in rs], how) for f, how in FIGURES.items()})
        agg["fb_min_um"] = _worst([r["fb_min_um"] for r in rs], "min")
        agg["fb_max_um"] = _worst([r["fb_max_um"] for r in rs], "max")
        agg["blocking_ok"] = all(r["blocking_ok"] for r in rs)
        agg["failed_checks"] = ",".join(dict.fromkeys(c for r in rs for c in r["failed_checks"].split(",") if c))
        agg["fails"], agg["missing"] = fails_of(agg, any(r["fb_min_um"] == r["fb_min_um"] for r in rs))
        out.append(agg)
    return out


def worst_of_split(table: list[dict], split: str) -> list[dict]:
    """Per figure: the worst value over the split's rows (member, shots) and its target when it has one."""
    a = FAMILY_ACCEPTANCE
    rows = [r for r in table if r["split"] == split]
    if not rows:
        return []
    limits = {"pose_p99_um": ("<=", a.pose_p99_um, "unworn"), "tx_p99_um": ("<=", a.tx_p99_um, "all"),
              "roll_p99_mrad": ("<=", a.roll_p99_mrad, "all"), "ty_hf_p99_um": ("<=", a.ty_hf_p99_um, "all"),
              "grid_p99_um": ("<=", a.grid_p99_um, "unworn"), "insulator_p99_um": ("<=", a.insulator_p99_um, "all"),
              "side_rms_um": ("<=", a.side_rms_um, "all"), "arch_rms_um": ("<=", a.arch_rms_um, "unworn"),
              "size_p99_um": ("<=", a.size_p99_um, "all"), "ty_coverage": (">=", a.min_coverage, "worn"),
              "cell_coverage": (">=", a.min_coverage, "worn"), "arch_coverage": (">=", a.min_coverage, "worn")}
    out = []
    for fig, how in FIGURES.items():
        op, limit, on = limits.get(fig, ("", float("nan"), "all"))
        for scope in (("all",) if on == "all" else ("all", on)):
            pick = [r for r in rows if scope == "all" or (r["unworn"] if scope == "unworn" else not r["unworn"])]
            vals = [(r[fig], r) for r in pick if r[fig] == r[fig]]
            judged = bool(op) and (on == "all" or scope == on)
            if not vals:
                out.append({"split": split, "figure": fig, "members": scope, "worst": float("nan"), "member": "-",
                            "shots": None, "target": f"{op} {limit:g}" if judged else "", "met": None})
                continue
            v, r = (max if how == "max" else min)(vals, key=lambda t: t[0])
            out.append({"split": split, "figure": fig, "members": scope, "worst": v, "member": r["member"],
                        "shots": r["shots"], "target": f"{op} {limit:g}" if judged else "",
                        "met": (v <= limit if op == "<=" else v >= limit) if judged else None})
    n_fail = sum(bool(r["fails"]) for r in rows)
    out.append({"split": split, "figure": "rows exceeding a target", "members": "all", "worst": float(n_fail),
                "member": f"of {len(rows)}", "shots": None, "target": "0", "met": n_fail == 0})
    refused = sum(not r["blocking_ok"] for r in rows)
    out.append({"split": split, "figure": "rows refused (blocking check)", "members": "all", "worst": float(refused),
                "member": f"of {len(rows)}", "shots": None, "target": "0", "met": refused == 0})
    return out


def json_summary(rows: list[dict]) -> dict:
    """What ``--json`` prints: every run's row, the per-member table and the worst rows per split."""
    table = member_table(rows)

    def clean(d):
        return {k: (None if isinstance(v, float) and v != v else (float(v) if isinstance(v, np.floating) else v))
                for k, v in d.items()}
    return {"runs": [clean(r) for r in rows], "table": [clean(r) for r in table],
            "worst": {s: [clean(r) for r in worst_of_split(table, s)] for s in ("tuning", "held-out")}}
