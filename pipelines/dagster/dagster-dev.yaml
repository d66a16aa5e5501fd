# $DAGSTER_HOME/dagster.yaml of `make dagster` (`python -m pipelines.dagster.local`), copied
# there when it has none. docs/deployment.md#make-dagster-warm-runs-and-idle-cost says why each line is here.
telemetry:
  enabled: false
# runs go to long-lived warm processes (pipelines/dagster/warm.py), not one new process per run
run_launcher:
  module: pipelines.dagster.warm
  class: WarmRunLauncher
  config:
    workers: 1
# a requested run is handed to the warm workers at once: their queue folder is the run queue (one
# worker takes one run at a time), so Dagster's QueuedRunCoordinator would only add its dequeue poll,
# to every run's latency (up to dequeue_interval_seconds) and to the idle CPU (a daemon loop)
run_coordinator:
  module: dagster._core.run_coordinator
  class: DefaultRunCoordinator
# nothing here is automated by Dagster's own conditions or freshness policies: their daemons only cost
# CPU (use_sensors false too: else the asset daemon still runs, looking every 5 s whether it is paused)
auto_materialize:
  enabled: false
  use_sensors: false
freshness:
  enabled: false
# the warm launcher reports no worker health; a dead worker's runs are failed by its replacement
run_monitoring:
  enabled: false
