"""Fleet assets over the stored runs: each launcher's wear trends, forecasts, maintenance plan,
findings, wear-rate map and alerts recomputed against the maintenance limits file
(``service.refresh_fleet``), then the store's alerts mirrored into the catalog
(``service.sync_alerts``): the limits file is the one alert engine. Both take an optional
``launchers`` config (what the fleet sensor sets to the launchers whose runs were just stored);
empty means every launcher in the store. ``wear_trends`` also redoes every launcher an earlier
refresh left stale (``service.refresh_stale``); a launcher whose refresh fails is logged as an error
naming it and listed in the metadata, and never stops another's. Last, ``inspections``: what
happened to every run."""
# no `from __future__ import annotations`: Dagster reads the context/config/resource annotations
import dagster as dg

from pipelines import service
from pipelines.inspections import inspection_rows, markdown_table

from .resources import BoreResource
from .run_assets import RETRY, stored_run

GROUP = "fleet"


class FleetScope(dg.Config):
    launchers: list[str] = []  # empty: every launcher in the store


def _launchers(store, scope: FleetScope) -> list[str]:
    return sorted(set(scope.launchers)) if scope.launchers else service.all_launchers(store)


def fleet_run_config(launchers: list[str]) -> dict:
    """Run config of ``fleet_job`` restricted to ``launchers`` (empty: every launcher)."""
    scope = {"config": {"launchers": sorted(set(launchers))}}
    return {"ops": {"wear_trends": scope, "maintenance_alerts": scope}}


@dg.asset(deps=[stored_run], group_name=GROUP, retry_policy=RETRY)
def wear_trends(context: dg.AssetExecutionContext, config: FleetScope, bore: BoreResource) -> dg.MaterializeResult:
    """Trends, forecasts, the maintenance plan, findings, wear-rate map and alerts of the launchers,
    recomputed from their stored runs against the limits file (``service.refresh_fleet``, as
    ``bore ingest`` does)."""
    store = bore.store()
    limits = service.load_limits(store.root, bore.limits_path)
    # and every launcher an earlier refresh left stale (killed, failed on other runs: pipelines/freshness.py)
    launchers = sorted(set(_launchers(store, config)) | set(service.refresh_stale(store)))
    done = service.refresh_fleet(store, launchers, limits)
    counts = done.refreshed
    for message in done.failed.values():  # one launcher's failure never stops another's refresh
        context.log.error(message)
    rows = store.query("SELECT launcher_id, region, rate_um_per_shot, n_runs, forecast_shot_count FROM wear_trends "
                       "WHERE metric = 'p99_um' ORDER BY launcher_id, region").to_pylist()
    md = "\n".join(["| launcher | region | p99 rate_um_per_shot | n_runs | forecast_shot_count |",
                    "|---|---|---|---|---|"] +
                   [f"| {r['launcher_id']} | {r['region']} | {(r['rate_um_per_shot'] or float('nan')):.4f} | "
                    f"{r['n_runs']} | {r['forecast_shot_count']} |" for r in rows if r["launcher_id"] in counts])
    n_runs = store.query("SELECT count(*) AS n FROM runs").to_pylist()[0]["n"]
    return dg.MaterializeResult(metadata={
        "runs_in_store": int(n_runs), "launchers": len(launchers), "launcher_ids": ", ".join(launchers),
        **{k: sum(c.get(k, 0) for c in counts.values()) for k in ("trends", "findings", "alerts", "open_alerts")},
        "limits": str(getattr(limits, "source", "")), "p99_rates": dg.MetadataValue.md(md),
        "refresh_failed": ", ".join(done.failed) or "none",
        "refresh_failures": dg.MetadataValue.md("\n".join(f"- {m}" for m in done.failed.values()) or "none")})


@dg.asset(deps=[wear_trends], group_name=GROUP, retry_policy=RETRY)
def maintenance_alerts(context: dg.AssetExecutionContext, config: FleetScope,
                       bore: BoreResource) -> dg.MaterializeResult:
    """The store's alerts (the limits file over each launcher's history) mirrored into the catalog:
    new episodes raised, open ones updated, cleared ones cleared; acknowledgements kept."""
    store = bore.store()
    launchers = [r["launcher_id"] for r in service.freshness.fleet_status(store, _launchers(store, config))
                 if not r["stale"]]  # a launcher whose refresh failed keeps its catalog alerts as they were
    counts = service.sync_alerts(store, bore.catalog(store), launchers)
    return dg.MaterializeResult(metadata={"launchers": len(launchers), **{f"limits_{k}": v for k, v in counts.items()}})


@dg.asset(deps=[maintenance_alerts], group_name=GROUP, retry_policy=RETRY)
def inspections(context: dg.AssetExecutionContext, bore: BoreResource) -> dg.MaterializeResult:
    """What happened to every inspection run the catalog has seen: ingested (with warnings), refused
    by which check or as bad input (with the reason), failed, or still waiting; a Markdown table (the
    same rows as the report's "Every inspection run" and `bore runs`)."""
    rows = inspection_rows(bore.catalog())
    by = {}
    for r in rows:
        key = r["outcome"].split(",")[0].split(":")[0]
        by[key] = by.get(key, 0) + 1
    return dg.MaterializeResult(metadata={"runs": len(rows), **{f"runs {k}": v for k, v in sorted(by.items())},
                                          "inspections": dg.MetadataValue.md(markdown_table(rows))})


FLEET = [wear_trends, maintenance_alerts, inspections]
