"""The Dagster front end of the bore service: ``dagster dev -m pipelines.dagster.definitions``.

Laid out like dagster's ``examples/project_fully_featured``:

- ``definitions.py``  the code location (``defs``, ``build_definitions``)
- ``resources.py``    ``BoreResource``: where the store, inbox, catalog, config and limits are
- ``run_assets.py``   the per-run assets on the dynamic partition ``bore_runs``
- ``fleet_assets.py`` wear trends and maintenance alerts over the stored runs
- ``checks.py``       ``pipelines.checks`` as Dagster asset checks (no check logic of its own)
- ``jobs.py``         the asset jobs
- ``sensors.py``      inbox sensor, fleet asset sensor, config-change sensor, nightly sweep
- ``in_process.py``   the definitions run in-process over an inbox (``bore demo``)

Every asset is a few lines over one ``pipelines.service`` stage function, so the verdicts, reasons
and catalog rows are those of ``bore ingest``.
"""
