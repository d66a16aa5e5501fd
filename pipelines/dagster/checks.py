"""``pipelines.checks`` in Dagster's terms: each CheckSpec an ``AssetCheckSpec`` of its stage's asset,
each CheckResult an ``AssetCheckResult``. The checks themselves (names, descriptions, blocking flags,
verdicts) live only in ``pipelines.checks``.

The specs are **partitioned** like their assets (``bore_runs``), so the UI shows each check per run:
which run passed or failed it, and, for a run whose upstream blocking check failed, that this check
did not run (skipped), rather than one unpartitioned status. Every result's metadata names the run
(``run_id``) and its partition, and numbers are rounded to their unit's precision
(``pipelines.precision``)."""
from __future__ import annotations

import math
import warnings

import dagster as dg

from pipelines import checks
from pipelines.precision import rounded

NOT_RUN = ("Not run for a run whose upstream blocking check failed (its assets were skipped); "
           "per run, the UI shows it as skipped. ")


def check_specs(stage: str, partitions_def: dg.PartitionsDefinition | None = None) -> list[dg.AssetCheckSpec]:
    with warnings.catch_warnings():  # partitioned asset checks are a Dagster 1.13 preview
        warnings.simplefilter("ignore", dg.PreviewWarning)
        return [dg.AssetCheckSpec(name=s.name, asset=stage, description=s.description, blocking=s.blocking,
                                  partitions_def=partitions_def,
                                  metadata={"blocking": s.blocking, "note": NOT_RUN.strip()})
                for s in checks.specs_for(stage)]


def value(name: str, v):
    """A metadata value: floats rounded to the precision of their unit (``name``'s suffix), NaN for
    non-finite ones, other types as text."""
    if isinstance(v, float):
        return rounded(name, v) if math.isfinite(v) else float("nan")
    return v if isinstance(v, (bool, int, str)) or v is None else str(v)


def metadata(values: dict) -> dict:
    """Asset or check metadata with every number rounded (:func:`value`)."""
    return {k: value(k, v) for k, v in values.items()}


def check_results(results, run_id: str | None = None) -> list[dg.AssetCheckResult]:
    where = {"run_id": run_id, "partition": run_id} if run_id else {}
    return [dg.AssetCheckResult(check_name=r.name, passed=r.passed,
                                severity=dg.AssetCheckSeverity.ERROR if r.blocking else dg.AssetCheckSeverity.WARN,
                                description=r.description,
                                metadata={"verdict": r.verdict, **where, **metadata(r.metadata)})
            for r in results]
