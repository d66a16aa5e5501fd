"""``pipelines.checks`` in Dagster's terms: each CheckSpec an ``AssetCheckSpec`` of its stage's asset,
each CheckResult an ``AssetCheckResult``. The checks themselves (names, descriptions, blocking flags,
verdicts) live only in ``pipelines.checks``."""
from __future__ import annotations

import math

import dagster as dg

from pipelines import checks


def check_specs(stage: str) -> list[dg.AssetCheckSpec]:
    return [dg.AssetCheckSpec(name=s.name, asset=stage, description=s.description, blocking=s.blocking)
            for s in checks.specs_for(stage)]


def _value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return float("nan")
    return v if isinstance(v, (bool, int, float, str)) or v is None else str(v)


def check_results(results) -> list[dg.AssetCheckResult]:
    return [dg.AssetCheckResult(check_name=r.name, passed=r.passed,
                                severity=dg.AssetCheckSeverity.ERROR if r.blocking else dg.AssetCheckSeverity.WARN,
                                description=r.description,
                                metadata={"verdict": r.verdict, **{k: _value(v) for k, v in r.metadata.items()}})
            for r in results]
